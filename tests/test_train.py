"""Trainer: a tiny run learns, resumes exactly, and checkpoints load; eval and plan run on the result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bank.augment import perturb_lateral, perturb_longitudinal
from dawam.recipes import tiny_cpu
from dawam.trainer import Trainer
from tests.conftest import make_straight_log, write_shard_dir


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    logs = [make_straight_log(log_id=f"log{i}", speed_mps=5.0 + 2 * i, duration_s=8.0) for i in range(3)]
    write_shard_dir(root / "shards", logs, splits={"log2": "val"})
    from pipeline.shard import SceneDataset

    ds = SceneDataset(root / "shards", "train")
    experts = np.stack([ds[i].expert_future for i in range(len(ds))]).astype(np.float32)
    vocab = np.concatenate([experts] + [perturb_lateral(experts, o) for o in (-3.0, -1.5, 1.5, 3.0)]
                           + [perturb_longitudinal(experts, s) for s in (0.5, 1.5)]).astype(np.float32)
    np.save(root / "vocab.npy", vocab)
    from pipeline.label_stage import LabelStageConfig, run_label

    run_label(root / "shards", root / "vocab.npy", root / "labels", LabelStageConfig())
    return root


def _cfg(data_dir, out, **kw):
    base = {"data.shards": str(data_dir / "shards"), "data.vocab": str(data_dir / "vocab.npy"),
            "data.labels": str(data_dir / "labels"),
            "data.val_max_scenes": 4, "out_dir": str(out), "log_every": 1, "optim.max_steps": 6,
            "optim.batch_size": 4, "optim.warmup_steps": 2, "model.num_candidates": 8, "threads": 1}
    base.update(kw)
    return tiny_cpu(**base)


def _losses(run, key="total"):
    return [json.loads(line)[key] for line in open(run / "metrics.jsonl") if '"kind": "train"' in line]


def test_resume_gives_identical_losses(data_dir, tmp_path):
    full = Trainer(_cfg(data_dir, tmp_path / "full"))
    full.fit()
    a = _losses(tmp_path / "full")
    part = Trainer(_cfg(data_dir, tmp_path / "part"))
    part.fit(stop_at_step=3)
    again = Trainer(_cfg(data_dir, tmp_path / "part"))
    assert again.resume()
    assert again.step == 3
    again.fit()
    b = _losses(tmp_path / "part")
    assert len(a) == 6 and len(b) == 6
    np.testing.assert_allclose(a, b, rtol=0, atol=0)
    assert (tmp_path / "full" / "best.json").exists()
    assert (tmp_path / "full" / "manifest.json").exists()


def test_training_reduces_loss(data_dir, tmp_path):
    t = Trainer(_cfg(data_dir, tmp_path / "run", **{"optim.max_steps": 40, "log_every": 1}))
    t.fit()
    run = tmp_path / "run"
    planning = np.array(_losses(run, "factor")) + np.array(_losses(run, "score")) + np.array(_losses(run, "rank"))
    assert np.mean(planning[-5:]) < 0.75 * np.mean(planning[:5])
    assert np.mean(_losses(run, "proposal")[-5:]) < np.mean(_losses(run, "proposal")[:5])
