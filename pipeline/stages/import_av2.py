"""``dawam-pipeline import-av2``: Argoverse 2 sensor logs → layout-v1 MCAP logs (one runner unit per log, keyed by
the content of every file the importer reads and the import config)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.config import field_help, manifest_config
from dawam_core.console import eprint
from dawam_core.io import safe_name
from dawam_core.manifest import read_manifest
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest


@dataclass(frozen=True, kw_only=True)
class ImportAv2Config:
    """Config of import-av2 (``[import_av2]`` table)."""

    render_camera: bool = field_help("render the front camera from the log's geometry when it has no images",
                                     default=True)
    jpeg_quality: int = field_help("JPEG quality of rendered frames (1-100)", default=90)
    undistort_images: bool = field_help(
        "undistort camera images with the calibration's k1..k3 (off: AV2 images are already rectified, kept byte "
        "for byte)", default=False)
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


AV2_IMPORT_VERSION = 1


def _log_files(d: Path) -> tuple[tuple[str, str], ...]:
    """The files of an AV2 log directory that the importer reads, as runner inputs (role = path inside the log)."""
    files = sorted(f for f in d.rglob("*") if f.is_file() and f.suffix in (".feather", ".json", ".jpg"))
    return tuple((str(f.relative_to(d)), str(f)) for f in files)


@dataclass(frozen=True)
class _Params:
    log_dir: Path
    cfg: ImportAv2Config


def _import_one(p: _Params, out: Outputs) -> dict[str, Any]:
    from pipeline.log import write_log
    from pipeline.sources.av2 import CommandRule, import_av2_log

    cfg = p.cfg
    rule = CommandRule(lookahead_m=cfg.command_lookahead_m, lookahead_s=cfg.command_lookahead_s,
                       turn_deg=cfg.command_turn_deg)
    log = import_av2_log(p.log_dir, render_camera=cfg.render_camera, command_rule=rule,
                         jpeg_quality=cfg.jpeg_quality, undistort_images=cfg.undistort_images)
    name = f"av2_{p.log_dir.name}.mcap"
    write_log(log, out.path(name))
    return {"file": name, "poses": int(len(log.pose_time_ns)), "agents_rows": int(len(log.agents.track_id)),
            "images": len(log.image_jpeg)}


def run_import_av2(log_dirs: list[Path], out_dir: Path, cfg: ImportAv2Config | None = None) -> dict[str, Any]:
    """Import every AV2 log found in ``log_dirs`` into ``out_dir``; returns the manifest."""
    cfg = cfg or ImportAv2Config()
    out_dir = Path(out_dir)
    logs = find_av2_logs(log_dirs)
    if not logs:
        raise FileNotFoundError(f"no Argoverse 2 log directories (with annotations.feather) in {log_dirs}")
    units = [Unit(name=str(d), record=f"av2_{safe_name(d.name, 'AV2 log directory name')}.done.json",
                  inputs=_log_files(d), params=_Params(d, cfg)) for d in logs]
    with stage_output(out_dir, "import-av2"):
        result = run_stage("import-av2", out_dir, units, _import_one, config=manifest_config(cfg),
                           format_version=AV2_IMPORT_VERSION, workers=cfg.workers, force=cfg.force, unit_word="log")
        written = sorted(rec["file"] for rec in result.summaries)
        counts = {"logs": len(logs), "logs_written": len(written), "logs_rejected": len(result.rejected)}
        write_stage_manifest(out_dir, "import-av2", result, config=manifest_config(cfg), inputs=result.input_hashes,
                             counts=counts, extra={"logs": written})
    eprint(f"import-av2: {len(written)}/{len(logs)} logs ({result.resumed} already there, {len(result.rejected)} "
           f"rejected) -> {out_dir}")
    return read_manifest(out_dir)
