"""``dawam-pipeline import-av2``: Argoverse 2 sensor logs → layout-v1 MCAP logs (one work unit per log)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.common import eprint, sha256_file, write_manifest
from pipeline.parallel import map_units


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
    render_camera: bool
    force: bool


def _hash_dir(d: Path) -> dict[str, str]:
    return {str(f): sha256_file(f) for f in sorted(d.rglob("*")) if f.is_file() and f.suffix in (".feather", ".json", ".jpg")}


def _import_one(unit: _Unit) -> dict[str, Any]:
    from pipeline.av2 import import_av2_log
    from pipeline.logio import write_log

    out = unit.out_dir / f"av2_{unit.log_dir.name}.mcap"
    hashes = _hash_dir(unit.log_dir)
    if out.exists() and not unit.force:
        return {"file": out.name, "inputs": hashes, "resumed": True}
    log = import_av2_log(unit.log_dir, render_camera=unit.render_camera)
    write_log(log, out, command_source="derived")
    return {"file": out.name, "inputs": hashes, "resumed": False, "poses": int(len(log.pose_time_ns)),
            "agents_rows": int(len(log.agents.track_id)), "images": len(log.image_jpeg)}


def run_import_av2(log_dirs: list[Path], out_dir: Path, *, render_camera: bool = True, workers: int = 0,
                   force: bool = False) -> dict[str, Any]:
    out_dir = Path(out_dir)
    logs = find_av2_logs(log_dirs)
    if not logs:
        raise FileNotFoundError(f"no Argoverse 2 log directories (with annotations.feather) in {log_dirs}")
    units = [_Unit(d, out_dir, render_camera, force) for d in logs]
    results = map_units(_import_one, units, workers=workers, desc="import-av2", unit="log")
    inputs: dict[str, str] = {}
    written, rejected = [], []
    for u, r in zip(units, results):
        if r.ok and r.value:
            inputs.update(r.value["inputs"])
            written.append(r.value["file"])
        else:
            rejected.append({"input": str(u.log_dir), "reason": r.error})
            eprint(f"import-av2: rejected {u.log_dir}: {r.error}")
    counts = {"logs": len(logs), "logs_written": len(written), "logs_rejected": len(rejected)}
    write_manifest(out_dir, stage="import-av2", config={"render_camera": render_camera}, inputs=inputs,
                   counts=counts, rejected=rejected, extra={"logs": sorted(written)})
    eprint(f"import-av2: {len(written)}/{len(logs)} logs -> {out_dir}")
    return {"counts": counts, "rejected": rejected}
