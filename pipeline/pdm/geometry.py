"""Vectorised 2-D geometry for the PDM labeler: boxes, strict-interior point-in-polygon, segment-vs-box, angles.

All functions are pure numpy, float64, array-in/array-out. Frames: whatever metric frame the caller uses (the
labeler works in the scene's t0 rear-axle frame). Box corner order is NAVSIM's: FL, RL, RR, FR.

Map containment follows NAVSIM's ``shapely.vectorized.contains``: **strict interior** -- a point exactly on an edge or
a vertex is outside. No tolerance is used beyond exact float64 arithmetic: the orientation value that decides the
crossing is the same value that decides "on the boundary", so the two can never disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import points_in_polygon
from pipeline.pdm.kernels import CELL_MIXED as _MIXED
from pipeline.pdm.kernels import CELL_OUT as _OUT
from pipeline.pdm.kernels import (
    box_corner_points,
    classify_cells,
    grid_cells,
    grid_in_any,
    partial_keys,
    polygon_meets_aabb,
    slab_index,
    unknown_cells,
)
from pipeline.pdm.kernels import boxes_distance as _boxes_distance
from pipeline.pdm.kernels import contains_pairs as _contains_pairs
from pipeline.pdm.kernels import segments_box_distance as _segments_box_distance

# Corner order of every box array in this package (NAVSIM ``BBCoordsIndex``).
FL, RL, RR, FR = 0, 1, 2, 3
_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (lon, lat) signs for FL, RL, RR, FR


def box_corners(center_xy: np.ndarray, yaw_rad: np.ndarray, half_length_m, half_width_m) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, order FL, RL, RR, FR.

    ``center_xy`` (..., 2), ``yaw_rad`` (...), half sizes broadcastable to (...). Same arithmetic as NAVSIM's
    ``translate_lon_and_lat``: ``x + lon*cos - lat*sin``, ``y + lon*sin + lat*cos``.
    """
    c, s = np.cos(yaw_rad)[..., None], np.sin(yaw_rad)[..., None]
    lon = _CORNER_SIGNS[:, 0] * np.asarray(half_length_m, np.float64)[..., None]
    lat = _CORNER_SIGNS[:, 1] * np.asarray(half_width_m, np.float64)[..., None]
    x = center_xy[..., 0:1] + lon * c - lat * s
    y = center_xy[..., 1:2] + lon * s + lat * c
    return np.stack([x, y], axis=-1)


def rear_axle_to_center(rear_xy: np.ndarray, yaw_rad: np.ndarray, rear_axle_to_center_m: float) -> np.ndarray:
    """Box centre (..., 2) from rear-axle positions (..., 2) and headings (...)."""
    off = np.stack([rear_axle_to_center_m * np.cos(yaw_rad), rear_axle_to_center_m * np.sin(yaw_rad)], axis=-1)
    return rear_xy + off


@dataclass(frozen=True)
class EgoBoxes:
    """Simulated ego boxes of K candidates over S steps as (K, S) arrays: rear axle ``x, y, yaw``, the heading's
    ``cos``/``sin`` (computed once), the box centre ``cx, cy`` and the speed ``hypot(vx, vy)``.

    Every derived value uses the arithmetic of :func:`rear_axle_to_center` and :func:`box_corners`, so it is
    bit-identical to them; corners are built for the (candidate, step) pairs that need them instead of as one
    (K, S, 4, 2) array.
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    speed: np.ndarray
    half_length: float
    half_width: float

    @staticmethod
    def from_states(states: np.ndarray, length_m: float, width_m: float, rear_axle_to_center_m: float) -> EgoBoxes:
        """From simulated states (K, S, >= 5): columns x, y, yaw, vx, vy (:class:`pipeline.pdm.simulate.StateCol`)."""
        x, y, yaw = (np.ascontiguousarray(states[..., i]) for i in range(3))
        c, s = np.cos(yaw), np.sin(yaw)
        speed = np.hypot(states[..., 3], states[..., 4])
        return EgoBoxes(x, y, yaw, c, s, x + rear_axle_to_center_m * c, y + rear_axle_to_center_m * s, speed,
                        length_m / 2, width_m / 2)

    @property
    def radius(self) -> float:
        return float(np.hypot(self.half_length, self.half_width))

    def rows(self, b0: int, b1: int) -> EgoBoxes:
        """The boxes of candidates ``b0 .. b1-1`` (views)."""
        s = slice(b0, b1)
        return EgoBoxes(self.x[s], self.y[s], self.yaw[s], self.cos[s], self.sin[s], self.cx[s], self.cy[s],
                        self.speed[s], self.half_length, self.half_width)

    def corners_at(self, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(P, 4, 2) corners FL, RL, RR, FR of the boxes of (candidate, step) pairs
        (:func:`pipeline.pdm.kernels.box_corner_points`)."""
        px, py = box_corner_points(self.cx[k, t], self.cy[k, t], self.cos[k, t], self.sin[k, t], self.half_length,
                                   self.half_width)
        return np.stack([px.T, py.T], -1)


def relative_angle_rad(ego_xy: np.ndarray, ego_yaw: np.ndarray, agent_xy: np.ndarray) -> np.ndarray:
    """Angle between the ego heading and the direction ego -> agent, as nuPlan's ``get_agent_relative_angle``.

    The arithmetic order is nuPlan's (normalise, dot, arccos), so when rounding pushes the dot product above 1 the
    result is NaN -- then the agent is neither "ahead" nor "behind" (errata: NaN angle quirk).
    """
    v = agent_xy - ego_xy
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])
        dot = np.cos(ego_yaw) * (v[..., 0] / n) + np.sin(ego_yaw) * (v[..., 1] / n)
        return np.arccos(dot)


def segment_intersects_box(p0: np.ndarray, p1: np.ndarray, box_xy: np.ndarray) -> np.ndarray:
    """Whether closed segments (P, 2)-(P, 2) intersect closed boxes (P, 4, 2); touching counts (shapely intersects).

    Separating-axis test with the box's two edge normals and the segment normal (complete for a segment vs a convex
    polygon in 2-D). A zero gap is "touching" and counts as an intersection.
    """
    e0 = box_xy[:, 1] - box_xy[:, 0]
    e1 = box_xy[:, 2] - box_xy[:, 1]
    seg = p1 - p0
    axes = np.stack([np.stack([-e0[:, 1], e0[:, 0]], -1), np.stack([-e1[:, 1], e1[:, 0]], -1),
                     np.stack([-seg[:, 1], seg[:, 0]], -1)], axis=1)  # (P, 3, 2)
    pb = np.einsum("pkd,pcd->pkc", axes, box_xy)  # (P, 3, 4)
    ps = np.stack([np.einsum("pkd,pd->pk", axes, p0), np.einsum("pkd,pd->pk", axes, p1)], -1)  # (P, 3, 2)
    sep = (pb.max(-1) < ps.min(-1)) | (ps.max(-1) < pb.min(-1))
    return ~np.any(sep, axis=1)


# ------------------------------------------------------------------------------------------------ point in polygon


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ``counts`` (n,) >= 0: the owner index and the index within its block of every expanded element."""
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    start = np.cumsum(counts) - counts
    return owner, np.arange(total) - start[owner]


@dataclass(frozen=True)
class PolygonSet:
    """Polygons as flat edge arrays with an exact per-polygon y-slab index, for pair-wise strict-interior tests.

    The crossing test of a point at height ``y`` can only be changed by an edge whose closed y-range contains ``y``
    (every other edge has neither a half-open straddle nor a boundary hit). The vertex heights of each polygon split
    the line into elementary intervals -- each vertex height alone, and the open gaps between consecutive ones -- and
    every interval lists exactly the edges whose closed y-range contains it. A pair test then evaluates the same
    orientation formula as a full scan, but only over those few edges: identical answers, and a 300-vertex road
    polygon costs a point no more than a 4-vertex lane.

    Attributes:
        ax, ay, bx, by: (E,) edge endpoints of all polygons, ring order, polygon after polygon (edge i of a ring runs
            from vertex i to vertex i+1, the last one closes the ring).
        edge_start: (M + 1,) offsets of each polygon's edges.
        bbox: (M, 4) ``xmin, ymin, xmax, ymax``.
        n_edges: (M,) edge count of each polygon.
        heights: the distinct vertex heights of each polygon, sorted; ``h_start`` (M + 1,) their per-polygon
            offsets.
        elem_start: (M + 1,) offsets of the polygons' elementary intervals (2 n - 1 for n distinct heights);
            ``elem_ptr`` (I + 1,) / ``elem_edges`` the CSR lists of edges per elementary interval (ascending).
    """

    ax: np.ndarray
    ay: np.ndarray
    bx: np.ndarray
    by: np.ndarray
    edge_start: np.ndarray
    bbox: np.ndarray
    n_edges: np.ndarray
    heights: np.ndarray
    h_start: np.ndarray
    elem_start: np.ndarray
    elem_ptr: np.ndarray
    elem_edges: np.ndarray

    @staticmethod
    def from_rings(rings: list[np.ndarray]) -> PolygonSet:
        m = len(rings)
        n_edges = np.array([len(r) for r in rings], np.int64)
        edge_start = np.concatenate([[0], np.cumsum(n_edges)]).astype(np.int64)
        if m:
            a = np.concatenate([np.asarray(r, np.float64).reshape(-1, 2) for r in rings])
            nxt = np.arange(len(a)) + 1
            nxt[edge_start[1:] - 1] = edge_start[:-1]  # each ring's last edge closes it
            b = a[nxt]
            st = edge_start[:-1]
            bbox = np.stack([np.minimum.reduceat(a[:, 0], st), np.minimum.reduceat(a[:, 1], st),
                             np.maximum.reduceat(a[:, 0], st), np.maximum.reduceat(a[:, 1], st)], axis=1)
        else:
            a = b = np.zeros((0, 2))
            bbox = np.zeros((0, 4))
        heights, h_start, elem_start, elem_ptr, elem_edges = slab_index(
            np.ascontiguousarray(a[:, 1]), np.ascontiguousarray(b[:, 1]), edge_start)
        return PolygonSet(a[:, 0].copy(), a[:, 1].copy(), b[:, 0].copy(), b[:, 1].copy(), edge_start, bbox, n_edges,
                          heights, h_start, elem_start, elem_ptr, elem_edges)

    @property
    def num(self) -> int:
        return int(self.n_edges.shape[0])

    def contains_pairs(self, px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
        """Strict-interior test of point ``(px[i], py[i])`` against polygon ``poly[i]`` for 1-D pair arrays.

        Non-zero winding number from the orientation ``cross(b - a, p - a)`` of each edge whose closed y-range
        contains the point's height; a zero orientation with the point inside the edge's bounding box means "on
        the boundary" and gives False (shapely ``contains``, exact). :func:`pipeline.pdm.kernels.contains_pairs`.
        """
        px = np.ascontiguousarray(px, np.float64)
        py = np.ascontiguousarray(py, np.float64)
        poly = np.ascontiguousarray(poly, np.int64)
        if px.shape[0] == 0 or self.heights.shape[0] == 0:
            return np.zeros(px.shape[0], bool)
        return _contains_pairs(px, py, poly, *self.edge_index)

    @property
    def edge_index(self) -> tuple[np.ndarray, ...]:
        """The arrays the compiled point-in-polygon tests take (:mod:`pipeline.pdm.kernels`)."""
        return (self.ax, self.ay, self.bx, self.by, self.heights, self.h_start, self.elem_start, self.elem_ptr,
                self.elem_edges)


_BBOX_PAD_M = 1e-6
_COLUMN_SLACK_M = 1e-4  # widening of the per-column candidate cells of an edge (far above rounding; a superset only)


class PolygonGrid:
    """Uniform grid over a polygon set for fast exact strict-interior queries of many points.

    A (cell, polygon) pair is PARTIAL when some edge of the polygon may touch the closed cell (exact segment-vs-square
    test widened by 1e-9 m; computed for every edge when the grid is built). Otherwise the whole cell lies on one side
    of the polygon's boundary, which its centre decides. Cells are classified lazily, per polygon subset, the first
    time a query point lands in them: IN (inside a subset polygon that does not touch it), OUT (no subset polygon
    touches or contains it) or MIXED; only points in MIXED cells run the exact edge test (:class:`PolygonSet`),
    against just the subset polygons touching their cell. The answers are therefore identical to testing every
    polygon exactly, whatever the cell size and the order of the queries.
    """

    _COARSE = 8  # fine cells per side of the bounding-box index cells

    def __init__(self, polys: PolygonSet, rings: list[np.ndarray] | None = None, cell_m: float = 1.0,
                 bounds: tuple[float, float, float, float] | None = None):
        """``bounds``: optional (xmin, ymin, xmax, ymax) the grid should cover besides the polygons (where queries
        are expected: points off the grid are answered exactly too, only more slowly). ``rings`` is unused (kept
        for callers of the earlier signature)."""
        self.polys = polys
        self.cell_m = h = float(cell_m)
        m = polys.num
        if m == 0:
            self.x0 = self.y0 = 0.0
            self.nx = self.ny = 1
        else:
            bb = polys.bbox
            lo = np.minimum(bb[:, :2].min(0), bounds[:2]) if bounds is not None else bb[:, :2].min(0)
            hi = np.maximum(bb[:, 2:].max(0), bounds[2:]) if bounds is not None else bb[:, 2:].max(0)
            self.x0 = float(lo[0]) - h
            self.y0 = float(lo[1]) - h
            self.nx = int(np.ceil((hi[0] + h - self.x0) / h)) + 1
            self.ny = int(np.ceil((hi[1] + h - self.y0) / h)) + 1
        self.ncell = self.nx * self.ny
        # PARTIAL (cell * M + polygon) keys, sorted (grouped by cell).
        self.part_key = partial_keys(polys.ax, polys.ay, polys.bx, polys.by, polys.edge_start, self.x0, self.y0, h,
                                              self.nx, self.ny, _COLUMN_SLACK_M)
        # Bounding-box index: (coarse cell * M + polygon) keys of the coarse cells each polygon's bbox overlaps.
        c = self._COARSE
        self.cnx, self.cny = -(-self.nx // c), -(-self.ny // c)
        # The orientation formula can misjudge points within rounding distance (~1e-13 m) of an edge, even just
        # outside the bounding box, so candidate boxes are padded to keep every pair the formula could call inside.
        self.bbox = polys.bbox + np.array([-1.0, -1.0, 1.0, 1.0]) * _BBOX_PAD_M
        if m:
            lo = np.floor((self.bbox[:, :2] - [self.x0, self.y0]) / (h * c)).astype(np.int64)
            hi = np.floor((self.bbox[:, 2:] - [self.x0, self.y0]) / (h * c)).astype(np.int64)
            lo = np.clip(lo, 0, [self.cnx - 1, self.cny - 1])
            hi = np.clip(hi, 0, [self.cnx - 1, self.cny - 1])
            wx, wy = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
            p, j = _expand(wx * wy)
            ccell = (lo[p, 1] + j // wx[p]) * self.cnx + lo[p, 0] + j % wx[p]
            self.bbox_key = np.sort(ccell * m + p)
        else:
            self.bbox_key = np.zeros(0, np.int64)
        self._status: dict[bytes, np.ndarray] = {}
        self._mixed: dict[bytes, list[np.ndarray]] = {}

    def _bbox_pairs(self, px: np.ndarray, py: np.ndarray, subset: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(point index, polygon) of every subset polygon whose bounding box holds the point (closed)."""
        m = max(self.polys.num, 1)
        c = self._COARSE * self.cell_m
        cx = np.floor((px - self.x0) / c)
        cy = np.floor((py - self.y0) / c)
        ok = (cx >= 0) & (cx < self.cnx) & (cy >= 0) & (cy < self.cny)
        cc = np.where(ok, cy * self.cnx + cx, 0).astype(np.int64)
        lo = np.searchsorted(self.bbox_key, cc * m)
        hi = np.where(ok, np.searchsorted(self.bbox_key, (cc + 1) * m), lo)
        i, j = _expand(hi - lo)
        poly = self.bbox_key[lo[i] + j] % m
        bb = self.bbox[poly]
        keep = (px[i] >= bb[:, 0]) & (px[i] <= bb[:, 2]) & (py[i] >= bb[:, 1]) & (py[i] <= bb[:, 3])
        if subset is not None:
            keep &= subset[poly]
        return i[keep], poly[keep]

    def _classify(self, cells: np.ndarray, subset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IN / OUT / MIXED of distinct on-grid cells for a polygon subset, and the subset's PARTIAL pairs of those
        cells (index into ``cells``, polygon; grouped by cell): :func:`pipeline.pdm.kernels.classify_cells`."""
        return classify_cells(cells, subset, self.part_key, self.bbox_key, self.bbox, max(self.polys.num, 1),
                                       self.x0, self.y0, self.cell_m, self.nx, self._COARSE * self.cell_m, self.cnx,
                                       self.cny, *self.polys.edge_index)

    def _classified(self, cell: np.ndarray, subset: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The subset's cell states (``ncell + 1``: the last is the off-grid sentinel, OUT) with every cell of
        ``cell`` classified, and the CSR (slot per cell, 1-based; pointers; polygons) of the subset polygons
        touching each MIXED cell, so that their points need no key search."""
        key = subset.tobytes()
        status = self._status.get(key)
        if status is None:
            status = np.zeros(self.ncell + 1, np.int8)
            status[self.ncell] = _OUT
            self._status[key] = status
            self._mixed[key] = [np.zeros(self.ncell + 1, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)]
        mix = self._mixed[key]
        new = unknown_cells(cell, status)
        if new.size:
            cls, pi, ppoly = self._classify(new, subset)
            status[new] = cls
            is_mixed = cls == _MIXED
            keep = is_mixed[pi]
            cnt = np.bincount(pi[keep], minlength=new.size)[is_mixed]
            slot, ptr, polys = mix
            slot[new[is_mixed]] = ptr.size + np.arange(cnt.size)  # 1-based slot of each new MIXED cell
            mix[1] = np.concatenate([ptr, ptr[-1] + np.cumsum(cnt)])
            mix[2] = np.concatenate([polys, ppoly[keep]])
        return status, mix

    def memberships(self, px: np.ndarray, py: np.ndarray, subset: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """All (point index, polygon id) pairs with the point strictly inside the polygon (order unspecified).

        ``px``, ``py`` 1-D. ``subset``: optional bool (M,) restricting the polygons considered.
        """
        px, py = np.asarray(px, np.float64).ravel(), np.asarray(py, np.float64).ravel()
        i, poly = self._bbox_pairs(px, py, subset)
        inside = self.polys.contains_pairs(px[i], py[i], poly)
        return i[inside], poly[inside]

    def in_any(self, px: np.ndarray, py: np.ndarray, subset: np.ndarray) -> np.ndarray:
        """Whether each point lies strictly inside at least one polygon of ``subset`` (bool (M,)); any shape."""
        shape = np.shape(px)
        fx, fy = np.ravel(px), np.ravel(py)
        subset = np.asarray(subset, bool)
        if not subset.any():
            return np.zeros(shape, bool)
        fx, fy = np.ascontiguousarray(fx, np.float64), np.ascontiguousarray(fy, np.float64)
        cell = grid_cells(fx, fy, self.x0, self.y0, 1.0 / self.cell_m, self.nx, self.ny)
        status, (slot, ptr, polys) = self._classified(cell, subset)
        out = grid_in_any(fx, fy, cell, status, slot, ptr, polys, *self.polys.edge_index)
        return out.reshape(shape)


def polygon_intersects_aabb(ring: np.ndarray, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
    """Whether a polygon ring (closed region) intersects a closed axis-aligned rectangle (touching counts):
    :func:`pipeline.pdm.kernels.polygon_meets_aabb`."""
    ring = np.asarray(ring, np.float64)
    if len(ring) == 0:
        return False
    return bool(polygon_meets_aabb(np.ascontiguousarray(ring[:, 0]), np.ascontiguousarray(ring[:, 1]), float(xmin),
                                   float(ymin), float(xmax), float(ymax)))


def _segments_intersect(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Closed segments a-b (n, 2) vs one segment c-d; touching counts."""

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    def on_seg(p, q, r):  # r on segment p-q given collinear
        return ((np.minimum(p[..., 0], q[..., 0]) <= r[..., 0]) & (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]))
                & (np.minimum(p[..., 1], q[..., 1]) <= r[..., 1]) & (r[..., 1] <= np.maximum(p[..., 1], q[..., 1])))

    c = np.broadcast_to(c, a.shape)
    d = np.broadcast_to(d, a.shape)
    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    general = (np.sign(o1) * np.sign(o2) < 0) & (np.sign(o3) * np.sign(o4) < 0)
    special = ((o1 == 0) & on_seg(a, b, c)) | ((o2 == 0) & on_seg(a, b, d)) | ((o3 == 0) & on_seg(c, d, a)) | (
        (o4 == 0) & on_seg(c, d, b))
    return general | special


def boxes_intersect_polygon(corners_xy: np.ndarray, ring_xy: np.ndarray) -> np.ndarray:
    """(B,) bool: the boxes (B, 4, 2) (corners in order around the box) intersect the polygon ring (V, 2) (open):
    a corner inside the polygon, a polygon vertex inside a box, or an edge of one crossing an edge of the other.
    Boxes whose bounding box misses the polygon's are rejected first."""
    b = corners_xy.shape[0]
    out = np.zeros(b, bool)
    lo, hi = ring_xy.min(0), ring_xy.max(0)
    cand = np.flatnonzero((corners_xy[..., 0].max(1) >= lo[0]) & (corners_xy[..., 0].min(1) <= hi[0])
                          & (corners_xy[..., 1].max(1) >= lo[1]) & (corners_xy[..., 1].min(1) <= hi[1]))
    if not cand.size:
        return out
    c = corners_xy[cand]
    hit = points_in_polygon(c.reshape(-1, 2), ring_xy).reshape(-1, 4).any(axis=1)
    rest = np.flatnonzero(~hit)
    if rest.size:  # a polygon vertex inside the box: its coordinates along the box's two edge directions
        cr = c[rest]
        o, u, v = cr[:, 1], cr[:, 0] - cr[:, 1], cr[:, 2] - cr[:, 1]  # origin RL-ish corner, two edge vectors
        d = ring_xy[None] - o[:, None]
        pu = (d * u[:, None]).sum(-1) / (u * u).sum(-1)[:, None]
        pv = (d * v[:, None]).sum(-1) / (v * v).sum(-1)[:, None]
        inside = ((pu >= 0) & (pu <= 1) & (pv >= 0) & (pv <= 1)).any(axis=1)
        hit[rest[inside]] = True
        rest = rest[~inside]
    b0, b1 = ring_xy, np.roll(ring_xy, -1, axis=0)  # (V, 2) polygon edges
    for r0 in range(0, rest.size, 1024):  # edges crossing, in chunks: (R, 4, V, 2) temporaries stay small
        r = rest[r0:r0 + 1024]
        a0 = c[r][:, :, None]
        a1 = np.roll(c[r], -1, axis=1)[:, :, None]
        args = np.broadcast_arrays(a0, a1, b0[None, None], b1[None, None])
        hit[r[_segments_intersect(*args).any(axis=(1, 2))]] = True
    out[cand] = hit
    return out


def point_segment_distances(p_xy: np.ndarray, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
    """(P, S) distances of points (P, 2) to the closed segments a -> b (S, 2)."""
    ab = b_xy - a_xy
    t = ((p_xy[:, None] - a_xy[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300)[None]
    q = a_xy[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.hypot(p_xy[:, None, 0] - q[..., 0], p_xy[:, None, 1] - q[..., 1])


def _rings_touch(ring_a: np.ndarray, ring_b: np.ndarray) -> bool:
    """The closed polygons share a point: a vertex of one inside the other, or crossing / touching edges."""
    if points_in_polygon(ring_a[:1], ring_b)[0] or points_in_polygon(ring_b[:1], ring_a)[0]:
        return True
    a0, a1 = ring_a, np.roll(ring_a, -1, axis=0)
    b0, b1 = ring_b, np.roll(ring_b, -1, axis=0)
    args = np.broadcast_arrays(a0[:, None], a1[:, None], b0[None], b1[None])
    return bool(_segments_intersect(*args).any())


def polygon_distance(ring_a: np.ndarray, ring_b: np.ndarray) -> float:
    """Shapely's ``a.distance(b)`` for two simple polygons (open rings): 0 when they intersect (or one contains the
    other), else the smallest vertex-to-edge distance either way."""
    if _rings_touch(ring_a, ring_b):
        return 0.0
    ea = np.roll(ring_a, -1, axis=0)
    eb = np.roll(ring_b, -1, axis=0)
    return float(min(point_segment_distances(ring_a, ring_b, eb).min(),
                     point_segment_distances(ring_b, ring_a, ea).min()))


def polygon_polyline_distance(ring: np.ndarray, line_xy: np.ndarray) -> float:
    """Distance between a simple polygon (open ring) and a polyline (n >= 2 points): 0 when the line meets the
    polygon (crosses an edge or has a point inside)."""
    l0, l1 = line_xy[:-1], line_xy[1:]
    if points_in_polygon(line_xy[:1], ring)[0]:
        return 0.0
    r0, r1 = ring, np.roll(ring, -1, axis=0)
    args = np.broadcast_arrays(l0[:, None], l1[:, None], r0[None], r1[None])
    if _segments_intersect(*args).any():
        return 0.0
    return float(min(point_segment_distances(ring, l0, l1).min(), point_segment_distances(line_xy, r0, r1).min()))


def within_polygon(inner: np.ndarray, outer: np.ndarray) -> bool:
    """Shapely's ``inner.within(outer)`` for simple polygons: every vertex of ``inner`` strictly inside ``outer`` and
    no edge of ``inner`` crossing one of ``outer``."""
    if not points_in_polygon(inner, outer).all():
        return False
    a0, a1 = inner, np.roll(inner, -1, axis=0)
    b0, b1 = outer, np.roll(outer, -1, axis=0)
    args = np.broadcast_arrays(a0[:, None], a1[:, None], b0[None], b1[None])
    return not bool(_segments_intersect(*args).any())


def segments_box_distance(p0_xy: np.ndarray, p1_xy: np.ndarray, center_xy: np.ndarray, yaw_rad: np.ndarray,
                          half_length_m: np.ndarray, half_width_m: np.ndarray) -> np.ndarray:
    """Distance of closed segments p0 -> p1 to oriented boxes (0 when they meet), elementwise over broadcast
    shapes (``p0_xy``/``p1_xy``/``center_xy`` (..., 2), the rest (...)). In each box's frame: a Liang-Barsky clip
    tells whether the segment meets the box; otherwise the distance is the smaller of the endpoints' distances to
    the box and the box corners' distances to the segment (:func:`pipeline.pdm.kernels.segments_box_distance`)."""
    p0, p1, c = (np.asarray(v, np.float64) for v in (p0_xy, p1_xy, center_xy))
    shape = np.broadcast_shapes(p0.shape[:-1], p1.shape[:-1], c.shape[:-1], np.shape(yaw_rad), np.shape(half_length_m),
                                np.shape(half_width_m))
    flat = [np.ascontiguousarray(np.broadcast_to(v, shape), np.float64).ravel() for v in (
        p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], c[..., 0], c[..., 1], yaw_rad, half_length_m, half_width_m)]
    return _segments_box_distance(*flat).reshape(shape)


def boxes_distance(center_a: np.ndarray, yaw_a: np.ndarray, hl_a, hw_a, center_b: np.ndarray, yaw_b: np.ndarray,
                   hl_b, hw_b) -> np.ndarray:
    """Distance between oriented boxes A and B, elementwise over broadcast shapes (0 when they overlap): the
    smaller of A's edges against box B and B's edges against box A (which also covers one box inside the other;
    :func:`pipeline.pdm.kernels.boxes_distance`)."""
    ca, cb = np.asarray(center_a, np.float64), np.asarray(center_b, np.float64)
    shape = np.broadcast_shapes(ca.shape[:-1], cb.shape[:-1], np.shape(yaw_a), np.shape(yaw_b), np.shape(hl_a),
                                np.shape(hw_a), np.shape(hl_b), np.shape(hw_b))
    flat = [np.ascontiguousarray(np.broadcast_to(v, shape), np.float64).ravel() for v in (
        ca[..., 0], ca[..., 1], yaw_a, hl_a, hw_a, cb[..., 0], cb[..., 1], yaw_b, hl_b, hw_b)]
    return _boxes_distance(*flat).reshape(shape)


def ego_footprint(rear_axle_pose: np.ndarray, length_m: float, width_m: float, rear_axle_to_center_m: float
                  ) -> np.ndarray:
    """(4, 2) corners FL, RL, RR, FR of the ego box for a rear-axle pose ``x, y, heading`` (nuPlan's CarFootprint)."""
    x, y, h = (float(v) for v in rear_axle_pose[:3])
    center = np.array([x + rear_axle_to_center_m * np.cos(h), y + rear_axle_to_center_m * np.sin(h)])
    return box_corners(center, np.float64(h), length_m / 2, width_m / 2)
