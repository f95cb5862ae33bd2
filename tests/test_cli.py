"""CLIs: help everywhere, docs current, config validation, and convert's multi-log guarantees end to end."""

from __future__ import annotations

import argparse
import json
import os
import shutil

import pytest

from dawam.cli import build_parser as dawam_parser
from dawam.cli import main as dawam_main
from pipeline.cli import build_parser as pipe_parser
from pipeline.cli import main as pipe_main


def _subcommands(parser):
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


@pytest.mark.parametrize("which", ["pipeline", "dawam"])
def test_every_subcommand_has_help(which, capsys):
    parser = pipe_parser() if which == "pipeline" else dawam_parser()
    for name in _subcommands(parser):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([name, "--help"])
        assert e.value.code == 0
        assert "usage:" in capsys.readouterr().out


def test_cli_docs_are_current():
    import scripts.gen_cli_docs as gen

    os.environ["COLUMNS"] = "120"
    with open(gen.ROOT / "docs" / "cli.md") as f:
        assert f.read() == gen.render(), "docs/cli.md is stale: run python scripts/gen_cli_docs.py"


def test_unknown_config_key_is_rejected(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[convert]\nstride_seconds = 1.0\n")
    rc = pipe_main(["convert", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(cfg)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "stride_seconds" in err and "valid keys" in err


def test_invalid_config_value_names_its_table_in_one_line(tmp_path, capsys):
    rc = dawam_main(["train", "--set", "loss.imitation_temperature_m=0", "--out", str(tmp_path / "run")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: loss: " in err[0] and "imitation_temperature_m must be > 0" in err[0]


@pytest.fixture(scope="module")
def small_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    rc = pipe_main(["synth", "--out", str(d), "--logs", "3", "--seed", "1", "--duration-s", "7", "--image-width",
                    "128", "--image-height", "64"])
    assert rc == 0
    return d


def test_synth_is_deterministic_and_resumes(small_logs, tmp_path, capsys):
    again = tmp_path / "again"
    assert pipe_main(["synth", "--out", str(again), "--logs", "3", "--seed", "1", "--duration-s", "7",
                      "--image-width", "128", "--image-height", "64"]) == 0
    for p in sorted(small_logs.glob("*.mcap")):
        assert p.read_bytes() == (again / p.name).read_bytes()
    man = (again / "manifest.json").read_bytes()
    assert "(3 written" in capsys.readouterr().err
    assert pipe_main(["synth", "--out", str(again), "--logs", "3", "--seed", "1", "--duration-s", "7",
                      "--image-width", "128", "--image-height", "64"]) == 0
    assert "(0 written, 3 already there" in capsys.readouterr().err
    assert (again / "manifest.json").read_bytes() == man


def test_convert_bad_log_resume_and_determinism(small_logs, tmp_path, capsys):
    logs = tmp_path / "logs"
    shutil.copytree(small_logs, logs)
    bad = logs / "zz_broken.mcap"
    data = (logs / "synth_1_0000.mcap").read_bytes()
    bad.write_bytes(data[: len(data) // 2])  # truncated
    out = tmp_path / "shards"
    # exit 1: the run finished but rejected an input (a script can tell it from a clean run)
    assert pipe_main(["convert", str(logs), "--out", str(out), "--split", "test=*_0002.mcap"]) == 1
    man_bytes = (out / "manifest.json").read_bytes()
    man = json.loads(man_bytes)
    assert man["counts"]["logs_converted"] == 3 and man["counts"]["logs_rejected"] == 1
    assert "zz_broken.mcap" in man["rejected"][0]["input"]
    assert "zz_broken.mcap" in capsys.readouterr().err
    assert man["counts"]["scenes_by_split"]["test"] > 0
    tars = sorted(out.rglob("*.tar"))
    before = {p: p.read_bytes() for p in tars}
    # simulate an interruption: one unit's outputs gone, another's completion record gone
    tars[0].unlink()
    next(out.rglob("*.done.json")).unlink()
    assert pipe_main(["convert", str(logs), "--out", str(out), "--split", "test=*_0002.mcap"]) == 1
    assert {p: p.read_bytes() for p in sorted(out.rglob("*.tar"))} == before
    assert (out / "manifest.json").read_bytes() == man_bytes  # resumed run: the same manifest, byte for byte
    # a fresh run with two workers writes the same bytes
    out2 = tmp_path / "shards2"
    assert pipe_main(["convert", str(logs), "--out", str(out2), "--split", "test=*_0002.mcap", "--workers", "2"]) == 1
    for p, b in before.items():
        assert (out2 / p.relative_to(out)).read_bytes() == b
    assert pipe_main(["info", str(out)]) == 0
    assert "rejected inputs (1)" in capsys.readouterr().out


def test_import_av2_cli_then_convert(tmp_path):
    pytest.importorskip("pyarrow", reason="the av2 extra (pyarrow) is needed to read Argoverse 2 logs")
    from tests.conftest import shared_data

    root = shared_data("av2")
    out = tmp_path / "av2_logs"
    assert pipe_main(["import-av2", str(root), "--out", str(out)]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"]["logs_written"] == 2 and man["config"]["render_camera"] is True
    assert any(k.endswith("annotations.feather") for k in man["inputs"])
    assert pipe_main(["import-av2", str(root), "--out", str(out)]) == 0  # resumes: nothing rewritten
    assert pipe_main(["convert", str(out), "--out", str(tmp_path / "shards")]) == 0
    conv = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert conv["counts"]["logs_converted"] == 2 and conv["counts"]["scenes"] >= 36
