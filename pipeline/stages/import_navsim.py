"""``dawam-pipeline import-navsim``: NAVSIM / OpenScene logs -> layout-v1 MCAP logs + a NAVSIM scene list.

One runner unit per log pickle, keyed by the content of the pickle, the nuPlan map file (and map version file) it
uses, its CAM_F0 sensor blobs, the import config and the scene tokens selected from it. Each unit writes
``navsim_<log>.mcap`` and ``navsim_<log>.navsim.json`` (the log's NAVSIM scenes with their t0s, and per frame the route
roadblocks, traffic lights and ego dynamic state the layout has no slot for). The manifest lists every scene (token,
log, t0) so that a later step can cut exactly NAVSIM's scenes; filter tokens found in no log are rejected inputs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawam_core.config import field_help, manifest_config
from dawam_core.console import eprint
from dawam_core.io import atomic_write_json, safe_name
from dawam_core.manifest import read_manifest
from pipeline.stages.runner import Outputs, Unit, run_stage, stage_output, write_stage_manifest

NAVSIM_IMPORT_VERSION = 2  # 2: per-scene metric_cache (route, centerline) in the sidecar


@dataclass(frozen=True, kw_only=True)
class ImportNavsimConfig:
    """Config of import-navsim (``[import_navsim]`` table)."""

    map_margin_m: float = field_help("map objects within this distance of the log's ego-path bounding box are kept",
                                     default=120.0)
    map_version: str = field_help("map version file name under --maps (without .json)", default="nuplan-maps-v1.0")
    jpeg_quality: int = field_help("JPEG quality of CAM_F0 frames re-encoded after undistortion (1-100)", default=95)
    undistort: bool = field_help("undistort CAM_F0 frames whose calibration has distortion (off: keep the raw pixels "
                                 "NAVSIM agents see, pinhole K only)", default=True)
    workers: int = field_help("worker processes (0 = inline)", default=0)
    backend: str = field_help("serial | process | ray (one log per task either way)", default="")
    force: bool = field_help("rewrite logs that already exist", default=False)

    def __post_init__(self) -> None:
        if not self.map_margin_m > 0:
            raise ValueError("map_margin_m must be > 0")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.backend not in ("", "serial", "process", "ray"):
            raise ValueError(f"backend {self.backend!r} must be serial, process or ray")
        safe_name(self.map_version, "map_version")


def find_navsim_logs(logs: Path) -> list[Path]:
    """The ``.pkl`` logs of a NAVSIM log folder (``navsim_logs/<split>``), or the one file given."""
    logs = Path(logs)
    if logs.is_file():
        return [logs]
    if not logs.is_dir():
        raise FileNotFoundError(f"{logs}: no such log folder or file")
    return sorted(p for p in logs.iterdir() if p.is_file() and p.suffix == ".pkl")


@dataclass(frozen=True)
class _Params:
    log_path: Path
    maps_root: Path
    sensor_blobs: Path | None
    scene_filter: Any
    tokens: tuple[str, ...]
    stem: str
    cfg: ImportNavsimConfig


def _import_one(p: _Params, out: Outputs) -> dict[str, Any]:
    from pipeline.log import write_log
    from pipeline.sources.navsim.openscene import import_openscene_log

    flt = dataclasses.replace(p.scene_filter, tokens=p.tokens, max_scenes=None)  # exactly the unit's scenes
    res = import_openscene_log(p.log_path, maps_root=p.maps_root, sensor_blobs=p.sensor_blobs,
                               scene_filter=flt, tokens=p.tokens, map_margin_m=p.cfg.map_margin_m,
                               map_version=p.cfg.map_version, jpeg_quality=p.cfg.jpeg_quality,
                               undistort=p.cfg.undistort)
    name = f"navsim_{p.stem}.mcap"
    write_log(res.log, out.path(name))
    side = f"navsim_{p.stem}.navsim.json"
    atomic_write_json(out.path(side), res.sidecar())
    return {"file": name, "sidecar": side, "log_name": res.log.log_id, "map_location": res.log.map_name,
            "map_version": res.map_version, "poses": int(len(res.log.pose_time_ns)),
            "agents_rows": int(len(res.log.agents.track_id)), "images": len(res.log.image_jpeg),
            "scenes": [{"token": s.token, "t0_ns": s.t0_ns, "frame_idx": s.frame_idx} for s in res.scenes],
            "unknown_categories": dict(sorted(res.unknown_categories.items()))}


def _unit_inputs(log_path: Path, frames: list[dict[str, Any]] | None, maps_root: Path, sensor_blobs: Path | None,
                 map_version: str) -> tuple[tuple[str, str], ...]:
    """The files a log's import reads (what keys the unit); the ones that cannot be found are left for the unit to
    report (its error names them)."""
    from pipeline.sources.navsim.nuplan_map import NuPlanMapError, map_path
    from pipeline.sources.navsim.openscene import front_camera_files

    inputs = [("log", str(log_path))]
    if frames is None:
        return tuple(inputs)
    version_file = maps_root / f"{map_version}.json"
    if version_file.is_file():
        inputs.append(("map_versions", str(version_file)))
    try:
        inputs.append(("map", str(map_path(maps_root, str(frames[0].get("map_location", "")), map_version))))
    except NuPlanMapError:
        pass
    if sensor_blobs is not None:
        for f in front_camera_files(frames, sensor_blobs):
            if f.is_file():
                inputs.append((f"blob:{f.relative_to(sensor_blobs)}", str(f)))
    return tuple(inputs)


def run_import_navsim(logs: Path, maps_root: Path, out_dir: Path, *, sensor_blobs: Path | None = None,
                      filter_path: Path | None = None, cfg: ImportNavsimConfig | None = None) -> dict[str, Any]:
    """Import the NAVSIM logs of ``logs`` (a ``navsim_logs/<split>`` folder or one ``.pkl``) into ``out_dir``;
    returns the manifest."""
    from pipeline.sources.navsim.openscene import SceneFilter, navsim_scenes, read_openscene_frames, read_scene_filter
    from pipeline.sources.navsim.pickles import PickleLoadError

    cfg = cfg or ImportNavsimConfig()
    out_dir, maps_root = Path(out_dir), Path(maps_root)
    if not maps_root.is_dir():
        raise FileNotFoundError(f"{maps_root}: no such maps folder (--maps, NAVSIM's $NUPLAN_MAPS_ROOT)")
    if sensor_blobs is not None and not Path(sensor_blobs).is_dir():
        raise FileNotFoundError(f"{sensor_blobs}: no such sensor-blobs folder (--sensor-blobs)")
    flt = read_scene_filter(filter_path) if filter_path is not None else SceneFilter()
    paths = find_navsim_logs(logs)
    if flt.log_names is not None:
        paths = [p for p in paths if p.stem in set(flt.log_names)]
    if not paths:
        raise FileNotFoundError(f"no NAVSIM log pickles (*.pkl) in {logs}"
                                + (" matching the filter's log_names" if flt.log_names is not None else ""))
    units, no_scenes, found = [], [], set()
    for p in paths:
        try:
            frames: list[dict[str, Any]] | None = read_openscene_frames(p)
        except (PickleLoadError, ValueError):
            frames = None  # the unit fails with the reason
        tokens: tuple[str, ...] = ()
        if frames is not None:
            tokens = tuple(s.token for s in navsim_scenes(frames, flt))
            if flt.max_scenes is not None:  # NAVSIM's max_scenes counts over all logs (here in file-name order)
                tokens = tokens[: max(0, flt.max_scenes - len(found))]
            if not tokens:
                no_scenes.append(str(p))
                continue
            found.update(tokens)
        stem = safe_name(p.stem, "NAVSIM log file name")
        units.append(Unit(name=str(p), record=f"navsim_{stem}.done.json",
                          inputs=_unit_inputs(p, frames, maps_root, sensor_blobs, cfg.map_version),
                          params=_Params(p, maps_root, sensor_blobs, flt, tokens, stem, cfg),
                          key_extra={"tokens": list(tokens), "camera": sensor_blobs is not None}))
    # The window rules key every unit; the tokens key only the log they select (Unit.key_extra), so editing a
    # token list re-imports only the logs whose scenes change.
    window_rules = {k: getattr(flt, k) for k in ("num_history_frames", "num_future_frames", "frame_interval",
                                                  "has_route", "max_scenes")}
    config = manifest_config(cfg) | {"scene_filter": window_rules}
    with stage_output(out_dir, "import-navsim"):
        result = run_stage("import-navsim", out_dir, units, _import_one, config=config,
                           format_version=NAVSIM_IMPORT_VERSION, workers=cfg.workers, backend=cfg.backend,
                           force=cfg.force,
                           unit_word="log")
        rejected = list(result.rejected)
        logs_rejected, missing = len(rejected), sorted(set(flt.tokens or ()) - found)
        for t in missing:
            reason = "scene token of the filter is in none of the logs (or its window is too short / has no route)"
            rejected.append({"input": f"token {t}", "reason": reason})
            eprint(f"import-navsim: rejected token {t}: {reason}")
        result = dataclasses.replace(result, rejected=rejected)
        written = sorted(rec["file"] for rec in result.summaries)
        scenes = sorted(({"token": s["token"], "log_name": rec["log_name"], "t0_ns": s["t0_ns"],
                          "frame_idx": s["frame_idx"], "file": rec["file"]}
                         for rec in result.summaries for s in rec["scenes"]), key=lambda s: (s["file"], s["t0_ns"]))
        counts = {"logs": len(paths), "logs_written": len(written), "logs_rejected": logs_rejected,
                  "logs_without_scenes": len(no_scenes), "scenes": len(scenes), "tokens_missing": len(missing)}
        write_stage_manifest(out_dir, "import-navsim", result, config=config, inputs=result.input_hashes,
                             counts=counts, extra={"logs": written, "scenes": scenes,
                                                   "logs_without_scenes": sorted(no_scenes),
                                                   "scene_filter": {"file": str(filter_path) if filter_path else "",
                                                                    "tokens": len(flt.tokens or ()),
                                                                    "log_names": len(flt.log_names or ()),
                                                                    "ignored_keys": list(flt.ignored_keys)}})
    eprint(f"import-navsim: {len(written)}/{len(paths)} logs, {len(scenes)} scenes ({result.resumed} already there, "
           f"{len(result.rejected)} rejected) -> {out_dir}")
    return read_manifest(out_dir)
