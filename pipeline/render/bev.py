"""Bird's-eye-view rendering of a scene with trajectories (OpenCV), for mining inspection and planner pictures.

Frame: the scene frame (t0 rear axle: x forward, y left, metres). The picture shows x up and y to the left, so it
looks like a map seen from above with the ego driving up the page. ``pixel_from_scene`` is the only place that knows
the mapping; everything else goes through it.

Reusable entry points: :func:`render_bev` (the picture), :func:`ego_box_xy` (the ego footprint from rear-axle poses),
:data:`FAILURE_BGR` / :data:`EXPERT_BGR` (the colours ``inspect`` uses), :func:`draw_legend`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np

from pipeline.types import DRIVABLE_LAYERS, LANE_LAYERS, STATIC_TYPES, EgoSpec, PoseCol, Scene, SceneAgentCol

BGR = tuple[int, int, int]

# Colours (BGR). Failure kinds match pipeline.mine.FAILURE_NAMES.
FAILURE_BGR: Final[dict[str, BGR]] = {
    "collision": (40, 40, 235), "offroad": (0, 150, 255), "ttc": (0, 225, 255), "ddc": (220, 90, 220),
    "pdms_drop": (230, 200, 60),
}
EXPERT_BGR: Final[BGR] = (90, 230, 90)
PLANNED_BGR: Final[BGR] = (255, 160, 60)
HIGHLIGHT_BGR: Final[BGR] = (255, 0, 255)
_BACKGROUND: Final[BGR] = (38, 38, 38)
_LAYER_FILL: Final[dict[str, BGR]] = {"ROADBLOCK": (78, 78, 78), "INTERSECTION": (88, 82, 76),
                                      "CARPARK_AREA": (72, 78, 86)}
_LANE_EDGE: Final[BGR] = (120, 120, 120)
_LANE_CENTER: Final[BGR] = (70, 125, 150)
_ROUTE: Final[BGR] = (200, 150, 70)
_CROSSWALK: Final[BGR] = (150, 150, 150)
_AGENT_BGR: Final[dict[str, BGR]] = {"vehicle": (230, 150, 60), "pedestrian": (60, 110, 255),
                                     "bicycle": (210, 70, 210)}
_STATIC_BGR: Final[BGR] = (40, 170, 240)
_EGO_BGR: Final[BGR] = (245, 245, 245)
_SHIFT: Final[int] = 4  # sub-pixel bits for cv2 drawing
_FUTURE_FRAMES: Final[tuple[int, ...]] = (10, 20, 30, 40)  # agent footprints at 1, 2, 3, 4 s
_FONT: Final[int] = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class Trajectory:
    """One trajectory to draw: ``poses`` (T, 3) rear-axle x, y, yaw in the scene frame (the t0 origin is added)."""

    poses: np.ndarray
    colour: BGR
    label: str = ""
    dashed: bool = False
    tag: str = ""  # short text drawn at the trajectory's end (e.g. its table row)


@dataclass(frozen=True)
class View:
    """Square window: ``range_m`` metres wide, centred at ``center_xy_m`` (scene frame), ``size_px`` pixels."""

    size_px: int = 800
    range_m: float = 60.0
    center_xy_m: tuple[float, float] = (18.0, 0.0)

    @property
    def px_per_m(self) -> float:
        return self.size_px / self.range_m

    def pixel_from_scene(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) scene-frame metres -> (..., 2) float pixel (u right, v down); x is up, y is left."""
        xy = np.asarray(xy_m, np.float64)
        s, h = self.px_per_m, self.size_px / 2.0
        u = h - (xy[..., 1] - self.center_xy_m[1]) * s
        v = h - (xy[..., 0] - self.center_xy_m[0]) * s
        return np.stack([u, v], axis=-1)

    def fixed(self, xy_m: np.ndarray) -> np.ndarray:
        """Int32 sub-pixel coordinates for cv2 calls with ``shift=_SHIFT``; clipped so huge values cannot overflow."""
        p = self.pixel_from_scene(xy_m) * (1 << _SHIFT)
        lim = float(1 << 26)
        return np.clip(np.round(p), -lim, lim).astype(np.int32)


def default_view(size_px: int = 800, range_m: float = 60.0) -> View:
    """The ego 30 % of the range below the centre: a 4 s future at highway speed stays in the picture."""
    return View(size_px=size_px, range_m=range_m, center_xy_m=(0.3 * range_m, 0.0))


def box_corners_xy(center_xy: np.ndarray, yaw_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray
                   ) -> np.ndarray:
    """(..., 4, 2) corners (front-left, rear-left, rear-right, front-right) of oriented boxes."""
    c, s = np.cos(yaw_rad)[..., None], np.sin(yaw_rad)[..., None]
    lon = np.array([1.0, -1.0, -1.0, 1.0]) * (np.asarray(length_m, np.float64)[..., None] / 2)
    lat = np.array([1.0, 1.0, -1.0, -1.0]) * (np.asarray(width_m, np.float64)[..., None] / 2)
    x = center_xy[..., 0:1] + lon * c - lat * s
    y = center_xy[..., 1:2] + lon * s + lat * c
    return np.stack([x, y], axis=-1)


def ego_box_xy(rear_axle_poses: np.ndarray, ego: EgoSpec) -> np.ndarray:
    """Ego footprint corners (..., 4, 2) from rear-axle poses (..., 3): the box centre is ``rear_axle_to_center_m``
    ahead of the rear axle along the heading."""
    p = np.asarray(rear_axle_poses, np.float64)
    yaw = p[..., PoseCol.YAW]
    center = p[..., :2] + ego.rear_axle_to_center_m * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    return box_corners_xy(center, yaw, np.full(yaw.shape, ego.length_m), np.full(yaw.shape, ego.width_m))


def _polys(img: np.ndarray, view: View, rings: Sequence[np.ndarray], colour: BGR, fill: bool, thickness: int = 1
           ) -> None:
    pts = [view.fixed(r) for r in rings if len(r) >= 2]
    if not pts:
        return
    if fill:
        cv2.fillPoly(img, pts, colour, lineType=cv2.LINE_AA, shift=_SHIFT)
    else:
        cv2.polylines(img, pts, True, colour, thickness, lineType=cv2.LINE_AA, shift=_SHIFT)


def _polyline(img: np.ndarray, view: View, xy: np.ndarray, colour: BGR, thickness: int, dashed: bool = False,
              dash_m: float = 1.6, gap_m: float = 1.0) -> None:
    if len(xy) < 2:
        return
    if not dashed:
        cv2.polylines(img, [view.fixed(xy)], False, colour, thickness, lineType=cv2.LINE_AA, shift=_SHIFT)
        return
    # cut the polyline into dashes by arc length (all dashes in one polylines call)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    period = dash_m + gap_m
    starts = np.arange(0.0, s[-1], period)
    sub = np.linspace(0.0, 1.0, 4)
    q = np.minimum(starts[:, None] + sub[None] * dash_m, s[-1])  # (D, 4) arc lengths along each dash
    pts = np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=-1)
    cv2.polylines(img, list(view.fixed(pts)), False, colour, thickness, lineType=cv2.LINE_AA, shift=_SHIFT)


def _blend(img: np.ndarray, overlay: np.ndarray, alpha: float) -> None:
    """Blend ``overlay`` into ``img`` where it differs from ``img`` (in place)."""
    mask = np.any(overlay != img, axis=-1)
    img[mask] = (alpha * overlay[mask] + (1.0 - alpha) * img[mask]).astype(np.uint8)


def draw_legend(img: np.ndarray, entries: Sequence[tuple[BGR, str, bool]], origin_px: tuple[int, int] = (10, 10),
                scale: float = 0.45) -> None:
    """Legend box of (colour, label, dashed) entries at ``origin_px`` (top-left), in place."""
    if not entries:
        return
    line_h = int(22 * scale / 0.45)
    w = 50 + max(cv2.getTextSize(t, _FONT, scale, 1)[0][0] for _, t, _ in entries)
    x0, y0 = origin_px
    h = 8 + line_h * len(entries)
    sub = img[y0:y0 + h, x0:x0 + w]
    sub[:] = (0.35 * sub + 0.65 * np.array(_BACKGROUND) * 0.6).astype(np.uint8)
    for i, (colour, text, dashed) in enumerate(entries):
        y = y0 + 4 + line_h * i + line_h // 2
        if dashed:
            for a in range(x0 + 6, x0 + 36, 10):
                cv2.line(img, (a, y), (a + 6, y), colour, 2, cv2.LINE_AA)
        else:
            cv2.line(img, (x0 + 6, y), (x0 + 36, y), colour, 2, cv2.LINE_AA)
        cv2.putText(img, text, (x0 + 44, y + 5), _FONT, scale, (235, 235, 235), 1, cv2.LINE_AA)


def render_bev(scene: Scene, trajectories: Sequence[Trajectory | tuple] = (), *, size_px: int = 800,
               range_m: float = 60.0, view: View | None = None, highlight_agent: int = -1,
               highlight_frame: int = 0, footprint_at: Sequence[tuple[np.ndarray, BGR]] = (),
               agent_future: bool = True, legend: bool = True, title: str = "") -> np.ndarray:
    """Draw ``scene`` from above with ``trajectories``.

    Args:
        scene: the scene (map, lane centerlines, route, agents 0..5 s, ego dimensions).
        trajectories: :class:`Trajectory` items, or tuples ``(poses (T, 3), colour BGR, label, dashed)``; drawn in
            order (later on top), each starting at the t0 rear axle.
        size_px, range_m: picture size and the metres it spans (ignored when ``view`` is given).
        highlight_agent: agent slot (``scene.world`` column) to outline, e.g. the collision partner; -1 none.
        highlight_frame: 0.1 s frame at which the highlighted agent is also drawn (e.g. the collision step).
        footprint_at: ``(rear-axle pose (3,), colour)`` ego footprints to outline (e.g. at the first failure).
        agent_future: draw every agent's footprint at 1, 2, 3, 4 s, faded.
        legend: draw a legend of the labelled trajectories (top-left).
        title: text at the top-right.

    Returns:
        (size_px, size_px, 3) uint8 BGR image.
    """
    view = view or default_view(size_px, range_m)
    n = view.size_px
    img = np.full((n, n, 3), _BACKGROUND, np.uint8)
    w = scene.world
    layers = np.asarray(w.map_poly_layer).astype(str)
    rings = [w.polygon(m) for m in range(len(layers))]
    # map: drivable fill, lane edges, crosswalks, lane centerlines, route
    for layer in DRIVABLE_LAYERS:
        _polys(img, view, [r for r, lay in zip(rings, layers) if lay == layer], _LAYER_FILL[layer], fill=True)
    cross = [r for r, lay in zip(rings, layers) if lay == "CROSSWALK"]
    if cross:
        over = img.copy()
        _polys(over, view, cross, _CROSSWALK, fill=True)
        _blend(img, over, 0.45)
    _polys(img, view, [r for r, lay in zip(rings, layers) if lay in LANE_LAYERS], _LANE_EDGE, fill=False)
    off = np.asarray(scene.lane_center_offsets, np.int64)
    lc = np.asarray(scene.lane_center_xy, np.float64)
    cv_lines = [view.fixed(lc[a:b]) for a, b in zip(off[:-1], off[1:]) if b - a >= 2]
    if cv_lines:
        cv2.polylines(img, cv_lines, False, _LANE_CENTER, 1, lineType=cv2.LINE_AA, shift=_SHIFT)
    _polyline(img, view, np.asarray(w.centerline, np.float64)[:, :2], _ROUTE, 1, dashed=True, dash_m=3.0, gap_m=2.0)

    # agents: future footprints faded, then t0 boxes
    st, va = np.asarray(w.agent_states, np.float64), np.asarray(w.agent_valid, bool)
    types = np.asarray(w.agent_types).astype(str)
    colours = [(_STATIC_BGR if t in STATIC_TYPES else _AGENT_BGR.get(t, (180, 180, 180))) for t in types]

    def boxes(frame: int, cols: np.ndarray) -> np.ndarray:
        s = st[frame, cols]
        return box_corners_xy(s[:, [SceneAgentCol.CX, SceneAgentCol.CY]], s[:, SceneAgentCol.YAW],
                              s[:, SceneAgentCol.LENGTH], s[:, SceneAgentCol.WIDTH])

    if agent_future:
        over = img.copy()
        for f in _FUTURE_FRAMES:
            if f < st.shape[0]:
                cols = np.flatnonzero(va[f])
                for c, box in zip(cols.tolist(), boxes(f, cols)):
                    _polys(over, view, [box], colours[c], fill=False)
        _blend(img, over, 0.4)
    cols0 = np.flatnonzero(va[0])
    for c, box in zip(cols0.tolist(), boxes(0, cols0)):
        _polys(img, view, [box], colours[c], fill=True)
        _polys(img, view, [box], (20, 20, 20), fill=False)
    if 0 <= highlight_agent < st.shape[1]:
        hf = int(np.clip(highlight_frame, 0, st.shape[0] - 1))
        for f in sorted({0, hf}):
            if va[f, highlight_agent]:
                box = boxes(f, np.array([highlight_agent]))
                _polys(img, view, list(box), HIGHLIGHT_BGR, fill=False, thickness=3)
    # ego at t0
    ego0 = ego_box_xy(np.zeros(3), scene.ego_spec)
    _polys(img, view, [ego0], _EGO_BGR, fill=True)
    _polys(img, view, [ego0], (0, 0, 0), fill=False)

    # trajectories (from the t0 rear axle) and footprints
    items = [t if isinstance(t, Trajectory) else Trajectory(*t) for t in trajectories]
    for t in items:
        xy = np.concatenate([np.zeros((1, 2)), np.asarray(t.poses, np.float64)[:, :2]], 0)
        _polyline(img, view, xy, t.colour, 2, dashed=t.dashed)
        pts = view.pixel_from_scene(xy[1:])
        for u, v in np.round(pts).astype(int).tolist():
            if -10 < u < n + 10 and -10 < v < n + 10:
                cv2.circle(img, (u, v), 2, t.colour, -1, cv2.LINE_AA)
        if t.tag:
            u, v = np.round(pts[-1]).astype(int).tolist()
            cv2.putText(img, t.tag, (u + 4, v - 4), _FONT, 0.4, t.colour, 1, cv2.LINE_AA)
    for pose, colour in footprint_at:
        _polys(img, view, [ego_box_xy(np.asarray(pose, np.float64), scene.ego_spec)], colour, fill=False,
               thickness=2)

    # scale bar (10 m), legend, title
    bar = int(round(10 * view.px_per_m))
    cv2.line(img, (12, n - 14), (12 + bar, n - 14), (230, 230, 230), 2)
    cv2.putText(img, "10 m", (16, n - 20), _FONT, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
    if legend:
        seen: dict[str, tuple[BGR, str, bool]] = {}
        for t in reversed(items):  # top-most (last drawn) first
            if t.label and t.label not in seen:
                seen[t.label] = (t.colour, t.label, t.dashed)
        draw_legend(img, list(seen.values()))
    if title:
        (tw, _), _ = cv2.getTextSize(title, _FONT, 0.45, 1)
        cv2.putText(img, title, (n - tw - 10, 20), _FONT, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    return img
