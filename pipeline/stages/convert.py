"""``dawam-pipeline convert``: layout-v1 MCAP logs → scene shards (one shard per log).

Each log is one work unit of the stage runner (:mod:`pipeline.stages.runner`): read and validate it, cut scenes,
write ``shards/<split>/<log>.tar`` (+ ``.idx.npy``), then the unit's completion record. A rerun redoes exactly the
units whose log, scene config or split changed, or whose outputs were deleted or altered.

A log with an ``import-navsim`` sidecar beside it (``X.navsim.json`` next to ``X.mcap``; :mod:`pipeline.sources.
navsim.sidecar`) gives exactly NAVSIM's scenes: one per listed token, t0 at its initial frame, the token as scene id,
agents, ego status, route and centerline as NAVSIM's metric cache has them (:func:`pipeline.scenes.cut_navsim_scenes`).
The sidecar is then one of the unit's inputs (a change redoes the log).

Like NAVSIM's metric cache, convert also plans every scene's PDM-Closed EP reference once (``pdm_reference``, on by
default; :func:`pipeline.pdm.score.with_reference`) and stores it in the shard: label, mine and eval reuse it when
their footprint and mode match (v1, the scene's own ego), instead of planning it on every call.
"""

from __future__ import annotations

import dataclasses
import fnmatch
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.config import field_help, manifest_config, to_dict
from dawam_core.console import eprint
from dawam_core.io import ArtifactError, safe_name
from dawam_core.manifest import read_manifest
from pipeline.formats.shard import SHARD_FORMAT_VERSION, stored_world, write_shard
from pipeline.scenes import SceneConfig, cut_navsim_scenes, cut_scenes
from pipeline.sources.navsim.sidecar import sidecar_path
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest
from pipeline.types import LAYOUT_VERSION


@dataclass(frozen=True, kw_only=True)
class ConvertConfig:
    """Config of the convert stage (``[convert]`` table of a TOML file)."""

    scenes: SceneConfig = SceneConfig()
    splits: tuple[str, ...] = field_help(
        "split assignment rules NAME=GLOB matched against the log file name; first match wins", default=())
    default_split: str = field_help("split of logs that match no rule", default="train")
    workers: int = field_help("parallel worker processes (0 = inline)", default=0)
    backend: str = field_help("serial | process | ray", default="")
    force: bool = field_help("redo units that are already complete", default=False)
    navsim_scenes: bool = field_help(
        "logs with an import-navsim sidecar (X.navsim.json): cut exactly NAVSIM's scenes with its metric-cache route "
        "(off: a scene every stride_s, as for any log)", default=True)
    pdm_reference: bool = field_help(
        "plan each scene's PDM-Closed EP reference once (v1, the scene's own ego footprint) and store it in the "
        "shard: label, mine and eval then reuse it instead of planning it on every call (off: they plan it)",
        default=True)

    def __post_init__(self) -> None:
        for rule in self.splits:
            name, eq, pattern = rule.partition("=")
            if not eq or not name or not pattern:
                raise ValueError(f"split rule {rule!r} must look like NAME=GLOB")
            safe_name(name, f"split rule {rule!r}: split name")
        safe_name(self.default_split, "default_split")
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.backend not in ("", "serial", "process", "ray"):
            raise ValueError(f"backend {self.backend!r} must be serial, process or ray")

    def split_of(self, log_path: Path) -> str:
        for rule in self.splits:
            name, pattern = rule.split("=", 1)
            if fnmatch.fnmatch(log_path.name, pattern) or fnmatch.fnmatch(str(log_path), pattern):
                return name
        return self.default_split


def expand_inputs(paths: list[str | Path], suffix: str = ".mcap") -> list[Path]:
    """Files as given, plus files with ``suffix`` found (recursively) in given directories; sorted, unique."""
    out: set[Path] = set()
    for p in map(Path, paths):
        if p.is_dir():
            out.update(q for q in p.rglob(f"*{suffix}") if q.is_file())
        elif not p.exists():
            raise FileNotFoundError(f"{p}: no such log file or directory")
        else:
            out.add(p)
    return sorted(out)


@dataclass(frozen=True)
class _Params:
    log_path: Path
    split: str
    stem: str
    scenes_cfg: SceneConfig
    sidecar: Path | None = None
    pdm_reference: bool = True


def _convert_one(params: _Params, out: Outputs) -> dict[str, Any]:
    from pipeline.log import read_log

    log = read_log(params.log_path)
    if params.sidecar is not None:
        from pipeline.sources.navsim.sidecar import read_navsim_sidecar

        specs, not_cut = read_navsim_sidecar(params.sidecar)
        scenes, skipped = cut_navsim_scenes(log, specs, params.scenes_cfg, split=params.split)
        skipped.update({k: len(v) for k, v in not_cut.items()})
    else:
        scenes, skipped = cut_scenes(log, params.scenes_cfg, split=params.split)
    if params.pdm_reference:
        from pipeline.pdm.score import with_reference

        # planned on the world as the shard will return it, so that the labeler can reuse the poses bit for bit
        scenes = [dataclasses.replace(s, world=with_reference(stored_world(s.world), s.ego_spec)) for s in scenes]
    rel = f"shards/{params.split}/{params.stem}.tar"
    shard = out.path(rel)
    write_shard(shard, scenes)
    return {
        "input": str(params.log_path),
        "input_sha256": out.input_sha256["log"],
        "file": rel,
        "split": params.split,
        "log_id": log.log_id,
        "dataset": log.dataset,
        "scene_cut": "navsim" if params.sidecar is not None else "stride",
        "num_scenes": len(scenes),
        "scene_ids": [s.obs.scene_id for s in scenes],
        "skipped": dict(sorted(skipped.items())),
        "shard_sha256": out.sha256(rel),
        "index_sha256": out.sha256(f"{rel}.idx.npy"),
        "shard_bytes": shard.stat().st_size,
    }


def _reject_duplicate_logs(records: list[dict[str, Any]], rejected: list[dict[str, str]]) -> list[dict[str, Any]]:
    """Keep the first log of each ``log_id`` (input order); the same log under another file name would give the same
    scene ids twice, so later copies are rejected naming the first."""
    first: dict[str, str] = {}
    kept = []
    for rec in records:
        if rec["log_id"] in first:
            reason = f"log_id {rec['log_id']!r} was already converted from {first[rec['log_id']]} (same log twice?)"
            rejected.append({"input": rec["input"], "reason": reason})
            eprint(f"convert: rejected {rec['input']}: {reason}")
        else:
            first[rec["log_id"]] = rec["input"]
            kept.append(rec)
    return kept


def run_convert(inputs: list[str | Path], out_dir: str | Path, cfg: ConvertConfig) -> dict[str, Any]:
    """Convert logs into a shard directory; returns the manifest dict. Bad logs are reported, not fatal."""
    out_dir = Path(out_dir)
    logs = expand_inputs(inputs)
    if not logs:
        raise FileNotFoundError(f"no .mcap logs found in {[str(p) for p in inputs]}")
    stems = Counter(p.stem for p in logs)
    dup = sorted(s for s, n in stems.items() if n > 1)
    if dup:
        raise ValueError(f"log file names must be unique (they name the shards); duplicates: {dup}")
    units = []
    for p in logs:
        split = cfg.split_of(p)
        try:
            stem = safe_name(p.stem, "log file name")
        except ArtifactError as e:
            raise ValueError(f"{p}: {e}") from None
        inputs: tuple[tuple[str, str], ...] = (("log", str(p)),)
        side = sidecar_path(p) if cfg.navsim_scenes else None
        if side is not None and side.is_file():
            inputs += (("navsim_sidecar", str(side)),)
        else:
            side = None
        units.append(Unit(name=str(p), record=f"shards/{split}/{stem}.done.json", inputs=inputs,
                          params=_Params(p, split, stem, cfg.scenes, side, cfg.pdm_reference),
                          key_extra={"split": split}))
    with stage_output(out_dir, "convert"):
        unit_cfg: dict[str, Any] = {"scenes": to_dict(cfg.scenes)}
        if cfg.pdm_reference:  # the stored references belong to one labeler version
            from pipeline.pdm.labels import LABELER_VERSION

            unit_cfg["pdm_reference_labeler_version"] = LABELER_VERSION
        result = run_stage("convert", out_dir, units, _convert_one, config=unit_cfg,
                           format_version=SHARD_FORMAT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force, unit_word="log")
        rejected = list(result.rejected)
        records = _reject_duplicate_logs(result.summaries, rejected)
        skipped: Counter[str] = Counter()
        for rec in records:
            skipped.update(rec["skipped"])
        shards = [{k: rec[k] for k in ("file", "split", "log_id", "dataset", "num_scenes", "scene_ids",
                                       "shard_sha256", "index_sha256", "shard_bytes", "skipped")} for rec in records]
        shards.sort(key=lambda s: (s["split"], s["file"]))
        by_split: Counter[str] = Counter()
        for s in shards:
            by_split[s["split"]] += s["num_scenes"]
        counts = {
            "logs": len(logs),
            "logs_converted": len(shards),
            "logs_rejected": len(rejected),
            "scenes": sum(s["num_scenes"] for s in shards),
            "scenes_by_split": dict(sorted(by_split.items())),
            "skipped_t0": dict(sorted(skipped.items())),
            "bytes": sum(s["shard_bytes"] for s in shards),
        }
        result = dataclasses.replace(result, summaries=records, rejected=rejected)
        write_stage_manifest(out_dir, "convert", result, config=manifest_config(cfg),
                             inputs={rec["input"]: rec["input_sha256"] for rec in records}, counts=counts,
                             extra={"layout_version": LAYOUT_VERSION, "shard_format_version": SHARD_FORMAT_VERSION,
                                    "shards": shards})
    eprint(f"convert: {counts['scenes']} scenes from {len(shards)}/{len(logs)} logs "
           f"({result.resumed} already done, {len(rejected)} rejected) -> {out_dir}")
    return read_manifest(out_dir)
