"""``dawam-pipeline convert``: layout-v1 MCAP logs → scene shards (one shard per log).

Each log is one work unit: read and validate it, cut scenes, write ``shards/<split>/<log>.tar`` (+ ``.idx.npy``) and
finally ``<log>.done.json``, the unit's completion record. A rerun skips units whose record matches the input hash
and config, so an interrupted run resumes and finishes with the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import fnmatch
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.common import atomic_write_json, eprint, sha256_bytes, sha256_file, write_manifest
from pipeline.config import field_help, manifest_config, to_dict
from pipeline.parallel import Backend, collect, map_units
from pipeline.scenes import SceneConfig, cut_scenes
from pipeline.shard import SHARD_FORMAT_VERSION, write_shard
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

    def __post_init__(self) -> None:
        for rule in self.splits:
            if "=" not in rule or not rule.split("=", 1)[0]:
                raise ValueError(f"split rule {rule!r} must look like NAME=GLOB")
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
        else:
            out.add(p)
    return sorted(out)


@dataclass(frozen=True)
class _Unit:
    log_path: Path
    out_dir: Path
    split: str
    scenes_cfg: SceneConfig
    config_hash: str
    force: bool


def _unit_stem(log_path: Path) -> str:
    return log_path.stem


def _convert_one(unit: _Unit) -> dict[str, Any]:
    from pipeline.logio import read_log

    stem = _unit_stem(unit.log_path)
    rel = Path("shards") / unit.split / f"{stem}.tar"
    done = unit.out_dir / "shards" / unit.split / f"{stem}.done.json"
    input_hash = sha256_file(unit.log_path)
    if done.exists() and not unit.force:
        rec = json.loads(done.read_text())
        if rec.get("input_sha256") == input_hash and rec.get("config_hash") == unit.config_hash and \
                (unit.out_dir / rel).exists():
            rec["resumed"] = True
            return rec
    log = read_log(unit.log_path)
    scenes, skipped = cut_scenes(log, unit.scenes_cfg, split=unit.split)
    write_shard(unit.out_dir / rel, scenes)
    rec = {
        "input": str(unit.log_path),
        "input_sha256": input_hash,
        "config_hash": unit.config_hash,
        "file": str(rel),
        "split": unit.split,
        "log_id": log.log_id,
        "dataset": log.dataset,
        "num_scenes": len(scenes),
        "scene_ids": [s.obs.scene_id for s in scenes],
        "skipped": dict(sorted(skipped.items())),
        "shard_sha256": sha256_file(unit.out_dir / rel),
        "shard_bytes": (unit.out_dir / rel).stat().st_size,
    }
    atomic_write_json(done, rec)
    return rec


def run_convert(inputs: list[str | Path], out_dir: str | Path, cfg: ConvertConfig) -> dict[str, Any]:
    """Convert logs into a shard directory; returns the manifest dict. Bad logs are reported, not fatal."""
    out_dir = Path(out_dir)
    logs = expand_inputs(inputs)
    if not logs:
        raise FileNotFoundError(f"no .mcap logs found in {[str(p) for p in inputs]}")
    scene_hash = sha256_bytes(json.dumps(to_dict(cfg.scenes), sort_keys=True).encode())[:16]
    units = [_Unit(p, out_dir, cfg.split_of(p), cfg.scenes, scene_hash, cfg.force) for p in logs]
    stems = Counter(_unit_stem(p) for p in logs)
    dup = [s for s, n in stems.items() if n > 1]
    if dup:
        raise ValueError(f"log file names must be unique (they name the shards); duplicates: {dup}")
    backend: Backend | None = cfg.backend or None  # type: ignore[assignment]
    results = map_units(_convert_one, units, workers=cfg.workers, backend=backend, desc="convert", unit="log")
    records, rejected, resumed = collect(results, [u.log_path for u in units], "convert")
    inputs_hash = {rec["input"]: rec["input_sha256"] for rec in records}
    skipped: Counter[str] = Counter()
    for rec in records:
        skipped.update(rec["skipped"])
    shards = [{k: rec[k] for k in ("file", "split", "log_id", "dataset", "num_scenes", "scene_ids", "shard_sha256",
                                   "shard_bytes", "skipped")} for rec in records]
    shards.sort(key=lambda s: (s["split"], s["file"]))
    by_split = Counter()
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
    write_manifest(out_dir, stage="convert", config=manifest_config(cfg), inputs=inputs_hash, counts=counts, rejected=rejected,
                   extra={"layout_version": LAYOUT_VERSION, "shard_format_version": SHARD_FORMAT_VERSION,
                          "shards": shards})
    eprint(f"convert: {counts['scenes']} scenes from {len(shards)}/{len(logs)} logs "
           f"({resumed} already done, {len(rejected)} rejected) -> {out_dir}")
    return json.loads((out_dir / "manifest.json").read_text())
