"""build-bank: collects every expert of the split, augments, clusters, reports coverage; deterministic."""

from __future__ import annotations

import numpy as np

from bank.io import load_bank
from pipeline.cli import main as pipe_main
from pipeline.stages.build_bank import BuildBankConfig, run_build_bank


def test_build_bank(tiny_train_data, tmp_path):
    cfg = BuildBankConfig(vocab_sizes=(4, 8, 10_000), mirrored=True, lateral_offsets_m=(-1.0, 1.0), seed=3)
    man = run_build_bank([tiny_train_data / "shards"], tmp_path / "a", cfg)
    bank = load_bank(tmp_path / "a")
    n_train = 8
    assert man["counts"]["experts"] == n_train and len(bank) == 4 * n_train
    assert man["counts"]["vocabularies"] == [4, 8]  # 10000 > entries: skipped, and said so
    assert "skipped" in man["vocabularies"]["10000"]
    v8 = np.load(tmp_path / "a" / "vocab_8.npy")
    assert v8.shape == (8, 8, 3) and v8.dtype == np.float32
    cov = man["vocabularies"]["8"]["coverage_ade_m"]
    assert 0 <= cov["p50"] <= cov["max"]
    # the same call again writes the same bytes
    run_build_bank([tiny_train_data / "shards"], tmp_path / "b", cfg)
    for f in ("bank.npy", "bank_10hz.npy", "bank_meta.npz", "vocab_4.npy", "vocab_8.npy"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_build_bank_cli_errors(tmp_path, capsys):
    assert pipe_main(["build-bank", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "manifest.json" in capsys.readouterr().err
