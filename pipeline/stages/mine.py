"""``dawam-pipeline mine``: hard negatives of every scene of a shard directory (algorithm: :mod:`pipeline.mining`).

Work unit = one shard (:mod:`pipeline.stages.runner`), keyed by the shard, the bank (its ``bank.json``, which holds
the sha256 of every bank file) and the mining config. Outputs: ``negatives/<split>/<stem>.npz``
(:mod:`pipeline.formats.negatives`) and the unit's completion record. ``manifest.json`` summarises the run (scenes
with >= 1 negative, counts per failure kind, distance histogram) and records ``shard_dir``/``bank_dir`` so
``inspect`` can find the scenes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bank.schema import INFO_FILE
from dawam_core.config import manifest_config
from dawam_core.console import eprint
from dawam_core.io import atomic_save_npz
from dawam_core.manifest import read_manifest
from pipeline.formats.negatives import MINE_FORMAT_VERSION, NEG_ARRAYS, pack_negatives
from pipeline.formats.shard import ShardEntry, iter_shard, list_shards
from pipeline.mining import FAILURE_NAMES, MineConfig, bank_handle, bank_sha, mine_scene, retrieve_for_scenes
from pipeline.pdm import LabelCol
from pipeline.pdm.labels import LABELER_VERSION
from pipeline.stages.label import check_shard_hash, shard_hashes
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest


def distance_edges(cfg: MineConfig, bins: int = 10) -> np.ndarray:
    return np.linspace(0.0, cfg.eps_geo, bins + 1)


@dataclass(frozen=True)
class _Params:
    shard: ShardEntry
    shard_sha256: str
    bank_dir: Path
    cfg: MineConfig


def _mine_one(p: _Params, out: Outputs) -> dict[str, Any]:
    cfg = p.cfg
    check_shard_hash(p.shard, p.shard_sha256, out)
    columns = [c.name for c in LabelCol]
    bank = bank_handle(p.bank_dir, cfg.distance)
    scenes = list(iter_shard(p.shard.path, p.shard.num_scenes, p.shard.scene_ids))
    hits = retrieve_for_scenes(scenes, bank, cfg)
    results = [mine_scene(s, bank.poses[i], i, d, bank.kind[i], cfg, columns) for s, (d, i) in zip(scenes, hits)]
    arrays = pack_negatives(scenes, results, columns)
    stem = p.shard.path.name.removesuffix(".tar")
    rel = f"negatives/{p.shard.split}/{stem}.npz"
    atomic_save_npz(out.path(rel), arrays)
    kinds = arrays["failure"]
    per_scene = np.bincount(arrays["scene_row"], minlength=len(scenes)) if len(scenes) else np.zeros(0, np.int64)
    return {
        "shard": str(p.shard.path), "shard_sha256": p.shard_sha256, "bank_sha256": bank.sha, "split": p.shard.split,
        "neg_file": rel, "num_scenes": len(scenes), "scene_ids": [s.obs.scene_id for s in scenes],
        "counts": {
            "negatives": int(len(kinds)), "scenes_with_negatives": int(np.count_nonzero(per_scene)),
            "bank_candidates": int(sum(r.num_bank for r in results)),
            "perturb_candidates": int(sum(r.num_perturb for r in results)),
            "from_perturbation": int(np.count_nonzero(arrays["source"] == "perturbation")),
            "per_kind": {n: int(np.count_nonzero(kinds == n)) for n in FAILURE_NAMES},
        },
        "distance_hist": np.histogram(arrays["dist_m"], bins=distance_edges(cfg))[0].tolist(),
        "negatives_per_scene": per_scene.tolist(),
    }


def run_mine(shard_dir: str | Path, bank_dir: str | Path, out_dir: str | Path, cfg: MineConfig) -> dict[str, Any]:
    """Mine every shard of ``shard_dir`` against the bank; resumable, deterministic."""
    shard_dir, bank_dir, out_dir = Path(shard_dir), Path(bank_dir), Path(out_dir)
    bsha = bank_sha(bank_dir)  # validate before starting workers
    bank_handle(bank_dir, cfg.distance)  # loads and verifies every bank file once, with a clear error
    shards = list_shards(shard_dir, cfg.split or None)
    if not shards:
        raise FileNotFoundError(f"{shard_dir}: no shards" + (f" of split {cfg.split!r}" if cfg.split else ""))
    hashes = shard_hashes(shard_dir)
    units = []
    for s in shards:
        stem = s.path.name.removesuffix(".tar")
        units.append(Unit(name=str(s.path), record=f"negatives/{s.split}/{stem}.done.json",
                          inputs=(("shard", str(s.path)), ("bank", str(bank_dir / INFO_FILE))),
                          params=_Params(s, hashes[str(s.path.relative_to(shard_dir))], bank_dir, cfg),
                          key_extra={"split": s.split}))
    with stage_output(out_dir, "mine"):
        result = run_stage("mine", out_dir, units, _mine_one,
                           config=cfg.mining_dict() | {"labeler_version": LABELER_VERSION},
                           format_version=MINE_FORMAT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force, unit_word="shard")
        entries = result.summaries
        n_scenes = sum(e["num_scenes"] for e in entries)
        per_kind = {n: sum(e["counts"]["per_kind"][n] for e in entries) for n in FAILURE_NAMES}
        n_neg = sum(e["counts"]["negatives"] for e in entries)
        with_neg = sum(e["counts"]["scenes_with_negatives"] for e in entries)
        hist = np.sum([e["distance_hist"] for e in entries], axis=0).tolist() if entries else []
        per_scene = np.concatenate([np.asarray(e["negatives_per_scene"], np.int64) for e in entries]) if entries \
            else np.zeros(0, np.int64)
        counts = {
            "shards": len(shards), "shards_mined": len(entries), "scenes": n_scenes,
            "scenes_with_negatives": with_neg, "negatives": n_neg,
            "bank_candidates": sum(e["counts"]["bank_candidates"] for e in entries),
            "perturb_candidates": sum(e["counts"]["perturb_candidates"] for e in entries),
            "from_perturbation": sum(e["counts"]["from_perturbation"] for e in entries),
            "per_kind": per_kind,
        }
        write_stage_manifest(
            out_dir, "mine", result, config=manifest_config(cfg),
            inputs={str(bank_dir / INFO_FILE): bsha} | {e["shard"]: e["shard_sha256"] for e in entries},
            counts=counts,
            extra={"mine_format_version": MINE_FORMAT_VERSION, "labeler_version": LABELER_VERSION,
                   "columns": [c.name for c in LabelCol],
                   "arrays": NEG_ARRAYS, "failure_kinds": list(FAILURE_NAMES),
                   "shard_dir": str(shard_dir.resolve()), "bank_dir": str(bank_dir.resolve()),
                   "distance_histogram": {"edges_m": distance_edges(cfg).tolist(), "counts": hist},
                   "negatives_per_scene_histogram": np.bincount(per_scene, minlength=cfg.max_per_scene + 1).tolist(),
                   "fraction_scenes_with_negatives": (with_neg / n_scenes) if n_scenes else None,
                   "shards": entries},
        )
    mix = ", ".join(f"{n} {c}" for n, c in per_kind.items() if c)
    eprint(f"mine: {n_neg} negatives in {with_neg}/{n_scenes} scenes "
           f"({100.0 * with_neg / max(n_scenes, 1):.0f}%) from {len(entries)}/{len(shards)} shards "
           f"({result.resumed} already done, {len(result.rejected)} rejected){'; ' + mix if mix else ''} -> {out_dir}")
    return read_manifest(out_dir)
