"""``dawam-pipeline build-bank``: expert futures of shard directories → trajectory bank + k-means vocabularies."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bank.schema import INFO_FILE, META_FILE, POSES_10HZ_FILE, POSES_FILE
from dawam_core.config import field_help, to_dict
from dawam_core.console import eprint, progress
from dawam_core.manifest import read_manifest
from pipeline.formats.shard import SceneDataset, list_shards
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest
from pipeline.types import EgoStatusCol


@dataclass(frozen=True, kw_only=True)
class BuildBankConfig:
    """Config of build-bank (``[build_bank]`` table)."""

    vocab_sizes: tuple[int, ...] = field_help("vocabulary sizes K to cluster (k-means)",
                                              default=(256, 1024, 4096, 8192))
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
    poses, log_ids, scene_ids, t0s, speeds, commands = [], [], [], [], [], []
    for d in shard_dirs:
        ds = SceneDataset(d, split)
        for i in progress(range(len(ds)), total=len(ds), desc=f"collect {d.name}", unit="scene"):
            s = ds[i]
            poses.append(s.expert_future_10hz)
            log_ids.append(s.obs.log_id)
            scene_ids.append(s.obs.scene_id)
            t0s.append(int(s.obs.t0_ns))
            speeds.append(float(np.hypot(s.obs.ego_status[EgoStatusCol.VX], s.obs.ego_status[EgoStatusCol.VY])))
            commands.append(s.obs.driving_command)
        ds.close()
    n = len(poses)
    meta = {
        "log_id": np.array(log_ids, dtype=str) if n else np.zeros(0, "<U1"),
        "scene_id": np.array(scene_ids, dtype=str) if n else np.zeros(0, "<U1"),
        "t0_ns": np.array(t0s, np.int64),  # mining's same-drive exclusion (scene ids need not hold t0: NAVSIM's)
        "speed_mps": np.array(speeds, np.float32),
        "command": np.array(commands, np.int8),
        "kind": np.zeros(n, np.int8),
        "param": np.zeros(n, np.float32),
    }
    return (np.stack(poses).astype(np.float32) if n else np.zeros((0, 40, 3), np.float32)), meta


BANK_STAGE_VERSION = 2  # 2: t0_ns in the metadata


@dataclass(frozen=True)
class _BankParams:
    shard_dirs: tuple[Path, ...]
    cfg: BuildBankConfig


def _bank_unit(p: _BankParams, out: Outputs) -> dict[str, Any]:
    from bank.augment import augment_experts
    from bank.io import write_bank

    cfg = p.cfg
    p10, meta = collect_experts(list(p.shard_dirs), cfg.split or None)
    n_experts = len(p10)
    if n_experts == 0:
        raise ValueError(f"no scenes of split {cfg.split!r} in {[str(d) for d in p.shard_dirs]}")
    p2, p10, meta = augment_experts(p10, meta, mirrored=cfg.mirrored, lateral_offsets_m=cfg.lateral_offsets_m,
                                    longitudinal_scales=cfg.longitudinal_scales,
                                    heading_offsets_rad=cfg.heading_offsets_rad)
    for name in (POSES_FILE, POSES_10HZ_FILE, META_FILE, INFO_FILE):
        out.path(name)
    write_bank(out.out_dir, p2, p10, meta, {"config": to_dict(cfg), "shard_dirs": [str(d) for d in p.shard_dirs],
                                            "num_experts": n_experts})
    kinds = {str(int(k)): int(c) for k, c in zip(*np.unique(meta["kind"], return_counts=True))}
    return {"experts": n_experts, "entries": int(len(p2)), "entries_by_kind": kinds}


@dataclass(frozen=True)
class _VocabParams:
    k: int
    num_experts: int
    cfg: BuildBankConfig


def _vocab_unit(p: _VocabParams, out: Outputs) -> dict[str, Any]:
    from bank.io import load_bank, write_vocab
    from bank.kmeans import build_vocabulary, coverage

    p2 = np.asarray(load_bank(out.out_dir, mmap=False).poses)
    if p.k > len(p2):
        eprint(f"build-bank: skipping vocab_{p.k}: only {len(p2)} bank entries (augment with --mirrored, "
               "--lateral-offsets-m=..., --longitudinal-scales=..., or ask for a smaller K)")
        return {"skipped": f"only {len(p2)} bank entries"}
    vocab = build_vocabulary(p2, p.k, seed=p.cfg.seed, iters=p.cfg.kmeans_iters, device=p.cfg.device)
    path = write_vocab(out.out_dir, vocab)
    cov = coverage(p2[:p.num_experts], vocab)
    eprint(f"build-bank: vocab_{p.k}: expert→nearest entry ADE p50 {_get(cov, 'p50'):.3f} m, "
           f"p90 {_get(cov, 'p90'):.3f} m, max {_get(cov, 'max'):.3f} m")
    return {"file": path.name, "sha256": out.sha256(path.name), "coverage_ade_m": cov}


def run_build_bank(shard_dirs: list[str | Path], out_dir: str | Path, cfg: BuildBankConfig) -> dict[str, Any]:
    """Collect and augment the experts of ``shard_dirs`` into a bank, then cluster each vocabulary; resumable: the
    bank is rebuilt when a shard or the collection config changed, a vocabulary when the bank or its k-means
    settings changed (or a file was deleted or altered)."""
    dirs = [Path(d) for d in shard_dirs]
    out_dir = Path(out_dir)
    shards = [s for d in dirs for s in list_shards(d, cfg.split or None)]  # validates every shard directory
    bank_cfg = {k: v for k, v in to_dict(cfg).items() if k not in ("vocab_sizes", "seed", "kmeans_iters", "device")}
    bank_unit = Unit(name="bank", record="bank.done.json", inputs=tuple((str(s.path), str(s.path)) for s in shards),
                     params=_BankParams(tuple(dirs), cfg))
    with stage_output(out_dir, "build-bank"):
        res = run_stage("build-bank", out_dir, [bank_unit], _bank_unit, config=bank_cfg,
                        format_version=BANK_STAGE_VERSION, unit_word="bank")
        if res.rejected:  # the bank is the one unit everything else needs
            raise ValueError(res.rejected[0]["reason"].partition(": ")[2] or res.rejected[0]["reason"])
        bank = res.summaries[0]
        vocab_units = [Unit(name=f"vocab_{k}", record=f"vocab_{k}.done.json",
                            inputs=(("bank", str(out_dir / INFO_FILE)),),
                            params=_VocabParams(int(k), bank["experts"], cfg), key_extra={"k": int(k)})
                       for k in cfg.vocab_sizes]
        vres = run_stage("build-bank", out_dir, vocab_units, _vocab_unit,
                         config={"seed": cfg.seed, "kmeans_iters": cfg.kmeans_iters}, format_version=BANK_STAGE_VERSION,
                         unit_word="vocabulary")
        vocabs = {str(k): v for k, v in zip(cfg.vocab_sizes, vres.summaries)}
        counts = {"experts": bank["experts"], "entries": bank["entries"], "entries_by_kind": bank["entries_by_kind"],
                  "vocabularies": [int(k) for k in cfg.vocab_sizes if "file" in vocabs.get(str(k), {})]}
        result = dataclasses.replace(vres, rejected=res.rejected + vres.rejected, resumed=res.resumed + vres.resumed,
                                     total=res.total + vres.total)
        write_stage_manifest(out_dir, "build-bank", result, config=to_dict(cfg), inputs=res.input_hashes,
                             counts=counts,
                             extra={"vocabularies": vocabs,
                                    "shard_manifests": {str(d): read_manifest(d).get("counts", {}) for d in dirs}})
    eprint(f"build-bank: {bank['entries']} entries ({bank['experts']} experts), vocabularies {counts['vocabularies']} "
           f"({result.resumed} of {result.total} units already done) -> {out_dir}")
    if not counts["vocabularies"]:
        raise ValueError(f"none of the requested vocabularies {list(cfg.vocab_sizes)} could be built from "
                         f"{bank['entries']} bank entries; the bank itself was written to {out_dir}")
    return read_manifest(out_dir)


def _get(cov: Any, key: str) -> float:
    try:
        return float(cov[key])
    except (KeyError, TypeError):
        return float("nan")
