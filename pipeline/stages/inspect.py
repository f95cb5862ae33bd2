"""``dawam-pipeline inspect``: look at mined hard negatives: BEV PNGs, an HTML gallery with charts, or MCAP.

* ``inspect NEG_DIR --scene ID --out DIR``: ``DIR/<ID>.png`` (BEV + factor table + camera frames) and ``<ID>.html``.
* ``inspect NEG_DIR --out DIR``: a static gallery: ``index.html`` (one BEV thumbnail per scene with its factor table
  as HTML text, linking to ``scenes/<ID>.html`` with the full PNG and table and to ``mcap/<ID>.mcap``; scenes
  spread over logs, failure kinds and time), ``charts/*.png`` (failure kinds, distance to the expert, negatives per
  scene; matplotlib, Agg), ``summary.json``, and the same summary printed as a table.
* ``--format mcap``: ``<ID>.mcap`` per scene (layout v1 style topics in the scene frame plus ``/planning/expert`` and
  ``/planning/negatives`` line primitives, the ego box, filled drivable areas, and the camera calibration of the
  scene's log when the convert manifest's input log is still there) that opens in Foxglove.

The scenes come from the shard directory recorded in the negatives manifest (``shard_dir``).
"""

from __future__ import annotations

import html
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from dawam_core.config import field_help, to_dict
from dawam_core.console import eprint, progress
from dawam_core.io import (
    ArtifactError,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    safe_name,
    sha256_bytes,
    sha256_file,
)
from dawam_core.manifest import MANIFEST_NAME, read_manifest, write_manifest
from pipeline.formats.negatives import NegativeTable
from pipeline.log import LogValidationError, read_log_camera
from pipeline.render.inspection import (
    GALLERY_CSS,
    analyse_failures,
    html_table,
    png_bytes,
    render_scene_parts,
    render_thumbnail,
    scene_page,
    summarise,
    summary_table,
    table_rows,
    write_charts,
    write_scene_mcap,
)
from pipeline.stages.runner import stage_output
from pipeline.types import CameraInfo, Scene


@dataclass(frozen=True, kw_only=True)
class InspectConfig:
    """Config of the inspect stage (``[inspect]`` table)."""

    format: Literal["png", "mcap"] = field_help("png pictures (+ gallery) or an MCAP per scene for Foxglove",
                                                default="png")
    max_scenes: int = field_help("scenes in the gallery (scenes with negatives first)", default=200)
    size_px: int = field_help("BEV picture size (pixels, square)", default=800)
    range_m: float = field_help("metres spanned by the BEV picture", default=60.0)
    with_camera: bool = field_help("show the two input camera frames beside the BEV", default=True)
    thumb_px: int = field_help("gallery thumbnail height (pixels; the BEV alone, at most as wide)", default=320)
    only_with_negatives: bool = field_help("gallery: skip scenes without negatives", default=False)
    with_mcap: bool = field_help("gallery: also write mcap/<ID>.mcap per scene and link it from the pages",
                                 default=True)

    def __post_init__(self) -> None:
        if self.max_scenes < 1 or self.size_px < 200 or self.thumb_px < 32:
            raise ValueError("max_scenes must be >= 1, size_px >= 200, thumb_px >= 32")
        if not self.range_m > 0:
            raise ValueError("range_m must be > 0")


# ---------------------------------------------------------------------------------------------- scene access


class _Scenes:
    """Scene lookup by id in the shard directory recorded in the negatives manifest."""

    def __init__(self, table: NegativeTable):
        from pipeline.formats.shard import SceneDataset

        shard_dir = table.manifest.get("shard_dir")
        if not shard_dir or not Path(shard_dir).exists():
            raise FileNotFoundError(f"{table.neg_dir}: manifest shard_dir {shard_dir!r} does not exist (moved?)")
        self.ds = SceneDataset(shard_dir)
        known = {Path(s.path).name: s for s in self.ds.shards}
        for e in table.manifest.get("shards", []):  # the shards must still be the ones that were mined
            if Path(e.get("shard", "")).name not in known:
                raise ArtifactError(f"{table.neg_dir}: mined shard {e.get('shard')} is not in {shard_dir} any more")
        self.index = {sid: i for i, sid in enumerate(self.ds.scene_ids)}
        self._cameras: dict[str, CameraInfo | None] = {}
        self._logs_left: list[tuple[Path, str]] | None = None

    def log_t0(self, scene_id: str) -> tuple[str, int]:
        """(log id, t0 ns) of a scene, from its shard (scene ids need not hold them: NAVSIM's are tokens)."""
        obs = self.ds.observation(self.index[scene_id]) if scene_id in self.index else None
        return (obs.log_id, int(obs.t0_ns)) if obs is not None else _scene_log_t0(scene_id)

    def get(self, scene_id: str) -> Scene:
        if scene_id not in self.index:
            raise KeyError(f"scene {scene_id!r} is not in {self.ds.shard_dir}")
        return self.ds[self.index[scene_id]]

    def camera(self, log_id: str) -> CameraInfo | None:
        """The front-camera calibration of the log the scenes were cut from (shards keep the frames, not the
        calibration): found among the convert manifest's input logs, each checked against its recorded sha256 and
        read only for its metadata and camera topics. None (with a warning) when the log is gone or changed."""
        if self._logs_left is None:
            inputs = read_manifest(self.ds.shard_dir, stage="convert").get("inputs", {})
            if not isinstance(inputs, dict):
                raise ArtifactError(f"{self.ds.shard_dir}: manifest 'inputs' must be an object")
            stems = {Path(s.path).stem for s in self.ds.shards if s.log_id == log_id}
            # convert names a shard after its log file: try those logs first, the rest only if they fail
            self._logs_left = sorted(((Path(k), str(v)) for k, v in inputs.items()),
                                     key=lambda kv: (kv[0].stem not in stems, str(kv[0])))
        while log_id not in self._cameras and self._logs_left:
            path, sha = self._logs_left.pop(0)
            try:
                if not path.is_file():
                    raise FileNotFoundError("no such file (moved since convert?)")
                if sha256_file(path) != sha:
                    raise ArtifactError("sha256 differs from the one recorded by convert (changed since?)")
                found, cam = read_log_camera(path)
            except (OSError, ArtifactError, LogValidationError) as e:
                eprint(f"inspect: warning: log {path} gives no camera calibration: {' '.join(str(e).split())[:300]}")
                continue
            self._cameras.setdefault(found, cam)
        if log_id not in self._cameras:
            eprint(f"inspect: warning: no input log of {self.ds.shard_dir} is log {log_id!r}: the MCAP export has "
                   "no camera calibration")
            self._cameras[log_id] = None
        return self._cameras[log_id]


# ---------------------------------------------------------------------------------------------- stage


def _spread_order(t0s: list[int]) -> list[int]:
    """Indices of ``t0s`` in an order that spreads them out: the middle one first, then each next one as far as
    possible (in time) from those already taken; ties go to the earlier one. Consecutive t0s of a drive are
    near-duplicates, so a gallery should not show them side by side."""
    t = np.asarray(t0s, np.float64)
    if len(t) == 0:
        return []
    order = [int(np.argsort(t, kind="stable")[len(t) // 2])]
    gap = np.abs(t - t[order[0]])
    gap[order[0]] = -1
    while len(order) < len(t):
        j = int(np.argmax(gap))
        order.append(j)
        gap = np.minimum(gap, np.abs(t - t[j]))
        gap[order] = -1
    return order


def _round_robin(queues: list[list[str]]) -> list[str]:
    out, k = [], 0
    while any(k < len(q) for q in queues):
        out += [q[k] for q in queues if k < len(q)]
        k += 1
    return out


def _scene_log_t0(scene_id: str) -> tuple[str, int]:
    log, sep, t0 = scene_id.rpartition("__")
    return (log, int(t0)) if sep and t0.isdigit() else (scene_id, 0)


def _log_order(by_kind: dict[str, list[str]], limit: int,
               log_t0: Callable[[str], tuple[str, int]] = _scene_log_t0) -> list[str]:
    """One log's scenes with negatives: the dominant kinds in turn, each time the scene of that kind farthest in time
    from every scene already taken in this log (the first: the kind's middle t0), so that neither one kind nor
    neighbouring t0s (near-duplicates) fill the gallery."""
    queues = {k: sorted(v, key=lambda x: log_t0(x)[1]) for k, v in sorted(by_kind.items())}
    taken_t: list[int] = []
    out: list[str] = []
    while len(out) < limit and any(queues.values()):
        for kind in list(queues):
            q = queues[kind]
            if not q or len(out) >= limit:
                continue
            t = np.array([log_t0(x)[1] for x in q], np.float64)
            if taken_t:
                j = int(np.argmax(np.min(np.abs(t[:, None] - np.array(taken_t, np.float64)[None]), axis=1)))
            else:
                j = len(q) // 2
            out.append(q.pop(j))
            taken_t.append(int(t[j]))
    return out


def _choose_scenes(table: NegativeTable, cfg: InspectConfig,
                   log_t0: Callable[[str], tuple[str, int]] = _scene_log_t0) -> list[str]:
    """Scenes with negatives first, spread over logs, failure kinds and time: round-robin over logs, each log's
    scenes in :func:`_log_order`; then the scenes without negatives (spread in time, round-robin over logs).
    ``log_t0``: a scene's (log id, t0 ns) (default: parsed from ``<log>__<t0_ns>`` ids)."""
    groups: dict[str, dict[str, list[str]]] = {}
    without: dict[str, list[str]] = {}
    for sid in table.scene_ids:
        kinds = np.asarray(table.record(sid)["failure"]).astype(str)
        log, _ = log_t0(sid)
        if len(kinds):
            names, counts = np.unique(kinds, return_counts=True)
            groups.setdefault(log, {}).setdefault(str(names[np.argmax(counts)]), []).append(sid)
        else:
            without.setdefault(log, []).append(sid)

    def spread(ids: list[str]) -> list[str]:
        return [ids[i] for i in _spread_order([log_t0(x)[1] for x in ids])]

    with_neg = _round_robin([_log_order(kinds, cfg.max_scenes, log_t0) for _, kinds in sorted(groups.items())])
    rest = [] if cfg.only_with_negatives else _round_robin([spread(v) for _, v in sorted(without.items())])
    return (with_neg + rest)[: cfg.max_scenes]


def _safe(scene_id: str) -> str:
    """A file name for a scene id: the id itself when it is safe, else a sanitised form plus a hash (never a path)."""
    try:
        return safe_name(scene_id, "scene id")
    except ArtifactError:
        clean = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in scene_id)[:120]
        return f"{clean}_{sha256_bytes(scene_id.encode())[:8]}"


def run_inspect(neg_dir: str | Path, out_dir: str | Path, cfg: InspectConfig, scene: str | None = None
                ) -> dict[str, Any]:
    """Draw one scene (``scene``) or a gallery over the mined scenes; returns a summary of what was written."""
    neg_dir, out_dir = Path(neg_dir), Path(out_dir)
    table = NegativeTable(neg_dir)
    scenes = _Scenes(table)
    with stage_output(out_dir, "inspect"):
        result = _inspect(table, scenes, neg_dir, out_dir, cfg, scene)
        write_manifest(out_dir, stage="inspect", config=to_dict(cfg) | {"scene": scene},
                       inputs={str(neg_dir / MANIFEST_NAME): sha256_file(neg_dir / MANIFEST_NAME)},
                       counts={"files": len(result["files"]), "scenes": len(result.get("scenes", [scene]))},
                       extra={"files": sorted(str(Path(f).relative_to(out_dir)) for f in result["files"])})
    return result


def _inspect(table: NegativeTable, scenes: _Scenes, neg_dir: Path, out_dir: Path, cfg: InspectConfig,
             scene: str | None) -> dict[str, Any]:
    mode = str(table.manifest.get("config", {}).get("mode", "v1"))
    if scene is not None:
        if scene not in table:
            raise ValueError(f"{neg_dir}: scene {scene!r} was not mined (try `dawam-pipeline info {neg_dir}`)")
        sc, rec = scenes.get(scene), table.record(scene)
        if cfg.format == "mcap":
            p = out_dir / f"{_safe(scene)}.mcap"
            write_scene_mcap(p, sc, rec, camera=scenes.camera(sc.obs.log_id))
        else:
            p = out_dir / f"{_safe(scene)}.png"
            fail = analyse_failures(sc, rec)
            bev, panel = render_scene_parts(sc, rec, table.columns, size_px=cfg.size_px, range_m=cfg.range_m,
                                            with_camera=cfg.with_camera, fail=fail)
            atomic_write_bytes(p, png_bytes(np.concatenate([bev, panel], axis=1)))
            atomic_write_text(out_dir / f"{_safe(scene)}.html",
                              scene_page(scene, p.name, table_rows(rec, table.columns, fail), gallery=None))
        eprint(f"inspect: {len(rec['dist_m'])} negatives of {scene} -> {p}")
        return {"scene": scene, "files": [str(p)], "negatives": int(len(rec["dist_m"]))}

    chosen = _choose_scenes(table, cfg, scenes.log_t0)
    files: list[str] = []
    cards = []
    for sid in progress(chosen, total=len(chosen), desc="inspect", unit="scene"):
        sc, rec = scenes.get(sid), table.record(sid)
        name = _safe(sid)
        fail = analyse_failures(sc, rec)
        if cfg.format == "mcap" or cfg.with_mcap:
            p = out_dir / "mcap" / f"{name}.mcap"
            write_scene_mcap(p, sc, rec, fail, camera=scenes.camera(sc.obs.log_id))
            files.append(str(p))
            if cfg.format == "mcap":
                continue
        bev, panel = render_scene_parts(sc, rec, table.columns, size_px=cfg.size_px, range_m=cfg.range_m,
                                        with_camera=cfg.with_camera, fail=fail)
        rows = table_rows(rec, table.columns, fail)
        mcap_rel = f"../mcap/{name}.mcap" if cfg.with_mcap else None
        atomic_write_bytes(out_dir / "scenes" / f"{name}.png", png_bytes(np.concatenate([bev, panel], axis=1)))
        atomic_write_text(out_dir / "scenes" / f"{name}.html",
                          scene_page(sid, f"{name}.png", rows, mcap=mcap_rel))
        thumb = render_thumbnail(sc, rec, fail, cfg.thumb_px, cfg.range_m)
        ok, buf = cv2.imencode(".jpg", thumb, [cv2.IMWRITE_JPEG_QUALITY, 90])
        atomic_write_bytes(out_dir / "thumbs" / f"{name}.jpg", buf.tobytes())
        kinds = ", ".join(f"{k} {c}" for k, c in zip(*np.unique(rec["failure"], return_counts=True)))
        links = f"<a href='scenes/{name}.html'>scene</a> · <a href='scenes/{name}.png'>PNG</a>"
        if cfg.with_mcap:
            links += f" · <a href='mcap/{name}.mcap'>MCAP</a>"
        compact = [{k: r[k] for k in ("#", "kind", "d[m]", "t[s]", "NC", "DAC", "TTC", "EP", "PDMS")} for r in rows]
        cards.append(f"<div class='c'><a href='scenes/{name}.html'><img src='thumbs/{name}.jpg' width="
                     f"{thumb.shape[1]} height={thumb.shape[0]} alt='{html.escape(sid)}'></a><br><b>{html.escape(sid)}"
                     f"</b><br>{len(rec['dist_m'])} negatives{': ' + html.escape(kinds) if kinds else ''}<br>"
                     f"{links}{html_table(compact[:9], small=True)}"
                     f"{'<i>+ %d more in the scene page</i>' % (len(compact) - 9) if len(compact) > 9 else ''}"
                     "</div>")
        files.append(str(out_dir / "scenes" / f"{name}.png"))
    summ = summarise(table)
    text = summary_table(summ)
    public = {k: v for k, v in summ.items() if not k.startswith("_")}
    if cfg.format == "png":
        charts = write_charts(summ, out_dir / "charts")
        chart_html = "".join(f"<img src='charts/{p.name}' alt='{p.stem}'>" for p in charts)
        atomic_write_text(out_dir / "index.html", (
            "<!doctype html><html><head><meta charset='utf-8'><title>mined negatives</title>"
            f"<style>{GALLERY_CSS % cfg.thumb_px}</style></head><body>"
            f"<h2>Hard negatives: {html.escape(str(neg_dir))}</h2>"
            f"<pre>{html.escape(text)}</pre><div class='charts'>{chart_html}</div><p>{len(cards)} of {summ['scenes']} "
            f"scenes shown (scenes with negatives first, spread over logs, failure kinds and time; {mode} labels)"
            f"</p><div class='g'>{''.join(cards)}</div></body></html>\n"))
        files += [str(p) for p in charts] + [str(out_dir / "index.html")]
    atomic_write_json(out_dir / "summary.json", public)
    print(text)
    eprint(f"inspect: {len(chosen)} scenes -> {out_dir}")
    return {"scenes": chosen, "files": files, "summary": public}
