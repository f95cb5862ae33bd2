"""``dawam-pipeline build-bank``: expert futures of shard directories → trajectory bank + k-means vocabularies."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dawam_core.config import field_help, to_dict
from dawam_core.console import eprint, progress
from dawam_core.io import sha256_file
from dawam_core.manifest import read_manifest, write_manifest
from pipeline.formats.shard import SceneDataset, list_shards
from pipeline.types import EgoStatusCol


@dataclass(frozen=True, kw_only=True)
class BuildBankConfig:
    """Config of build-bank (``[build_bank]`` table)."""

    vocab_sizes: tuple[int, ...] = field_help("vocabulary sizes K to cluster (k-means)", default=(256, 1024, 4096, 8192))
    split: str = field_help("collect experts of this split (empty = all splits)", default="train")
    seed: int = field_help("k-means seed", default=0)
    kmeans_iters: int = field_help("maximum Lloyd iterations", default=50)
    device: str = field_help("torch device for k-means (cpu, cuda)", default="cpu")
    mirrored: bool = field_help("add mirrored copies of every expert (y, yaw negated; LEFT/RIGHT swapped)",
                                default=False)
    lateral_offsets_m: tuple[float, ...] = field_help("add experts shifted sideways by these final offsets",
                                                      default=())
    longitudinal_scales: tuple[float, ...] = field_help("add experts re-timed by these progress scales", default=())
    heading_offsets_rad: tuple[float, ...] = field_help("add experts rotated about t0 by these yaw offsets",
                                                        default=())

    def __post_init__(self) -> None:
        if not self.vocab_sizes or any(k < 1 for k in self.vocab_sizes):
            raise ValueError(f"vocab_sizes must be positive integers, got {self.vocab_sizes}")
        if self.kmeans_iters < 1:
            raise ValueError("kmeans_iters must be >= 1")


def collect_experts(shard_dirs: list[Path], split: str | None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(N, 40, 3) expert futures at 10 Hz and their provenance metadata, in shard order."""
    poses, log_ids, scene_ids, speeds, commands = [], [], [], [], []
    for d in shard_dirs:
        ds = SceneDataset(d, split)
        for i in progress(range(len(ds)), total=len(ds), desc=f"collect {d.name}", unit="scene"):
            s = ds[i]
            poses.append(s.expert_future_10hz)
            log_ids.append(s.obs.log_id)
            scene_ids.append(s.obs.scene_id)
            speeds.append(float(np.hypot(s.obs.ego_status[EgoStatusCol.VX], s.obs.ego_status[EgoStatusCol.VY])))
            commands.append(s.obs.driving_command)
        ds.close()
    n = len(poses)
    meta = {
        "log_id": np.array(log_ids, dtype=str) if n else np.zeros(0, "<U1"),
        "scene_id": np.array(scene_ids, dtype=str) if n else np.zeros(0, "<U1"),
        "speed_mps": np.array(speeds, np.float32),
        "command": np.array(commands, np.int8),
        "kind": np.zeros(n, np.int8),
        "param": np.zeros(n, np.float32),
    }
    return (np.stack(poses).astype(np.float32) if n else np.zeros((0, 40, 3), np.float32)), meta


def run_build_bank(shard_dirs: list[str | Path], out_dir: str | Path, cfg: BuildBankConfig) -> dict[str, Any]:
    from bank.augment import augment_experts
    from bank.io import write_bank, write_vocab
    from bank.kmeans import build_vocabulary, coverage

    dirs = [Path(d) for d in shard_dirs]
    out_dir = Path(out_dir)
    for d in dirs:
        list_shards(d)  # fails early with a clear message when d is not a shard directory
    p10, meta = collect_experts(dirs, cfg.split or None)
    n_experts = len(p10)
    if n_experts == 0:
        raise ValueError(f"no scenes of split {cfg.split!r} in {[str(d) for d in dirs]}")
    p2, p10, meta = augment_experts(p10, meta, mirrored=cfg.mirrored, lateral_offsets_m=cfg.lateral_offsets_m,
                                    longitudinal_scales=cfg.longitudinal_scales,
                                    heading_offsets_rad=cfg.heading_offsets_rad)
    inputs = {}
    for d in dirs:
        for s in list_shards(d, cfg.split or None):
            inputs[str(s.path)] = sha256_file(s.path)
    info = {"config": to_dict(cfg), "shard_dirs": [str(d) for d in dirs], "num_experts": n_experts}
    write_bank(out_dir, p2, p10, meta, info)
    vocabs: dict[str, Any] = {}
    expert_p2 = p2[:n_experts]
    for k in cfg.vocab_sizes:
        if k > len(p2):
            eprint(f"build-bank: skipping vocab_{k}: only {len(p2)} bank entries (augment with --mirrored, "
                   "--lateral-offsets-m=..., --longitudinal-scales=..., or ask for a smaller K)")
            vocabs[str(k)] = {"skipped": f"only {len(p2)} bank entries"}
            continue
        vocab = build_vocabulary(p2, k, seed=cfg.seed, iters=cfg.kmeans_iters, device=cfg.device)
        path = write_vocab(out_dir, vocab)
        cov = coverage(expert_p2, vocab)
        vocabs[str(k)] = {"file": path.name, "sha256": sha256_file(path), "coverage_ade_m": cov}
        eprint(f"build-bank: vocab_{k}: expert→nearest entry ADE p50 {_get(cov, 'p50'):.3f} m, "
               f"p90 {_get(cov, 'p90'):.3f} m, max {_get(cov, 'max'):.3f} m")
    kinds = {str(int(k)): int(c) for k, c in zip(*np.unique(meta["kind"], return_counts=True))}
    counts = {"experts": n_experts, "entries": int(len(p2)), "entries_by_kind": kinds,
              "vocabularies": [int(k) for k in cfg.vocab_sizes if "file" in vocabs[str(k)]]}
    write_manifest(out_dir, stage="build-bank", config=to_dict(cfg), inputs=inputs, counts=counts,
                   extra={"vocabularies": vocabs,
                          "shard_manifests": {str(d): read_manifest(d).get("counts", {}) for d in dirs}})
    eprint(f"build-bank: {len(p2)} entries ({n_experts} experts), vocabularies {counts['vocabularies']} -> {out_dir}")
    if not counts["vocabularies"]:
        raise ValueError(f"none of the requested vocabularies {list(cfg.vocab_sizes)} could be built from "
                         f"{len(p2)} bank entries; the bank itself was written to {out_dir}")
    return json.loads((out_dir / "manifest.json").read_text())


def _get(cov: Any, key: str) -> float:
    try:
        return float(cov[key])
    except (KeyError, TypeError):
        return float("nan")
