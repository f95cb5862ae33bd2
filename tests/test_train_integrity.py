"""Training integrity: everything `dawam train` reads is checked, errors are one line, a run directory is locked,
relocatable and written atomically, a non-finite loss stops training, and kill -9 + `--resume` ends with the
uninterrupted run's outputs."""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dawam.checkpoint import list_checkpoints
from dawam.cli import main as dawam_main
from dawam.recipes import tiny_cpu
from dawam.run import load_run
from dawam.trainer import Trainer
from dawam_core.io import locked_dir

FAST = ["--set", "optim.batch_size=4", "--set", "model.num_candidates=8", "--set", "data.val_max_scenes=2",
        "--set", "threads=1", "--set", "log_every=1", "--set", "optim.warmup_steps=2"]


@pytest.fixture(scope="module")
def data(tiny_train_data):
    return tiny_train_data


def train_argv(data: Path, out: Path | str, *extra: str, steps: int = 2, labels: Path | str | None = None,
               vocab: Path | str | None = None, shards: Path | str | None = None) -> list[str]:
    return ["train", "--recipe", "tiny", "--shards", str(shards or data / "shards"),
            "--vocab", str(vocab or data / "vocab.npy"), "--labels", str(labels or data / "labels"),
            "--out", str(out), "--max-steps", str(steps), *FAST, *extra]


def one_line_error(capsys, argv: list[str]) -> str:
    """Run the CLI in-process; it must exit 2 with exactly one `dawam CMD: error: ...` line and no traceback."""
    rc = dawam_main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith(f"dawam {argv[0]}: error: "), err
    return lines[0]


def assert_no_checkpoint(run: Path) -> None:
    assert not list_checkpoints(run)
    assert not list((run / "ckpt").glob("*")) if (run / "ckpt").exists() else True


def copy_labels(data: Path, dst: Path, fill: float) -> Path:
    shutil.copytree(data / "labels", dst)
    for f in (dst / "labels").rglob("*.vocab.npy"):
        arr = np.load(f)
        np.save(f, np.full_like(arr, fill))
    return dst


@pytest.fixture(scope="module")
def trained_run(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("trained") / "run"
    assert dawam_main(train_argv(data, run)) == 0
    return run


# ---------------------------------------------------------------------------------------------- artifacts checked
def test_all_nan_labels_are_rejected_before_any_step(data, tmp_path, capsys):
    labels = copy_labels(data, tmp_path / "labels", np.nan)
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", labels=labels))
    assert "column NC holds nan (labels must be finite)" in line and str(labels) in line
    assert_no_checkpoint(tmp_path / "run")


def test_label_out_of_range_is_rejected(data, tmp_path, capsys):
    labels = copy_labels(data, tmp_path / "labels", 7.0)
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", labels=labels))
    assert "column NC holds 7, expected one of [0.0, 0.5, 1.0]" in line
    assert_no_checkpoint(tmp_path / "run")


def test_labels_of_another_vocabulary_of_the_same_size_are_rejected(data, tmp_path, capsys):
    vocab = np.load(data / "vocab.npy")
    other = vocab.copy()
    other[..., 1] += 0.5  # same size, shifted half a metre: the labels do not describe it
    np.save(tmp_path / "vocab_other.npy", other)
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", vocab=tmp_path / "vocab_other.npy"))
    assert "labels were computed for vocabulary" in line and "not the given one" in line
    assert str(data / "labels" / "manifest.json") in line
    assert_no_checkpoint(tmp_path / "run")


@pytest.mark.parametrize("stage_dir", ["shards", "labels_of_mine"])
def test_labels_pointing_at_another_stage_is_rejected(data, tmp_path, capsys, stage_dir):
    if stage_dir == "shards":
        target, stage = data / "shards", "convert"
    else:  # a mine output directory: only its manifest matters to the check
        target, stage = tmp_path / "negatives", "mine"
        target.mkdir()
        (target / "manifest.json").write_text(json.dumps({"stage": "mine"}))
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", labels=target))
    assert f"this is the output of '{stage}', expected 'label'" in line and str(target / "manifest.json") in line
    assert_no_checkpoint(tmp_path / "run")


def test_corrupted_jpeg_in_a_shard_is_a_one_line_error(data, tmp_path, capsys):
    from pipeline.formats.shard import M_CAM0, index_path

    shards = tmp_path / "shards"
    shutil.copytree(data / "shards", shards)
    for tar in (shards / "shards" / "train").glob("*.tar"):
        idx = np.load(index_path(tar))
        raw = bytearray(tar.read_bytes())
        for row in range(len(idx)):
            off, size, _ = (int(v) for v in idx[row, M_CAM0])
            raw[off + size // 2] ^= 0xFF  # one flipped byte in the middle of the JPEG
        tar.write_bytes(bytes(raw))
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", shards=shards))
    assert "is corrupt (CRC-32 differs from the index)" in line and str(shards) in line
    assert_no_checkpoint(tmp_path / "run")


# ---------------------------------------------------------------------------------------------- one-line errors
def test_cuda_device_without_cuda_is_a_one_line_error(data, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", "--set", "device=cuda"))
    assert "device 'cuda' requested but torch.cuda.is_available() is False" in line


def test_vocab_directory_config_directory_and_out_file(data, tmp_path, capsys):
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", vocab=data))
    assert f"--vocab) {data}: is a directory" in line
    line = one_line_error(capsys, train_argv(data, tmp_path / "run", "--config", str(tmp_path)))
    assert f"--config {tmp_path}: is a directory, expected a TOML file" in line
    (tmp_path / "afile").write_text("x")
    line = one_line_error(capsys, train_argv(data, tmp_path / "afile"))
    assert f"--out {tmp_path / 'afile'}: exists and is not a directory" in line
    assert (tmp_path / "afile").read_text() == "x"


def test_plan_scene_index_out_of_range(data, trained_run, capsys):
    line = one_line_error(capsys, ["plan", "--run", str(trained_run), "--scene", f"{data / 'shards'}:999"])
    assert "scene index 999 out of range (split has 12 scenes" in line


# ---------------------------------------------------------------------------------------------- the run directory
def test_second_training_on_one_out_is_refused(data, tmp_path, capsys):
    run = tmp_path / "run"
    with locked_dir(run, "dawam train"):  # another training holds the run directory
        line = one_line_error(capsys, train_argv(data, run))
    assert f"{run} is in use by dawam train (host" in line and f"pid {os.getpid()}" in line
    assert_no_checkpoint(run)
    assert not (run / "metrics.jsonl").exists()
    # a finished run is not overwritten by a new training either (only continued with --resume)
    assert dawam_main(train_argv(data, run)) == 0
    before = (run / "metrics.jsonl").read_bytes()
    line = one_line_error(capsys, train_argv(data, run, steps=3))
    assert "already holds a run (checkpoints up to step 2); pass --resume" in line
    assert (run / "metrics.jsonl").read_bytes() == before


def _cfg(data: Path, out: Path, **kw):
    base = {"data.shards": str(data / "shards"), "data.vocab": str(data / "vocab.npy"),
            "data.labels": str(data / "labels"), "data.val_max_scenes": 2, "out_dir": str(out), "log_every": 1,
            "optim.max_steps": 4, "optim.batch_size": 4, "optim.warmup_steps": 2, "model.num_candidates": 8,
            "threads": 1}
    return tiny_cpu(**(base | kw))


def test_resume_truncates_metrics_to_the_checkpoint(data, tmp_path):
    run = tmp_path / "run"
    Trainer(_cfg(data, run), log=lambda *a: None).fit(stop_at_step=2)
    # what a run killed after logging steps 3 and 4 (the last line cut short) but before checkpointing leaves
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": 3, "kind": "train", "total": 1.0}) + "\n" + '{"step": 4, "kind": "tr')
    Trainer(_cfg(data, run), log=lambda *a: None).fit(resume="latest")
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r["kind"] == "train"] == [1, 2, 3, 4]
    assert [r["step"] for r in recs if r["kind"] == "val"] == [4]
    assert all(r.get("total") != 1.0 for r in recs)
    Trainer(_cfg(data, tmp_path / "ref"), log=lambda *a: None).fit()
    assert (run / "metrics.jsonl").read_bytes() == (tmp_path / "ref" / "metrics.jsonl").read_bytes()


def test_run_directory_is_relocatable(data, tmp_path, monkeypatch, capsys):
    src = tmp_path / "data"
    src.mkdir()
    for name in ("shards", "labels"):
        shutil.copytree(data / name, src / name)
    shutil.copy(data / "vocab.npy", src / "vocab.npy")
    monkeypatch.chdir(src)  # relative paths, as typed on a command line
    assert dawam_main(train_argv(data, "../runs/r1", shards="shards", vocab="vocab.npy", labels="labels")) == 0
    capsys.readouterr()
    best = json.loads((tmp_path / "runs" / "r1" / "best.json").read_text())
    assert best["path"] == "ckpt/step_0000002"
    moved = tmp_path / "elsewhere" / "moved_run"
    moved.parent.mkdir()
    shutil.move(tmp_path / "runs" / "r1", moved)
    (src / "vocab.npy").unlink()  # the run holds its own copy of the vocabulary
    other = tmp_path / "cwd"
    other.mkdir()
    monkeypatch.chdir(other)
    model, cfg, vocab = load_run(moved)
    assert cfg.data.vocab == str(moved / "vocab.npy") and vocab.shape == np.load(data / "vocab.npy").shape
    assert cfg.data.shards == str(src / "shards")
    assert dawam_main(["eval", "--run", str(moved), "--split", "val", "--max-scenes", "2"]) == 0
    table = json.loads((moved / "eval_val" / "table.json").read_text())
    assert table["num_scenes"] == 2 and set(table["table"]) >= {"dawam", "oracle_vocab"}
    capsys.readouterr()
    assert dawam_main(["plan", "--run", str(moved), "--scene", ":0"]) == 0  # the run's own shards, scene 0
    assert len(json.loads(capsys.readouterr().out)["candidates"]) == 8


def test_checkpoint_write_failure_names_the_path_and_leaves_nothing(data, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    # what a killed writer left: a temporary checkpoint folder (old and new naming) and a temporary file
    for stale in ("ckpt/.step_0000001.tmp", "ckpt/step_0000009.tmp", "ckpt/.step_0000003.trash"):
        (run / stale).mkdir(parents=True)
        (run / stale / "model.pt").write_bytes(b"partial")
    (run / ".best.json.x1y2.tmp").write_text("{")
    real_save = torch.save
    calls = {"n": 0}

    def full_disk(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] >= 2:  # model.pt written, optim.pt hits the full disk
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", full_disk)
    line = one_line_error(capsys, train_argv(data, run))
    assert "checkpoint of step 2 not written (No space left on device)" in line
    assert line.rstrip().endswith(f"{run / 'ckpt' / 'step_0000002'} (set DAWAM_DEBUG=1 for the traceback)")
    assert_no_checkpoint(run)
    assert not [p for p in run.rglob("*") if ".tmp" in p.name or ".trash" in p.name]

    # torch reports a full disk inside its zip writer as a RuntimeError without a path: still named
    def torch_full_disk(obj, f, *a, **k):
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 1088 vs 960\nframe #0: ...")

    monkeypatch.setattr(torch, "save", torch_full_disk)
    line = one_line_error(capsys, train_argv(data, tmp_path / "run2"))
    assert "not written ([enforce fail at inline_container.cc:664] . unexpected pos 1088 vs 960)" in line
    assert str(tmp_path / "run2" / "ckpt" / "step_0000002") in line
    assert not list((tmp_path / "run2" / "ckpt").iterdir())


def test_nan_loss_stops_with_step_and_term(data, tmp_path, capsys, monkeypatch):
    import dawam.losses

    real = dawam.losses.score_loss
    calls = {"n": 0}

    def nan_from_step_2(*a, **k):
        calls["n"] += 1
        out = real(*a, **k)
        return out * float("nan") if calls["n"] >= 2 else out

    monkeypatch.setattr(dawam.losses, "score_loss", nan_from_step_2)
    run = tmp_path / "run"
    line = one_line_error(capsys, train_argv(data, run, "--set", "ckpt_every=1", steps=4))
    assert "step 2: loss term 'score' is nan (non-finite: score, total)" in line
    assert "weights unchanged (last checkpoint: step 1)" in line
    assert [s for s, _ in list_checkpoints(run)] == [1]
    state = torch.load(run / "ckpt" / "step_0000001" / "model.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [1]


# ---------------------------------------------------------------------------------------------- kill -9
def _tree_equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_tree_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_tree_equal(x, y) for x, y in zip(a, b))
    return a == b


def test_kill_9_then_resume_gives_the_uninterrupted_outputs(data, tmp_path):
    """SIGKILL twice at random moments after the first checkpoint, resume, compare with an uninterrupted run.

    torch.save stamps every file with a per-process serialisation id, so .pt files are compared by their loaded
    tensors (exactly); every other file is compared byte for byte."""
    argv = [sys.executable, "-m", "dawam.cli", *train_argv(data, "run", "--set", "ckpt_every=1", "--set",
                                                          "val_every=4", "--set", "keep_last=2", steps=12)]
    repo = str(Path(__file__).resolve().parents[1])  # the runs' cwd is elsewhere: import this checkout
    path = [repo] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    env = dict(os.environ, OMP_NUM_THREADS="1", DAWAM_NO_PROGRESS="1", PYTHONPATH=os.pathsep.join(path))
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    ref.mkdir()
    killed.mkdir()
    res = subprocess.run(argv, cwd=ref, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    rng = random.Random()
    delays = []
    for attempt in range(2):
        proc = subprocess.Popen(argv + (["--resume"] if attempt else []), cwd=killed, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        start = len(list_checkpoints(killed / "run"))
        t_end = time.monotonic() + 60
        while proc.poll() is None and len(list_checkpoints(killed / "run")) <= start and time.monotonic() < t_end:
            time.sleep(0.01)
        delays.append(round(rng.uniform(0.0, 0.8), 3))
        time.sleep(delays[-1])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    res = subprocess.run(argv + ["--resume"], cwd=killed, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, f"kill delays {delays}: {res.stderr[-2000:]}"
    a, b = ref / "run", killed / "run"
    for name in ("metrics.jsonl", "best.json", "config.json", "vocab.npy"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs (kill delays {delays})"
    man_a, man_b = (json.loads((r / "manifest.json").read_text()) for r in (a, b))
    assert man_a.pop("versions")["dawam"].split("+")[0] == man_b.pop("versions")["dawam"].split("+")[0]
    assert man_a == man_b, delays  # (versions hold the git commit, which may move while the test runs)
    ca, cb = list_checkpoints(a), list_checkpoints(b)
    assert [s for s, _ in ca] == [s for s, _ in cb], delays
    for (_, pa), (_, pb) in zip(ca, cb):
        assert (pa / "meta.json").read_bytes() == (pb / "meta.json").read_bytes(), delays
        for f in ("model.pt", "optim.pt"):
            assert _tree_equal(torch.load(pa / f, weights_only=True), torch.load(pb / f, weights_only=True)), \
                f"{pa.name}/{f} differs (kill delays {delays})"
    assert not [p for p in b.rglob("*") if ".tmp" in p.name or ".trash" in p.name]


def test_missing_validation_split_is_said_once(data, tmp_path, capsys):
    assert dawam_main(train_argv(data, tmp_path / "run", "--set", "data.val_split=nope", steps=1)) == 0
    out = capsys.readouterr().out
    assert out.count("train: warning: no validation split 'nope'") == 1 and "Set data.val_split" in out


def test_negative_list_value_error_hints_at_the_equals_form(capsys):
    from pipeline.cli import main as pipe_main

    with pytest.raises(SystemExit) as e:
        pipe_main(["build-bank", "shards", "--out", "bank", "--lateral-offsets-m", "-1.5,1.5"])
    assert e.value.code == 2
    assert "must be attached with '=', e.g. --lateral-offsets-m=-1.5,1.5" in capsys.readouterr().err
