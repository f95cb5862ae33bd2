"""Bird's-eye-view rendering of a scene with trajectories (OpenCV), for mining inspection and planner pictures.

Frame: the scene frame (t0 rear axle: x forward, y left, metres). The picture shows x up and y to the left, so it
looks like a map seen from above with the ego driving up the page. ``pixel_from_scene`` is the only place that knows
the mapping; everything else goes through it.

Reusable entry points: :func:`render_bev` (the picture), :func:`fit_view` (a window cropped to the content),
:func:`ego_box_xy` (the ego footprint from rear-axle poses), :data:`FAILURE_BGR` / :data:`EXPERT_BGR` (the colours
``inspect`` uses), :func:`draw_legend` and :func:`scene_legend` (every symbol of the picture).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np

from pipeline.types import DRIVABLE_LAYERS, LANE_LAYERS, STATIC_TYPES, EgoSpec, PoseCol, Scene, SceneAgentCol

BGR = tuple[int, int, int]

# Colours (BGR). Failure kinds match pipeline.mining.FAILURE_NAMES. The highlight (magenta) is used for nothing else:
# bicycles are teal and DDC violet, so an outlined agent is never mistaken for a bicycle.
FAILURE_BGR: Final[dict[str, BGR]] = {
    "collision": (40, 40, 235), "offroad": (0, 150, 255), "ttc": (0, 225, 255), "ddc": (255, 110, 150),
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
                                     "bicycle": (170, 180, 0)}
_STATIC_BGR: Final[BGR] = (40, 170, 240)
_EGO_BGR: Final[BGR] = (245, 245, 245)
_SHIFT: Final[int] = 4  # sub-pixel bits for cv2 drawing
_FUTURE_FRAMES: Final[tuple[int, ...]] = (10, 20, 30, 40)  # agent footprints at 1, 2, 3, 4 s
_FONT: Final[int] = cv2.FONT_HERSHEY_SIMPLEX
_TICK_S: Final[tuple[float, ...]] = (1.0, 2.0, 3.0, 4.0)  # time ticks along trajectories


@dataclass(frozen=True)
class Trajectory:
    """One trajectory to draw: ``poses`` (T, 3) rear-axle x, y, yaw in the scene frame (the t0 origin is added)."""

    poses: np.ndarray
    colour: BGR
    label: str = ""
    dashed: bool = False
    tag: str = ""  # short text drawn at the trajectory's end (e.g. its table row)
    dt_s: float = 0.5  # spacing of ``poses`` (first pose at dt_s): places the time ticks
    thickness: int = 2
    dots: bool = True  # a dot at every pose
    ticks: bool = False  # a cross tick at 1, 2, 3, 4 s (labelled when ``tick_labels``)
    tick_labels: bool = False


@dataclass(frozen=True)
class View:
    """Window centred at ``center_xy_m`` (scene frame): ``range_m`` metres over ``size_px`` pixels vertically (along
    x); ``width_px`` pixels wide (None: square) at the same scale."""

    size_px: int = 800
    range_m: float = 60.0
    center_xy_m: tuple[float, float] = (18.0, 0.0)
    width_px: int | None = None

    @property
    def w_px(self) -> int:
        return int(self.width_px or self.size_px)

    @property
    def px_per_m(self) -> float:
        return self.size_px / self.range_m

    def pixel_from_scene(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) scene-frame metres -> (..., 2) float pixel (u right, v down); x is up, y is left."""
        xy = np.asarray(xy_m, np.float64)
        s, h = self.px_per_m, self.size_px / 2.0
        u = self.w_px / 2.0 - (xy[..., 1] - self.center_xy_m[1]) * s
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


def fit_view(points_xy: np.ndarray, size_px: int = 800, max_range_m: float = 60.0, min_range_m: float = 24.0,
             margin_m: float = 4.0, keep_xy: np.ndarray | None = None, min_aspect: float | None = None) -> View:
    """The window around ``points_xy`` (N, 2) scene-frame metres (the content: ego, trajectories, involved agents)
    plus ``margin_m``, its side clamped to ``[min_range_m, max_range_m]``. When the content is larger than
    ``max_range_m`` it is cut at the edges, but the window is shifted so that ``keep_xy`` (e.g. the ego box) stays
    inside with the margin. ``min_aspect`` (e.g. 0.6): the window may be narrower than tall, down to that
    width/height ratio, when the content is (a straight road); None keeps it square."""
    p = np.asarray(points_xy, np.float64).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return default_view(size_px, max_range_m)
    lo, hi = p.min(axis=0), p.max(axis=0)
    side = float(np.clip(np.max(hi - lo) + 2 * margin_m, min(min_range_m, max_range_m), max_range_m))
    across = side
    if min_aspect is not None:
        across = float(np.clip((hi - lo)[1] + 2 * margin_m, min_aspect * side, side))
    c = 0.5 * (lo + hi)
    if keep_xy is not None and len(keep_xy):
        k = np.asarray(keep_xy, np.float64).reshape(-1, 2)
        klo, khi = k.min(axis=0) - margin_m, k.max(axis=0) + margin_m
        half = np.array([side / 2, across / 2])
        c = np.maximum(np.minimum(c, klo + half), khi - half)  # shift only as far as needed
    width = None if min_aspect is None else max(1, int(round(size_px * across / side)))
    return View(size_px=size_px, range_m=side, center_xy_m=(float(c[0]), float(c[1])), width_px=width)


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


LegendStyle = bool | str  # False/"line", True/"dashed", "thin", "box" (filled), "outline", "faint", "arrow"


def _legend_symbol(img: np.ndarray, x0: int, y: int, colour: BGR, style: LegendStyle, half_h: int) -> None:
    style = {False: "line", True: "dashed"}.get(style, style) if isinstance(style, bool) else style
    if style == "dashed":
        for a in range(x0 + 6, x0 + 36, 10):
            cv2.line(img, (a, y), (a + 6, y), colour, 2, cv2.LINE_AA)
    elif style == "thin":
        cv2.line(img, (x0 + 6, y), (x0 + 36, y), colour, 1, cv2.LINE_AA)
    elif style in ("box", "outline", "faint"):
        p1, p2 = (x0 + 10, y - half_h + 2), (x0 + 32, y + half_h - 2)
        if style == "box":
            cv2.rectangle(img, p1, p2, colour, -1)
            cv2.rectangle(img, p1, p2, (20, 20, 20), 1)
        else:
            c = colour if style == "outline" else tuple(int(0.4 * v + 0.6 * b) for v, b in zip(colour, _BACKGROUND))
            cv2.rectangle(img, p1, p2, c, 2 if style == "outline" else 1)
    elif style == "arrow":
        cv2.arrowedLine(img, (x0 + 8, y), (x0 + 34, y), colour, 1, cv2.LINE_AA, tipLength=0.35)
    else:
        cv2.line(img, (x0 + 6, y), (x0 + 36, y), colour, 2, cv2.LINE_AA)


def draw_legend(img: np.ndarray, entries: Sequence[tuple[BGR, str, LegendStyle]],
                origin_px: tuple[int, int] = (10, 10), scale: float = 0.45, columns: int = 1,
                column_w: int | None = None) -> int:
    """Legend box of (colour, label, style) entries at ``origin_px`` (top-left), in place; ``style`` is ``dashed``
    (bool) or one of :data:`LegendStyle`. Returns the height drawn."""
    if not entries:
        return 0
    line_h = int(22 * scale / 0.45)
    w_one = column_w or 50 + max(cv2.getTextSize(t, _FONT, scale, 1)[0][0] for _, t, _ in entries)
    rows = -(-len(entries) // columns)
    x0, y0 = origin_px
    h = 8 + line_h * rows
    w = min(w_one * columns, img.shape[1] - x0)
    sub = img[y0:y0 + h, x0:x0 + w]
    sub[:] = (0.35 * sub + 0.65 * np.array(_BACKGROUND) * 0.6).astype(np.uint8)
    for i, (colour, text, style) in enumerate(entries):
        cx, r = x0 + (i // rows) * w_one, i % rows
        y = y0 + 4 + line_h * r + line_h // 2
        _legend_symbol(img, cx, y, colour, style, line_h // 2)
        cv2.putText(img, text, (cx + 44, y + 5), _FONT, scale, (235, 235, 235), 1, cv2.LINE_AA)
    return h


def scene_legend(scene: Scene, trajectories: Sequence[Trajectory] = (), *, highlight: bool = False,
                 footprints: Sequence[tuple[BGR, str, LegendStyle]] = ()) -> list[tuple[BGR, str, LegendStyle]]:
    """Every symbol :func:`render_bev` draws for ``scene``: trajectories (top-most first), extra footprint entries,
    the ego, the agent types present, their 1-4 s footprints and velocity arrows, the highlight, the map."""
    seen: dict[str, tuple[BGR, str, LegendStyle]] = {}
    for t in reversed(list(trajectories)):
        if t.label and t.label not in seen:
            seen[t.label] = (t.colour, t.label, "thin" if t.thickness < 2 else t.dashed)
    out = list(seen.values()) + list(footprints)
    out.append((_EGO_BGR, "ego at t0 (box, rear axle = origin)", "outline"))
    w = scene.world
    types = np.asarray(w.agent_types).astype(str)
    present = set(types[np.asarray(w.agent_valid, bool).any(axis=0)].tolist()) - {""}
    for name in ("vehicle", "pedestrian", "bicycle"):
        if name in present:
            out.append((_AGENT_BGR[name], f"{name} at t0", "box"))
    if present & set(STATIC_TYPES):
        out.append((_STATIC_BGR, "static object at t0", "box"))
    if present:
        out.append(((200, 200, 200), "agents at 1, 2, 3, 4 s (faded)", "faint"))
        out.append(((235, 235, 235), "agent velocity (1 s)", "arrow"))
    if highlight:
        out.append((HIGHLIGHT_BGR, "involved agent (t0, failure)", "outline"))
    layers = set(np.asarray(w.map_poly_layer).astype(str).tolist())
    if layers & set(DRIVABLE_LAYERS):
        out.append((_LAYER_FILL["ROADBLOCK"], "drivable area", "box"))
    if layers & set(LANE_LAYERS):
        out.append((_LANE_EDGE, "lane edges", "thin"))
    if len(scene.lane_center_xy):
        out.append((_LANE_CENTER, "lane centerlines", "thin"))
    if "CROSSWALK" in layers:
        out.append((_CROSSWALK, "crosswalk", "faint"))
    out.append((_ROUTE, "route centerline", True))
    return out


def _place_tags(img: np.ndarray, tags: Sequence[tuple[np.ndarray, str, BGR]], scale: float = 0.42) -> None:
    """Draw end-of-trajectory tags without overlap: tags whose anchors are within a few pixels merge into one
    ("1,3,5"), then each is put at the first free spot of a ring of offsets around its anchor (on a dark backing)."""
    n, nw = img.shape[:2]
    groups: list[list] = []  # [anchor, [texts], colour]
    for anchor, text, colour in tags:
        for g in groups:
            if np.hypot(*(g[0] - anchor)) < 9:
                g[1].append(text)
                break
        else:
            groups.append([np.asarray(anchor, np.float64), [text], colour])
    taken: list[tuple[int, int, int, int]] = []
    offsets = [(6, -6), (6, 14), (-6, -6), (-6, 14), (14, 4), (-14, 4), (6, -22), (6, 30), (-6, -22), (-6, 30),
               (24, -6), (-24, -6), (24, 18), (-24, 18)]
    for anchor, texts, colour in groups:
        text = ",".join(texts)
        (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
        u, v = (int(round(a)) for a in anchor)
        if not (-20 < u < nw + 20 and -20 < v < n + 20):
            continue
        best = None
        for du, dv in offsets:
            x = u + du if du >= 0 else u + du - tw
            y = v + dv
            box = (x - 1, y - th - 2, x + tw + 1, y + 3)
            if box[0] < 0 or box[1] < 0 or box[2] >= nw or box[3] >= n:
                continue
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in taken):
                best = (x, y, box)
                break
        if best is None:
            x, y = min(max(u + 6, 0), nw - tw - 2), min(max(v - 6, th + 2), n - 4)
            best = (x, y, (x - 1, y - th - 2, x + tw + 1, y + 3))
        x, y, box = best
        taken.append(box)
        sub = img[max(box[1], 0):box[3], max(box[0], 0):box[2]]
        sub[:] = (0.4 * sub).astype(np.uint8)
        cv2.putText(img, text, (x, y), _FONT, scale, colour, 1, cv2.LINE_AA)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45,
          colour: BGR = (235, 235, 235)) -> None:
    """Text on a darkened backing, so it stays readable over map and agents."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    x, y = org
    y0, y1, x0, x1 = max(y - th - 3, 0), min(y + base + 1, img.shape[0]), max(x - 3, 0), min(x + tw + 3, img.shape[1])
    img[y0:y1, x0:x1] = (0.35 * img[y0:y1, x0:x1]).astype(np.uint8)
    cv2.putText(img, text, (x, y), _FONT, scale, colour, 1, cv2.LINE_AA)


def _time_ticks(img: np.ndarray, view: View, t: Trajectory) -> None:
    """A short cross tick at 1, 2, 3, 4 s along ``t`` (interpolated on its poses), labelled when asked."""
    p = np.concatenate([np.zeros((1, 3)), np.asarray(t.poses, np.float64)], 0)
    knots = t.dt_s * np.arange(len(p))
    yaw = np.unwrap(p[:, 2])
    for ts in _TICK_S:
        if ts > knots[-1] + 1e-9:
            break
        x, y = np.interp(ts, knots, p[:, 0]), np.interp(ts, knots, p[:, 1])
        h = np.interp(ts, knots, yaw)
        half = 0.9
        a = np.array([x - half * np.sin(h), y + half * np.cos(h)])
        b = np.array([x + half * np.sin(h), y - half * np.cos(h)])
        _polyline(img, view, np.stack([a, b]), t.colour, 1)
        if t.tick_labels:
            u, v = np.round(view.pixel_from_scene(b)).astype(int).tolist()
            cv2.putText(img, f"{ts:.0f}s", (u + 3, v + 4), _FONT, 0.35, t.colour, 1, cv2.LINE_AA)


def render_bev(scene: Scene, trajectories: Sequence[Trajectory | tuple] = (), *, size_px: int = 800,
               range_m: float = 60.0, view: View | None = None, highlight_agent: int = -1,
               highlight_frame: int = 0, highlight_agents: Sequence[tuple[int, int]] = (),
               footprint_at: Sequence[tuple] = (), agent_future: bool = True, velocity_arrows: bool = True,
               legend: bool = True, title: str = "", ego_speed: bool = True) -> np.ndarray:
    """Draw ``scene`` from above with ``trajectories``.

    Args:
        scene: the scene (map, lane centerlines, route, agents 0..5 s, ego dimensions).
        trajectories: :class:`Trajectory` items, or tuples ``(poses (T, 3), colour BGR, label, dashed)``; drawn in
            order (later on top), each starting at the t0 rear axle.
        size_px, range_m: picture size and the metres it spans (ignored when ``view`` is given; see
            :func:`fit_view` for a window cropped to the content).
        highlight_agent: agent slot (``scene.world`` column) to outline, e.g. the collision partner; -1 none.
        highlight_frame: 0.1 s frame at which the highlighted agent is also drawn (e.g. the collision step).
        highlight_agents: more ``(agent slot, frame)`` pairs to outline (at t0 and at that frame).
        footprint_at: ``(rear-axle pose (3,), colour[, style])`` ego footprints to outline; style ``"solid"``
            (default, 2 px) or ``"faint"`` (1 px, blended: e.g. the raw candidate beside the simulated ego).
        agent_future: draw every agent's footprint at 1, 2, 3, 4 s, faded.
        velocity_arrows: an arrow from each moving agent's t0 box centre to where its velocity takes it in 1 s (a
            heading notch for a standing one).
        legend: draw the full legend (:func:`scene_legend`) at the top-left.
        title: text at the top-right.
        ego_speed: write the ego's t0 speed at the bottom-right.

    Returns:
        (size_px, width, 3) uint8 BGR image (width = size_px unless ``view`` is narrower).
    """
    view = view or default_view(size_px, range_m)
    n, nw = view.size_px, view.w_px
    img = np.full((n, nw, 3), _BACKGROUND, np.uint8)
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

    # agents: future footprints faded, then t0 boxes with velocity arrows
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
    if velocity_arrows and len(cols0):
        s0 = st[0, cols0]
        cxy = s0[:, [SceneAgentCol.CX, SceneAgentCol.CY]]
        vel = s0[:, [SceneAgentCol.VX, SceneAgentCol.VY]]
        head = np.stack([np.cos(s0[:, SceneAgentCol.YAW]), np.sin(s0[:, SceneAgentCol.YAW])], -1)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        for k in range(len(cols0)):
            if speed[k] > 0.5:
                a, b = view.pixel_from_scene(cxy[k]), view.pixel_from_scene(cxy[k] + vel[k] * 1.0)
                cv2.arrowedLine(img, tuple(np.round(a).astype(int).tolist()), tuple(np.round(b).astype(int).tolist()),
                                (235, 235, 235), 1, cv2.LINE_AA, tipLength=min(0.4, 8.0 / max(np.hypot(*(b - a)), 1)))
            else:  # heading notch: centre to the front edge
                tip = cxy[k] + head[k] * 0.5 * s0[k, SceneAgentCol.LENGTH]
                _polyline(img, view, np.stack([cxy[k], tip]), (20, 20, 20), 1)
    pairs = list(highlight_agents) + ([(highlight_agent, highlight_frame)] if highlight_agent >= 0 else [])
    drawn: set[tuple[int, int]] = set()
    for agent, frame in pairs:
        if not 0 <= agent < st.shape[1]:
            continue
        hf = int(np.clip(frame, 0, st.shape[0] - 1))
        for f in sorted({0, hf}):
            if va[f, agent] and (agent, f) not in drawn:
                drawn.add((agent, f))
                _polys(img, view, list(boxes(f, np.array([agent]))), HIGHLIGHT_BGR, fill=False, thickness=3)
    # ego at t0: a translucent box with an outline, so a short (slow) expert path stays visible on top of it
    ego0 = ego_box_xy(np.zeros(3), scene.ego_spec)
    over = img.copy()
    _polys(over, view, [ego0], _EGO_BGR, fill=True)
    _blend(img, over, 0.35)
    _polys(img, view, [ego0], _EGO_BGR, fill=False, thickness=2)
    cv2.circle(img, tuple(np.round(view.pixel_from_scene(np.zeros(2))).astype(int).tolist()), 3, _EGO_BGR, -1,
               cv2.LINE_AA)

    # ego footprints (under the trajectories, so the paths stay readable)
    for item in footprint_at:
        pose, colour = item[0], item[1]
        style = item[2] if len(item) > 2 else "solid"
        box = ego_box_xy(np.asarray(pose, np.float64), scene.ego_spec)
        if style == "faint":
            over = img.copy()
            _polys(over, view, [box], colour, fill=False, thickness=1)
            _blend(img, over, 0.5)
        else:
            _polys(img, view, [box], colour, fill=False, thickness=2)

    # trajectories (from the t0 rear axle), time ticks, tags
    items = [t if isinstance(t, Trajectory) else Trajectory(*t) for t in trajectories]
    tags = []
    for t in items:
        xy = np.concatenate([np.zeros((1, 2)), np.asarray(t.poses, np.float64)[:, :2]], 0)
        if t.thickness >= 2 and not t.dashed:  # dark casing: a path stays visible over the ego box or a footprint
            _polyline(img, view, xy, (15, 15, 15), t.thickness + 2)
        _polyline(img, view, xy, t.colour, t.thickness, dashed=t.dashed)
        pts = view.pixel_from_scene(xy[1:])
        if t.dots:
            for u, v in np.round(pts).astype(int).tolist():
                if -10 < u < nw + 10 and -10 < v < n + 10:
                    cv2.circle(img, (u, v), 2, t.colour, -1, cv2.LINE_AA)
        if t.ticks:
            _time_ticks(img, view, t)
        if t.tag:
            tags.append((pts[-1], t.tag, t.colour))
    _place_tags(img, tags[::-1])  # top-most (closest) first, so it keeps the spot next to its end

    # scale bar (10 m), legend, title, ego speed
    bar = int(round(10 * view.px_per_m))
    cv2.line(img, (12, n - 14), (12 + bar, n - 14), (230, 230, 230), 2)
    _text(img, "10 m", (16, n - 20))
    if legend:
        draw_legend(img, scene_legend(scene, items, highlight=bool(pairs)), scale=0.4)
    if title:
        (tw, _), _ = cv2.getTextSize(title, _FONT, 0.45, 1)
        _text(img, title, (max(4, nw - tw - 10), 20))
    if ego_speed:
        e = np.asarray(w.ego, np.float64)
        text = f"ego {float(np.hypot(e[3], e[4])):.1f} m/s at t0"
        (tw, _), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
        _text(img, text, (nw - tw - 10, n - 14))
    return img
