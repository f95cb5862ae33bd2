"""``dawam-pipeline label``: PDM factor labels of a trajectory set in every scene of a shard directory.

Work unit = one shard (:mod:`pipeline.stages.runner`); the files are described in :mod:`pipeline.formats.labels`.
A shard is relabelled when it, the trajectory set or the mode changed, or when its label files were deleted or
altered. Before labelling, each shard is checked against the sha256 the shard manifest recorded for it.

The ego footprint is an explicit choice (``ego``): ``log`` scores each scene with the dimensions of the vehicle that
drove it (``Scene.ego_spec``: the Pacifica for NAVSIM and synthetic logs, the Ford Fusion for Argoverse 2);
``pacifica`` scores every scene with NAVSIM's Pacifica (5.176 x 2.297 m), the **NAVSIM-identical** choice. The two
differ only for logs whose vehicle is not a Pacifica (``docs/labels.md``, deliberate differences).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dawam_core.config import field_help, manifest_config
from dawam_core.console import eprint
from dawam_core.io import ArtifactError, atomic_save_npy, sha256_file
from dawam_core.manifest import read_manifest
from pipeline.formats.labels import LABEL_FORMAT_VERSION
from pipeline.formats.shard import ShardEntry, iter_shard, list_shards
from pipeline.pdm import LabelCol, label_scenes
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest
from pipeline.types import PACIFICA, Scene

EgoChoice = Literal["log", "pacifica"]


@dataclass(frozen=True, kw_only=True)
class LabelStageConfig:
    """Config of the label stage (``[label]`` table)."""

    mode: Literal["v1", "v2"] = field_help("v1 = NAVSIM v1.1 PDMS (default), v2 = EPDMS without EC", default="v1")
    ego: EgoChoice = field_help(
        "ego footprint: log = the logged vehicle's dimensions (each scene's ego_spec), pacifica = NAVSIM's Pacifica "
        "for every scene (NAVSIM-identical)", default="log")
    split: str = field_help("label only this split (empty = all)", default="")
    workers: int = field_help("parallel workers (0 = inline)", default=0)
    backend: Literal["", "serial", "process", "ray"] = field_help(
        "executor: process pool or Ray tasks (same per-shard function)", default="")
    force: bool = field_help("relabel shards that are already done", default=False)

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.ego not in ("log", "pacifica"):
            raise ValueError(f"ego must be 'log' or 'pacifica', got {self.ego!r}")


def load_trajectories(path: str | Path) -> np.ndarray:
    """A K×T×3 trajectory set (.npy, no pickle) with a clear error for anything else."""
    path = Path(path)
    if path.is_dir():
        raise ArtifactError(f"{path}: is a directory; pass a K×T×3 .npy file (e.g. BANK/vocab_4096.npy)")
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such trajectory file") from None
    except (ValueError, OSError, EOFError) as e:
        raise ArtifactError(f"{path}: not a plain .npy array ({e})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1:
        raise ArtifactError(f"{path}: expected K×T×3 poses (x, y, heading), got shape {getattr(arr, 'shape', None)}")
    if not np.all(np.isfinite(arr)):
        raise ArtifactError(f"{path}: trajectories contain NaN/inf")
    if np.abs(arr[..., :2]).max() > 1e4:
        raise ArtifactError(f"{path}: trajectories reach {np.abs(arr[..., :2]).max():.3g} m from t0 (expected poses "
                            "in the t0 rear-axle frame, metres)")
    return arr.astype(np.float64)


@dataclass(frozen=True)
class _Params:
    shard: ShardEntry
    shard_sha256: str
    vocab_path: Path
    mode: str
    ego: str = "log"


def check_shard_hash(shard: ShardEntry, want: str, out: Outputs) -> None:
    """The shard on disk is the one the shard manifest describes (catches any damaged or replaced byte); its hash
    is the one the runner computed for the unit key (input role ``shard``)."""
    if out.input_sha256["shard"] != want:
        raise ArtifactError(f"{shard.path}: content differs from the sha256 in its manifest (damaged or replaced "
                            "since convert; re-run convert)")


def with_ego(scenes: list[Scene], ego: str) -> list[Scene]:
    """The scenes as the labeler should see them under the ``ego`` choice (``log``: unchanged; ``pacifica``: every
    scene's ``ego_spec`` replaced by NAVSIM's Pacifica)."""
    if ego == "log":
        return scenes
    if ego == "pacifica":
        return [dataclasses.replace(s, ego_spec=PACIFICA) for s in scenes]
    raise ValueError(f"ego must be 'log' or 'pacifica', got {ego!r}")


def _label_one(p: _Params, out: Outputs) -> dict[str, Any]:
    check_shard_hash(p.shard, p.shard_sha256, out)
    traj = load_trajectories(p.vocab_path)
    scenes = with_ego(list(iter_shard(p.shard.path, p.shard.num_scenes, p.shard.scene_ids)), p.ego)
    vocab_labels, expert_labels = label_scenes(scenes, traj, p.mode)
    stem = p.shard.path.name.removesuffix(".tar")
    vocab_rel, expert_rel = f"labels/{p.shard.split}/{stem}.vocab.npy", f"labels/{p.shard.split}/{stem}.expert.npy"
    atomic_save_npy(out.path(vocab_rel), vocab_labels.astype(np.float16))
    atomic_save_npy(out.path(expert_rel), expert_labels.astype(np.float16))
    return {
        "shard": str(p.shard.path), "shard_sha256": p.shard_sha256, "split": p.shard.split,
        "vocab_file": vocab_rel, "expert_file": expert_rel, "num_scenes": len(scenes),
        "scene_ids": [s.obs.scene_id for s in scenes],
        "expert_pdms_mean": float(expert_labels[:, LabelCol.PDMS].mean()) if len(scenes) else None,
        "ego": p.ego,
    }


def shard_hashes(shard_dir: Path) -> dict[str, str]:
    """``file`` → ``shard_sha256`` from a shard manifest (validated by :func:`list_shards` first)."""
    man = read_manifest(shard_dir, stage="convert")
    return {s["file"]: str(s.get("shard_sha256", "")) for s in man["shards"]}


def run_label(shard_dir: str | Path, vocab: str | Path, out_dir: str | Path, cfg: LabelStageConfig
              ) -> dict[str, Any]:
    shard_dir, out_dir, vocab = Path(shard_dir), Path(out_dir), Path(vocab)
    traj = load_trajectories(vocab)  # validate before starting workers
    shards = list_shards(shard_dir, cfg.split or None)
    if not shards:
        raise FileNotFoundError(f"{shard_dir}: no shards" + (f" of split {cfg.split!r}" if cfg.split else ""))
    hashes = shard_hashes(shard_dir)
    vocab_sha = sha256_file(vocab)
    units = []
    for s in shards:
        rel = str(s.path.relative_to(shard_dir))
        stem = s.path.name.removesuffix(".tar")
        units.append(Unit(name=str(s.path), record=f"labels/{s.split}/{stem}.done.json",
                          inputs=(("shard", str(s.path)), ("vocab", str(vocab))),
                          params=_Params(s, hashes[rel], vocab, cfg.mode, cfg.ego), key_extra={"split": s.split}))
    with stage_output(out_dir, "label"):
        result = run_stage("label", out_dir, units, _label_one, config={"mode": cfg.mode, "ego": cfg.ego},
                           format_version=LABEL_FORMAT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force, unit_word="shard")
        entries = result.summaries
        n_scenes = sum(e["num_scenes"] for e in entries)
        pdms = [e["expert_pdms_mean"] * e["num_scenes"] for e in entries if e["expert_pdms_mean"] is not None]
        counts = {"shards": len(shards), "shards_labelled": len(entries), "scenes": n_scenes,
                  "candidates": int(traj.shape[0]), "labels": n_scenes * (int(traj.shape[0]) + 1),
                  "expert_pdms_mean": (sum(pdms) / n_scenes) if n_scenes else None}
        src = read_manifest(shard_dir)
        write_stage_manifest(
            out_dir, "label", result, config=manifest_config(cfg),
            inputs={str(vocab): vocab_sha} | {e["shard"]: e["shard_sha256"] for e in entries}, counts=counts,
            extra={"label_format_version": LABEL_FORMAT_VERSION, "columns": [c.name for c in LabelCol],
                   "dtype": "float16", "vocab": str(vocab), "vocab_sha256": vocab_sha,
                   "vocab_shape": list(traj.shape), "shard_dir": str(shard_dir),
                   "shard_manifest_counts": src.get("counts", {}), "shards": entries},
        )
    eprint(f"label: {n_scenes} scenes × {traj.shape[0]} candidates in {len(entries)}/{len(shards)} shards "
           f"({result.resumed} already done, {len(result.rejected)} rejected), expert mean PDMS "
           f"{counts['expert_pdms_mean'] or float('nan'):.3f} -> {out_dir}")
    return read_manifest(out_dir)
