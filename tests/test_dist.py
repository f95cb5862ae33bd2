"""DDP under torchrun: 2 CPU processes with the gloo backend train a few steps; rank 0 alone writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


def _torchrun_train(data, run, *sets: str, steps: int) -> subprocess.CompletedProcess:
    """``dawam train`` under torchrun with 2 CPU processes (gloo) on the tiny training data."""
    env = dict(os.environ, OMP_NUM_THREADS="1", DAWAM_NO_PROGRESS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "dawam.cli", "train", "--recipe", "tiny", "--shards", str(data / "shards"),
           "--vocab", str(data / "vocab.npy"), "--labels", str(data / "labels"), "--out", str(run),
           "--max-steps", str(steps), "--set", "log_every=1", "--set", "model.num_candidates=8",
           "--set", "data.val_max_scenes=2", "--set", "threads=1", *sets]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tiny_train_data, tmp_path):
    run = tmp_path / "run"
    res = _torchrun_train(tiny_train_data, run, "--set", "optim.batch_size=2", steps=2)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train = [x for x in lines if x["kind"] == "train"]
    assert [x["step"] for x in train] == [1, 2]  # one writer: rank 0
    assert (run / "best.json").exists()
    assert res.stdout.count("train: finished at step 2") == 1  # one summary line, from rank 0


@pytest.mark.slow
def test_torchrun_split_smaller_than_batch_times_ranks_warns(tiny_train_data, tmp_path):
    """Fewer training scenes than batch × ranks: a warning, and each rank gets its own scenes (never the same batch)."""
    res = _torchrun_train(tiny_train_data, tmp_path / "run", "--set", "optim.batch_size=64", steps=1)
    assert res.stdout.count("< batch_size 64 × 2 ranks: each rank trains on its own short batch") == 1
