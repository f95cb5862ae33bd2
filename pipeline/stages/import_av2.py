"""``dawam-pipeline import-av2``: Argoverse 2 sensor logs → layout-v1 MCAP logs (one work unit per log)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.config import field_help, manifest_config
from dawam_core.console import eprint
from dawam_core.io import sha256_file
from dawam_core.manifest import write_manifest
from pipeline.stages.parallel import collect, map_units


@dataclass(frozen=True, kw_only=True)
class ImportAv2Config:
    """Config of import-av2 (``[import_av2]`` table)."""

    render_camera: bool = field_help("render the front camera from the log's geometry when it has no images",
                                     default=True)
    jpeg_quality: int = field_help("JPEG quality of rendered frames (1-100)", default=90)
    command_lookahead_m: float = field_help("driving command: look-ahead distance along the ego path", default=25.0)
    command_lookahead_s: float = field_help("driving command: minimum look-ahead time", default=3.0)
    command_turn_deg: float = field_help("driving command: heading change that makes a LEFT/RIGHT", default=20.0)
    workers: int = field_help("worker processes (0 = inline)", default=0)
    force: bool = field_help("rewrite logs that already exist", default=False)

    def __post_init__(self) -> None:
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")
        if self.command_lookahead_m <= 0 or self.command_lookahead_s <= 0 or not 0 < self.command_turn_deg < 180:
            raise ValueError("command look-aheads must be > 0 and command_turn_deg in (0, 180)")
        if self.workers < 0:
            raise ValueError("workers must be >= 0")


def _is_av2_log(p: Path) -> bool:
    return (p / "annotations.feather").exists() or (p / "city_SE3_egovehicle.feather").exists()


def find_av2_logs(paths: list[Path]) -> list[Path]:
    """Log directories as given, or the log directories directly inside a given folder."""
    out: set[Path] = set()
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such directory")
        if _is_av2_log(p):
            out.add(p)
        elif p.is_dir():
            out.update(q for q in p.iterdir() if q.is_dir() and _is_av2_log(q))
    return sorted(out)


@dataclass(frozen=True)
class _Unit:
    log_dir: Path
    out_dir: Path
    cfg: ImportAv2Config


def _hash_dir(d: Path) -> dict[str, str]:
    return {str(f): sha256_file(f) for f in sorted(d.rglob("*")) if f.is_file() and f.suffix in (".feather", ".json", ".jpg")}


def _import_one(unit: _Unit) -> dict[str, Any]:
    from pipeline.log import write_log
    from pipeline.sources.av2 import CommandRule, import_av2_log

    cfg = unit.cfg
    out = unit.out_dir / f"av2_{unit.log_dir.name}.mcap"
    hashes = _hash_dir(unit.log_dir)
    if out.exists() and not cfg.force:
        return {"file": out.name, "inputs": hashes, "resumed": True}
    rule = CommandRule(lookahead_m=cfg.command_lookahead_m, lookahead_s=cfg.command_lookahead_s,
                       turn_deg=cfg.command_turn_deg)
    log = import_av2_log(unit.log_dir, render_camera=cfg.render_camera, command_rule=rule,
                         jpeg_quality=cfg.jpeg_quality)
    write_log(log, out)
    return {"file": out.name, "inputs": hashes, "resumed": False, "poses": int(len(log.pose_time_ns)),
            "agents_rows": int(len(log.agents.track_id)), "images": len(log.image_jpeg)}


def run_import_av2(log_dirs: list[Path], out_dir: Path, cfg: ImportAv2Config | None = None) -> dict[str, Any]:
    cfg = cfg or ImportAv2Config()
    out_dir = Path(out_dir)
    logs = find_av2_logs(log_dirs)
    if not logs:
        raise FileNotFoundError(f"no Argoverse 2 log directories (with annotations.feather) in {log_dirs}")
    units = [_Unit(d, out_dir, cfg) for d in logs]
    results = map_units(_import_one, units, workers=cfg.workers, desc="import-av2", unit="log")
    records, rejected, resumed = collect(results, logs, "import-av2")
    inputs = {path: sha for rec in records for path, sha in rec["inputs"].items()}
    written = [rec["file"] for rec in records]
    counts = {"logs": len(logs), "logs_written": len(written), "logs_rejected": len(rejected)}
    write_manifest(out_dir, stage="import-av2", config=manifest_config(cfg), inputs=inputs,
                   counts=counts, rejected=rejected, extra={"logs": sorted(written)})
    eprint(f"import-av2: {len(written)}/{len(logs)} logs ({resumed} already there) -> {out_dir}")
    return {"counts": counts, "rejected": rejected}
