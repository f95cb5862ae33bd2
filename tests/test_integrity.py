"""Trust nothing read from disk: damaged and mismatched inputs, unsafe names, resume after deletion or alteration,
config changes, locks, one-line errors and kill -9 at random moments, across the pipeline stages.

Each test builds the bad file itself and asserts the exit code and the one-line error a user sees.
"""

from __future__ import annotations

import difflib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dawam_core.io import locked_dir
from pipeline.cli import main as pipe_main

ROOT = Path(__file__).resolve().parents[1]
SYNTH = ["--duration-s", "8", "--image-width", "64", "--image-height", "32"]


def _err_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.fixture(scope="module")
def pipeline_dir(tmp_path_factory) -> Path:
    """logs → shards (train + val) → bank + vocab_16 → labels → negatives, made once through the CLI."""
    d = tmp_path_factory.mktemp("integrity")
    assert pipe_main(["synth", "--out", str(d / "logs"), "--logs", "4", *SYNTH]) == 0
    assert pipe_main(["convert", str(d / "logs"), "--out", str(d / "shards"), "--split", "val=*_0003.mcap"]) == 0
    assert pipe_main(["build-bank", str(d / "shards"), "--out", str(d / "bank"), "--vocab-sizes", "8,16",
                      "--mirrored", "--lateral-offsets-m=-1,1"]) == 0
    assert pipe_main(["label", str(d / "shards"), "--vocab", str(d / "bank/vocab_16.npy"),
                      "--out", str(d / "labels")]) == 0
    assert pipe_main(["mine", str(d / "shards"), "--bank", str(d / "bank"), "--out", str(d / "neg")]) == 0
    return d


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
            and p.name != ".dawam.lock"}


# ------------------------------------------------------------------------------------------------ names → paths


def test_split_with_dotdot_in_a_shard_manifest_never_leaves_out(pipeline_dir, tmp_path, capsys):
    shards = _copy(pipeline_dir / "shards", tmp_path / "shards")
    man = json.loads((shards / "manifest.json").read_text())
    man["shards"][0]["split"] = "../../../x"
    (shards / "manifest.json").write_text(json.dumps(man))
    out = tmp_path / "deep" / "er" / "labels"
    assert pipe_main(["label", str(shards), "--vocab", str(pipeline_dir / "bank/vocab_16.npy"),
                      "--out", str(out)]) == 2
    assert "shards[0]: split '../../../x' is not a safe file name" in _err_line(capsys)
    assert not (tmp_path / "x").exists() and not (tmp_path / "deep" / "x").exists()


def test_convert_split_rule_with_dotdot_is_refused(pipeline_dir, tmp_path, capsys):
    out = tmp_path / "a" / "b" / "shards"
    assert pipe_main(["convert", str(pipeline_dir / "logs"), "--out", str(out), "--split", "../../X=*"]) == 2
    assert "split name '../../X' is not a safe file name" in _err_line(capsys)
    assert not (tmp_path / "a" / "X").exists() and not out.exists()


def test_manifest_file_path_outside_the_directory_is_refused(pipeline_dir, tmp_path, capsys):
    shards = _copy(pipeline_dir / "shards", tmp_path / "shards")
    man = json.loads((shards / "manifest.json").read_text())
    man["shards"][0]["file"] = "/etc/passwd"
    (shards / "manifest.json").write_text(json.dumps(man))
    assert pipe_main(["info", str(shards)]) == 0  # info only prints
    assert pipe_main(["mine", str(shards), "--bank", str(pipeline_dir / "bank"), "--out", str(tmp_path / "n")]) == 2
    assert "file '/etc/passwd' must be a relative path inside" in _err_line(capsys)


# ------------------------------------------------------------------------------------------------ damaged inputs


def test_damaged_tar_header_byte_rejects_the_shard_never_fewer_scenes(pipeline_dir, tmp_path, capsys):
    shards = _copy(pipeline_dir / "shards", tmp_path / "shards")
    tar = sorted(shards.rglob("*.tar"))[0]
    data = bytearray(tar.read_bytes())
    data[512 * 0 + 3] ^= 0x20  # one byte of the first member's tar header (its name)
    tar.write_bytes(bytes(data))
    out = tmp_path / "labels"
    assert pipe_main(["label", str(shards), "--vocab", str(pipeline_dir / "bank/vocab_16.npy"),
                      "--out", str(out)]) == 1  # finished, one input rejected
    err = capsys.readouterr().err
    assert f"{tar}: content differs from the sha256 in its manifest" in err
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"]["shards_labelled"] == 3 and len(man["rejected"]) == 1
    # the reader, asked directly, refuses it too (never a shorter list of scenes)
    from pipeline.formats.shard import ShardError, iter_shard

    with pytest.raises(ShardError, match="tar header"):
        list(iter_shard(tar))


def test_index_with_negative_or_huge_offset_is_one_line(pipeline_dir, tmp_path, capsys):
    for bad in (-4096, 1 << 60):
        shards = _copy(pipeline_dir / "shards", tmp_path / f"shards{bad}")
        idx_path = sorted(shards.rglob("*.idx.npy"))[0]
        idx = np.load(idx_path)
        idx[0, 0, 0] = bad
        np.save(idx_path, idx)
        assert pipe_main(["label", str(shards), "--vocab", str(pipeline_dir / "bank/vocab_16.npy"),
                          "--out", str(tmp_path / f"l{bad}")]) == 1
        err = capsys.readouterr().err
        assert f"{idx_path}: entry (scene 0, member npz) has offset {bad}" in err and "Traceback" not in err


def test_manifest_holding_a_list_is_one_line(tmp_path, capsys):
    d = tmp_path / "shards"
    d.mkdir()
    (d / "manifest.json").write_text("[1, 2]")
    assert pipe_main(["info", str(d)]) == 2
    assert f"{d / 'manifest.json'}: expected a JSON object, got list" in _err_line(capsys)


def test_bank_npy_changed_behind_its_json(pipeline_dir, tmp_path, capsys):
    bank = _copy(pipeline_dir / "bank", tmp_path / "bank")
    arr = np.load(bank / "bank.npy")
    arr[0, 0, 0] += 1.0
    np.save(bank / "bank.npy", arr)
    assert pipe_main(["mine", str(pipeline_dir / "shards"), "--bank", str(bank), "--out", str(tmp_path / "n")]) == 2
    assert "bank.npy: sha256 does not match bank.json" in _err_line(capsys)


def test_same_log_under_two_file_names_is_rejected(pipeline_dir, tmp_path, capsys):
    logs = tmp_path / "logs"
    logs.mkdir()
    src = pipeline_dir / "logs" / "synth_0_0000.mcap"
    shutil.copy(src, logs / "a.mcap")
    shutil.copy(src, logs / "b.mcap")
    out = tmp_path / "shards"
    assert pipe_main(["convert", str(logs), "--out", str(out)]) == 1
    assert "already converted from" in capsys.readouterr().err
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"]["logs_converted"] == 1 and man["rejected"][0]["input"].endswith("b.mcap")
    from pipeline.formats.shard import SceneDataset

    ds = SceneDataset(out)
    assert len(set(ds.scene_ids)) == len(ds.scene_ids) > 0


def test_score_scene_given_a_vocabulary(pipeline_dir, tmp_path, capsys):
    vocab = pipeline_dir / "bank/vocab_16.npy"
    assert pipe_main(["score-scene", str(vocab), "--out", str(tmp_path / "x.npz")]) == 2
    assert "is a single .npy array, expected a scene .npz" in _err_line(capsys)


def test_nan_flag_values_are_refused(pipeline_dir, tmp_path, capsys):
    assert pipe_main(["convert", str(pipeline_dir / "logs"), "--out", str(tmp_path / "s"), "--stride-s", "nan"]) == 2
    assert "scenes.stride_s: expected a finite number, got nan" in _err_line(capsys)


# ------------------------------------------------------------------------------------------------ OS errors


def test_os_errors_are_one_line_with_the_path(pipeline_dir, tmp_path, capsys, monkeypatch):
    vocab = str(pipeline_dir / "bank/vocab_16.npy")
    shards = str(pipeline_dir / "shards")
    # --out an existing file
    f = tmp_path / "file"
    f.write_text("x")
    assert pipe_main(["label", shards, "--vocab", vocab, "--out", str(f)]) == 2
    assert f"output path exists and is not a directory: {f}" in _err_line(capsys)
    # --out where nothing may be created (read-only file system, as root too)
    assert pipe_main(["label", shards, "--vocab", vocab, "--out", "/sys/dawam_test_out"]) == 2
    assert "Operation not permitted: /sys/dawam_test_out" in _err_line(capsys)
    # --config a directory, --vocab a directory
    assert pipe_main(["label", shards, "--vocab", vocab, "--out", str(tmp_path / "l"), "--config", str(tmp_path)]) == 2
    assert f"{tmp_path}: is a directory, expected a TOML config file" in _err_line(capsys)
    assert pipe_main(["label", shards, "--vocab", str(tmp_path), "--out", str(tmp_path / "l")]) == 2
    assert f"{tmp_path}: is a directory; pass a K×T×3 .npy file" in _err_line(capsys)
    # a full disk while the manifest is written
    import dawam_core.manifest as manifest_mod

    def full(path, obj):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(manifest_mod, "atomic_write_json", full)
    out = tmp_path / "s"
    assert pipe_main(["convert", str(pipeline_dir / "logs"), "--out", str(out)]) == 2
    assert f"No space left on device: {out / 'manifest.json'}" in _err_line(capsys)


def test_second_writer_on_one_directory_gets_the_holder(pipeline_dir, tmp_path, capsys):
    out = tmp_path / "labels"
    with locked_dir(out, "dawam-pipeline label"):
        assert pipe_main(["label", str(pipeline_dir / "shards"), "--vocab", str(pipeline_dir / "bank/vocab_16.npy"),
                          "--out", str(out)]) == 2
    line = _err_line(capsys)
    assert f"{out} is in use by dawam-pipeline label (host" in line and f"pid {os.getpid()})" in line
    assert not (out / "manifest.json").exists()


# ------------------------------------------------------------------------------------------------ resume


def test_resume_redoes_deleted_or_altered_outputs(pipeline_dir, tmp_path, capsys):
    vocab = str(pipeline_dir / "bank/vocab_16.npy")
    labels = _copy(pipeline_dir / "labels", tmp_path / "labels")
    before = _files(labels)
    vocab_files = sorted(labels.rglob("*.vocab.npy"))
    vocab_files[0].unlink()
    vocab_files[1].write_bytes(b"\0" * vocab_files[1].stat().st_size)
    (labels / "labels" / "train" / ".stale.vocab.npy.x.tmp").write_bytes(b"half")
    assert pipe_main(["label", str(pipeline_dir / "shards"), "--vocab", vocab, "--out", str(labels)]) == 0
    err = capsys.readouterr().err
    assert "removed 1 temporary file(s)" in err and "(2 already done, 0 rejected)" in err
    assert _files(labels) == before
    # the same for a zeroed shard index in convert
    shards = _copy(pipeline_dir / "shards", tmp_path / "shards")
    before = _files(shards)
    idx = sorted(shards.rglob("*.idx.npy"))[0]
    idx.write_bytes(b"\0" * idx.stat().st_size)
    assert pipe_main(["convert", str(pipeline_dir / "logs"), "--out", str(shards), "--split", "val=*_0003.mcap"]) == 0
    assert "(3 already done, 0 rejected)" in capsys.readouterr().err
    assert _files(shards) == before


def test_changed_config_redoes_affected_units(pipeline_dir, tmp_path, capsys):
    logs = _copy(pipeline_dir / "logs", tmp_path / "logs")
    assert pipe_main(["synth", "--out", str(logs), "--logs", "4", *SYNTH[:2], "--image-width", "80",
                      "--image-height", "32"]) == 0
    assert "(4 written, 0 already there" in capsys.readouterr().err  # another image size: every log again
    # convert: only the log whose split changed is redone
    shards = _copy(pipeline_dir / "shards", tmp_path / "shards")
    assert pipe_main(["convert", str(pipeline_dir / "logs"), "--out", str(shards), "--split", "val=*_000[23].mcap"]
                     ) == 0
    assert "(3 already done" in capsys.readouterr().err
    man = json.loads((shards / "manifest.json").read_text())
    assert man["counts"]["scenes_by_split"]["val"] > 0 and sum(s["split"] == "val" for s in man["shards"]) == 2
    # label: another mode redoes every shard
    labels = _copy(pipeline_dir / "labels", tmp_path / "labels")
    assert pipe_main(["label", str(pipeline_dir / "shards"), "--vocab", str(pipeline_dir / "bank/vocab_16.npy"),
                      "--out", str(labels), "--mode", "v2"]) == 0
    assert "(0 already done" in capsys.readouterr().err
    # mine: another budget redoes every shard
    neg = _copy(pipeline_dir / "neg", tmp_path / "neg")
    assert pipe_main(["mine", str(pipeline_dir / "shards"), "--bank", str(pipeline_dir / "bank"), "--out", str(neg),
                      "--max-per-scene", "2"]) == 0
    assert "(0 already done" in capsys.readouterr().err
    # build-bank: another k-means seed keeps the bank and redoes the vocabularies
    bank = _copy(pipeline_dir / "bank", tmp_path / "bank")
    assert pipe_main(["build-bank", str(pipeline_dir / "shards"), "--out", str(bank), "--vocab-sizes", "8,16",
                      "--mirrored", "--lateral-offsets-m=-1,1", "--seed", "3"]) == 0
    assert "(1 of 3 units already done)" in capsys.readouterr().err


def test_import_av2_redoes_logs_when_its_config_changes(tmp_path, capsys):
    out = tmp_path / "av2"
    assert pipe_main(["import-av2", _av2_logs(), "--out", str(out), "--no-render-camera"]) == 0
    assert "(0 already there" in capsys.readouterr().err
    assert pipe_main(["import-av2", _av2_logs(), "--out", str(out), "--no-render-camera"]) == 0
    assert "(2 already there" in capsys.readouterr().err
    assert pipe_main(["import-av2", _av2_logs(), "--out", str(out), "--no-render-camera", "--command-turn-deg", "30"]
                     ) == 0
    assert "(0 already there" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ kill -9


def _cli(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def _children(pid: int) -> set[int]:
    out = set()
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.add(int(p.name))
    return out


def _kill_and_resume(args: list[str], delays_s: list[float]) -> set[int]:
    """Run the stage, SIGKILL it after each delay and rerun; returns worker pids seen before the kills."""
    env = os.environ | {"DAWAM_NO_PROGRESS": "1", "PYTHONPATH": str(ROOT)}
    workers: set[int] = set()
    for delay in delays_s:
        proc = subprocess.Popen(_cli(args), cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_end = time.monotonic() + delay
        while time.monotonic() < t_end and proc.poll() is None:
            workers |= _children(proc.pid)
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = subprocess.run(_cli(args), cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return workers


STAGES = {
    "synth": lambda d, out: ["synth", "--out", out, "--logs", "4", *SYNTH, "--workers", "2"],
    "convert": lambda d, out: ["convert", str(d / "logs"), "--out", out, "--split", "val=*_0003.mcap",
                               "--workers", "2"],
    "build-bank": lambda d, out: ["build-bank", str(d / "shards"), "--out", out, "--vocab-sizes", "8,16", "--mirrored",
                                  "--lateral-offsets-m=-1,1"],
    "label": lambda d, out: ["label", str(d / "shards"), "--vocab", str(d / "bank/vocab_16.npy"), "--out", out,
                             "--workers", "2"],
    "mine": lambda d, out: ["mine", str(d / "shards"), "--bank", str(d / "bank"), "--out", out],
}


def _av2_logs() -> str:
    pytest.importorskip("pyarrow", reason="the av2 extra (pyarrow) is needed to read Argoverse 2 logs")
    from tests.conftest import shared_data

    return str(shared_data("av2"))


STAGES["import-av2"] = lambda d, out: ["import-av2", _av2_logs(), "--out", out, "--workers", "2"]


@pytest.mark.slow
@pytest.mark.parametrize("stage", list(STAGES))
def test_kill_9_at_random_moments_then_resume_gives_identical_bytes(stage, pipeline_dir, tmp_path):
    rng = np.random.default_rng(sum(map(ord, stage)))
    clean = tmp_path / "clean"
    subprocess.run(_cli(STAGES[stage](pipeline_dir, str(clean))), cwd=ROOT, check=True, capture_output=True,
                   env=os.environ | {"DAWAM_NO_PROGRESS": "1"})
    killed = tmp_path / "killed"
    workers = _kill_and_resume(STAGES[stage](pipeline_dir, str(killed)), rng.uniform(1.2, 3.0, size=2).tolist())
    _assert_same_files(killed, clean)
    time.sleep(0.5)
    assert not [p for p in workers if _alive(p)], "worker processes outlived their killed parent"


def _assert_same_files(got_dir: Path, want_dir: Path) -> None:
    """Equal trees, or a failure that names each differing file and, for text, the differing lines."""
    got, want = _files(got_dir), _files(want_dir)
    problems = [f"only in the resumed run: {sorted(set(got) - set(want))}"] if set(got) - set(want) else []
    problems += [f"missing after resume: {sorted(set(want) - set(got))}"] if set(want) - set(got) else []
    for name in sorted(set(got) & set(want)):
        if got[name] != want[name]:
            try:
                lines = difflib.unified_diff(want[name].decode().splitlines(), got[name].decode().splitlines(),
                                             "clean/" + name, "resumed/" + name, lineterm="", n=1)
                problems.append("\n".join(lines))
            except UnicodeDecodeError:
                problems.append(f"{name}: binary contents differ")
    assert not problems, "\n".join(problems)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_workers_die_with_a_killed_parent(pipeline_dir, tmp_path, start_method):
    env = os.environ | {"DAWAM_NO_PROGRESS": "1", "PYTHONPATH": str(ROOT), "DAWAM_START_METHOD": start_method}
    args = STAGES["label"](pipeline_dir, str(tmp_path / "labels"))
    proc = subprocess.Popen(_cli(args), cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: set[int] = set()
    deadline = time.monotonic() + 20
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        # the pool's workers, not spawn's resource tracker
        workers |= {p for p in _children(proc.pid)
                    if b"resource_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()}
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if len(workers) < 2:
        pytest.skip("the run finished before both pool workers could be seen")
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)], "pool workers kept running after their parent was killed"
