"""``dawam-pipeline label``: PDM factor labels of a trajectory set in every scene of a shard directory.

Work unit = one shard. Outputs per shard (under ``labels/<split>/``): ``<stem>.vocab.npy`` (scenes × K × factors,
float16), ``<stem>.expert.npy`` (scenes × factors, float16) and ``<stem>.done.json`` (written last: the unit's
completion record). Factor columns are :class:`pipeline.pdm.LabelCol`, recorded by name in the manifest.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.common import atomic_save_npy, atomic_write_json, eprint, read_manifest, sha256_file, write_manifest
from pipeline.config import field_help, manifest_config
from pipeline.parallel import collect, map_units
from pipeline.pdm import LabelCol, build_context, score
from pipeline.shard import iter_shard, list_shards

LABEL_FORMAT_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class LabelStageConfig:
    """Config of the label stage (``[label]`` table)."""

    mode: Literal["v1", "v2"] = field_help("v1 = NAVSIM v1.1 PDMS (default), v2 = EPDMS without EC", default="v1")
    split: str = field_help("label only this split (empty = all)", default="")
    workers: int = field_help("parallel workers (0 = inline)", default=0)
    backend: Literal["", "serial", "process", "ray"] = field_help(
        "executor: process pool or Ray tasks (same per-shard function)", default="")
    force: bool = field_help("relabel shards that are already done", default=False)

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be >= 0")


def load_trajectories(path: str | Path) -> np.ndarray:
    """A K×T×3 trajectory set (.npy, no pickle) with a clear error for anything else."""
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such trajectory file") from None
    except ValueError as e:
        raise ValueError(f"{path}: not a plain .npy array ({e})") from None
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1:
        raise ValueError(f"{path}: expected K×T×3 poses (x, y, heading), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: trajectories contain NaN/inf")
    return arr.astype(np.float64)


def label_scenes(scenes: Any, trajectories: np.ndarray, mode: str = "v1") -> tuple[np.ndarray, np.ndarray]:
    """Label ``trajectories`` (K×8×3) and each scene's expert in every scene → (S, K, F), (S, F) float32."""
    vocab_rows, expert_rows = [], []
    for scene in scenes:
        ctx = build_context(scene.world, ego=scene.ego_spec, mode=mode)
        cands = np.concatenate([trajectories, scene.expert_future[None].astype(np.float64)], 0)
        m = score(ctx, cands).matrix(np.float32)
        vocab_rows.append(m[:-1])
        expert_rows.append(m[-1])
    k = trajectories.shape[0]
    if not vocab_rows:
        return np.zeros((0, k, len(LabelCol)), np.float32), np.zeros((0, len(LabelCol)), np.float32)
    return np.stack(vocab_rows), np.stack(expert_rows)


@dataclass(frozen=True)
class _Unit:
    shard: Path
    split: str
    out_dir: Path
    vocab_path: Path
    vocab_sha: str
    mode: str
    force: bool


def _label_one(unit: _Unit) -> dict[str, Any]:
    stem = unit.shard.name.removesuffix(".tar")
    base = unit.out_dir / "labels" / unit.split
    done = base / f"{stem}.done.json"
    shard_sha = sha256_file(unit.shard)
    if done.exists() and not unit.force:
        rec = json.loads(done.read_text())
        if rec.get("shard_sha256") == shard_sha and rec.get("vocab_sha256") == unit.vocab_sha and \
                rec.get("mode") == unit.mode:
            return rec | {"resumed": True}
    traj = load_trajectories(unit.vocab_path)
    scenes = list(iter_shard(unit.shard))
    vocab_labels, expert_labels = label_scenes(scenes, traj, unit.mode)
    atomic_save_npy(base / f"{stem}.vocab.npy", vocab_labels.astype(np.float16))
    atomic_save_npy(base / f"{stem}.expert.npy", expert_labels.astype(np.float16))
    rec = {
        "shard": str(unit.shard), "shard_sha256": shard_sha, "vocab_sha256": unit.vocab_sha, "mode": unit.mode,
        "split": unit.split, "vocab_file": f"labels/{unit.split}/{stem}.vocab.npy",
        "expert_file": f"labels/{unit.split}/{stem}.expert.npy", "num_scenes": len(scenes),
        "scene_ids": [s.obs.scene_id for s in scenes],
        "expert_pdms_mean": float(expert_labels[:, LabelCol.PDMS].mean()) if len(scenes) else None,
    }
    atomic_write_json(done, rec)
    return rec


def run_label(shard_dir: str | Path, vocab: str | Path, out_dir: str | Path, cfg: LabelStageConfig
              ) -> dict[str, Any]:
    shard_dir, out_dir, vocab = Path(shard_dir), Path(out_dir), Path(vocab)
    traj = load_trajectories(vocab)  # validate before starting workers
    shards = list_shards(shard_dir, cfg.split or None)
    if not shards:
        raise FileNotFoundError(f"{shard_dir}: no shards" + (f" of split {cfg.split!r}" if cfg.split else ""))
    vocab_sha = sha256_file(vocab)
    units = [_Unit(s.path, s.split, out_dir, vocab, vocab_sha, cfg.mode, cfg.force) for s in shards]
    results = map_units(_label_one, units, workers=cfg.workers, backend=cfg.backend or None, desc="label",
                        unit="shard")
    entries, rejected, resumed = collect(results, [u.shard for u in units], "label")
    n_scenes = sum(e["num_scenes"] for e in entries)
    pdms = [e["expert_pdms_mean"] * e["num_scenes"] for e in entries if e["expert_pdms_mean"] is not None]
    counts = {"shards": len(shards), "shards_labelled": len(entries), "scenes": n_scenes,
              "candidates": int(traj.shape[0]), "labels": n_scenes * (int(traj.shape[0]) + 1),
              "expert_pdms_mean": (sum(pdms) / n_scenes) if n_scenes else None}
    src = read_manifest(shard_dir)
    write_manifest(
        out_dir, stage="label", config=manifest_config(cfg),
        inputs={str(vocab): vocab_sha} | {e["shard"]: e["shard_sha256"] for e in entries},
        counts=counts, rejected=rejected,
        extra={"label_format_version": LABEL_FORMAT_VERSION, "columns": [c.name for c in LabelCol],
               "dtype": "float16", "vocab": str(vocab), "vocab_shape": list(traj.shape),
               "shard_dir": str(shard_dir), "shard_manifest_counts": src.get("counts", {}),
               "shards": entries},
    )
    eprint(f"label: {n_scenes} scenes × {traj.shape[0]} candidates in {len(entries)}/{len(shards)} shards "
           f"({resumed} already done), expert mean PDMS {counts['expert_pdms_mean'] or float('nan'):.3f} -> {out_dir}")
    return read_manifest(out_dir)


class LabelTable:
    """Random access to labels of a label directory, aligned with a :class:`pipeline.shard.SceneDataset`."""

    def __init__(self, label_dir: str | Path):
        self.label_dir = Path(label_dir)
        man = read_manifest(self.label_dir)
        self.columns: list[str] = man["columns"]
        self._by_scene: dict[str, tuple[int, int]] = {}
        self._vocab: list[np.ndarray] = []
        self._expert: list[np.ndarray] = []
        for si, e in enumerate(man["shards"]):
            self._vocab.append(np.load(self.label_dir / e["vocab_file"], mmap_mode="r", allow_pickle=False))
            self._expert.append(np.load(self.label_dir / e["expert_file"], mmap_mode="r", allow_pickle=False))
            for r, sid in enumerate(e["scene_ids"]):
                self._by_scene[sid] = (si, r)

    def __contains__(self, scene_id: str) -> bool:
        return scene_id in self._by_scene

    def vocab_labels(self, scene_id: str) -> np.ndarray:
        si, r = self._by_scene[scene_id]
        return np.asarray(self._vocab[si][r], np.float32)

    def expert_labels(self, scene_id: str) -> np.ndarray:
        si, r = self._by_scene[scene_id]
        return np.asarray(self._expert[si][r], np.float32)
