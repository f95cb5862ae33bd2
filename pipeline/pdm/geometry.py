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


@dataclass(frozen=True)
class PolygonSet:
    """Polygons as padded edge arrays for pair-wise exact tests.

    Attributes:
        ax, ay, bx, by: (M, E) edge endpoints; padding repeats the last real vertex (a degenerate edge that can only
            report "on boundary" for a point equal to that real vertex, which is correct).
        bbox: (M, 4) ``xmin, ymin, xmax, ymax``.
        n_edges: (M,) real edge count of each polygon (pair tests only look at that many columns, bucketed by powers
            of two, so a 300-vertex road polygon does not make every 4-vertex lane test 300 edges).
    """

    ax: np.ndarray
    ay: np.ndarray
    bx: np.ndarray
    by: np.ndarray
    bbox: np.ndarray
    n_edges: np.ndarray

    @staticmethod
    def from_rings(rings: list[np.ndarray]) -> PolygonSet:
        m = len(rings)
        e = max([len(r) for r in rings], default=1)
        ax = np.zeros((m, e))
        ay = np.zeros((m, e))
        bx = np.zeros((m, e))
        by = np.zeros((m, e))
        bbox = np.zeros((m, 4))
        for i, r in enumerate(rings):
            n = len(r)
            nxt = np.roll(r, -1, axis=0)
            ax[i, :n], ay[i, :n] = r[:, 0], r[:, 1]
            bx[i, :n], by[i, :n] = nxt[:, 0], nxt[:, 1]
            ax[i, n:] = bx[i, n:] = r[-1, 0]
            ay[i, n:] = by[i, n:] = r[-1, 1]
            bbox[i] = [r[:, 0].min(), r[:, 1].min(), r[:, 0].max(), r[:, 1].max()]
        return PolygonSet(ax, ay, bx, by, bbox, np.array([len(r) for r in rings], np.int64))

    @property
    def num(self) -> int:
        return int(self.ax.shape[0])

    def contains_pairs(self, px: np.ndarray, py: np.ndarray, poly: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
        """Strict-interior test of point ``(px[i], py[i])`` against polygon ``poly[i]`` for 1-D pair arrays."""
        out = np.zeros(px.shape[0], bool)
        if px.shape[0] == 0:
            return out
        width = np.maximum(self.n_edges[poly], 1)
        bucket = np.ceil(np.log2(width)).astype(np.int64)
        for b in np.unique(bucket):
            sel = np.nonzero(bucket == b)[0]
            e = min(1 << int(b), self.ax.shape[1])
            for lo in range(0, sel.shape[0], max(1, chunk // e)):
                idx = sel[lo:lo + max(1, chunk // e)]
                out[idx] = self._contains(px[idx], py[idx], poly[idx], e)
        return out

    def _contains(self, px: np.ndarray, py: np.ndarray, poly: np.ndarray, e: int) -> np.ndarray:
        x, y = px[:, None], py[:, None]
        ax, ay, bx, by = self.ax[poly, :e], self.ay[poly, :e], self.bx[poly, :e], self.by[poly, :e]
        s = (bx - ax) * (y - ay) - (by - ay) * (x - ax)
        up = (ay <= y) & (by > y)
        down = (ay > y) & (by <= y)
        wn = (up & (s > 0)).sum(1) - (down & (s < 0)).sum(1)
        on = ((s == 0) & (x >= np.minimum(ax, bx)) & (x <= np.maximum(ax, bx)) & (y >= np.minimum(ay, by))
              & (y <= np.maximum(ay, by))).any(1)
        return (wn != 0) & ~on


class PolygonGrid:
    """Uniform grid over a polygon set for fast exact strict-interior queries of many points.

    Every cell is classified per polygon once per scene: FULL (the closed cell lies in the polygon's open interior),
    EMPTY, or PARTIAL (some edge may touch the cell; marked conservatively). A query point in a FULL/EMPTY cell gets the
    answer from the table; only points in PARTIAL cells run the exact edge test, against just those polygons. The
    answers are therefore identical to testing every polygon exactly.
    """

    def __init__(self, polys: PolygonSet, rings: list[np.ndarray], cell_m: float = 1.0):
        self.polys = polys
        self.cell_m = float(cell_m)
        m = polys.num
        if m == 0:
            self.x0 = self.y0 = 0.0
            self.nx = self.ny = 1
        else:
            self.x0 = float(polys.bbox[:, 0].min()) - cell_m
            self.y0 = float(polys.bbox[:, 1].min()) - cell_m
            self.nx = int(np.ceil((polys.bbox[:, 2].max() + cell_m - self.x0) / cell_m)) + 1
            self.ny = int(np.ceil((polys.bbox[:, 3].max() + cell_m - self.y0) / cell_m)) + 1
        ncell = self.nx * self.ny
        # PARTIAL: (polygon, cell) keys touched by an edge, for all polygons at once; FULL: interior cell centres
        # minus PARTIAL cells.
        part_key = self._partial_keys(rings, ncell)
        full_key = np.concatenate([i * ncell + self._interior_cells(i, ring) for i, ring in enumerate(rings)]) \
            if rings else np.zeros(0, np.int64)
        full_key = full_key[~np.isin(full_key, part_key)]
        # CSR tables cell -> polygon ids
        self.full_ptr, self.full_ids = self._csr(full_key, ncell)
        self.part_ptr, self.part_ids = self._csr(part_key, ncell)

    @staticmethod
    def _csr(key: np.ndarray, ncell: int) -> tuple[np.ndarray, np.ndarray]:
        """(polygon * ncell + cell) keys -> CSR (ptr (ncell + 1,), polygon ids sorted by cell then polygon)."""
        pid, cell = np.divmod(key.astype(np.int64), ncell)
        order = np.lexsort((pid, cell))
        cell, pid = cell[order], pid[order]
        ptr = np.zeros(ncell + 1, np.int64)
        np.add.at(ptr, cell + 1, 1)
        return np.cumsum(ptr), pid

    def _partial_keys(self, rings: list[np.ndarray], ncell: int) -> np.ndarray:
        """Unique (polygon * ncell + cell) keys of the cells whose closed square any edge of the polygon touches."""
        if not rings:
            return np.zeros(0, np.int64)
        a = np.concatenate([np.asarray(r, np.float64) for r in rings])
        b = np.concatenate([np.roll(np.asarray(r, np.float64), -1, axis=0) for r in rings])
        pid = np.repeat(np.arange(len(rings)), [len(r) for r in rings])
        e, cells = self._touched_cells(a, b)
        return np.unique(pid[e] * ncell + cells)

    def _touched_cells(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(edge index, cell) pairs whose closed square the segment a-b touches (exact segment-vs-square SAT,
        widened by 1e-9 m).

        All edges at once: each edge's bounding-box cell range is expanded into (edge, cell) pairs, and the one
        remaining separating axis (the edge normal) is tested for every pair in one vectorised pass.
        """
        h, eps = self.cell_m, 1e-9
        lo = np.floor((np.minimum(a, b) - [self.x0, self.y0] - eps) / h).astype(np.int64)
        hi = np.floor((np.maximum(a, b) - [self.x0, self.y0] + eps) / h).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, [self.nx - 1, self.ny - 1])
        wx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
        wy = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        cnt = wx * wy
        total = int(cnt.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        e = np.repeat(np.arange(len(a)), cnt)
        j = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)  # index within the edge's cell block
        ix = lo[e, 0] + j % wx[e]
        iy = lo[e, 1] + j // wx[e]
        d = b - a
        nrm = np.stack([-d[:, 1], d[:, 0]], -1)[e]  # (P, 2)
        cx0 = self.x0 + ix * h - a[e, 0]
        cy0 = self.y0 + iy * h - a[e, 1]
        # projections of the four corners on the edge normal
        p00 = cx0 * nrm[:, 0] + cy0 * nrm[:, 1]
        dx, dy = h * nrm[:, 0], h * nrm[:, 1]
        p10, p01 = p00 + dx, p00 + dy
        p11 = p10 + dy
        pmin = np.minimum(np.minimum(p00, p10), np.minimum(p01, p11))
        pmax = np.maximum(np.maximum(p00, p10), np.maximum(p01, p11))
        tol = eps * (np.abs(nrm).sum(1) + 1.0)
        touch = (pmin <= tol) & (pmax >= -tol)
        return e[touch], iy[touch] * self.nx + ix[touch]

    def _interior_cells(self, i: int, ring: np.ndarray) -> np.ndarray:
        """Cells (within the polygon's bbox) whose centre has a non-zero winding number for polygon ``i``.

        Scanline over cell-centre rows: each edge crossing a row adds its direction (+1 up, -1 down) to every cell
        centre left of the crossing (a difference array summed along the row), which is the winding number of a ray
        cast towards +x. O(rows × edges + rows × columns) per polygon, using only the polygon's own edges.
        Centres that lie exactly on an edge are in PARTIAL cells, which override this table.
        """
        xmin, ymin, xmax, ymax = self.polys.bbox[i]
        h = self.cell_m
        ix0 = max(int(np.floor((xmin - self.x0) / h)), 0)
        ix1 = min(int(np.floor((xmax - self.x0) / h)) + 1, self.nx)
        iy0 = max(int(np.floor((ymin - self.y0) / h)), 0)
        iy1 = min(int(np.floor((ymax - self.y0) / h)) + 1, self.ny)
        rows, cols = iy1 - iy0, ix1 - ix0
        if rows <= 0 or cols <= 0 or len(ring) < 3:
            return np.zeros(0, np.int64)
        cy = self.y0 + (np.arange(iy0, iy1) + 0.5) * h
        a = np.asarray(ring, np.float64)
        b = np.roll(a, -1, axis=0)
        ay, by = a[:, 1][None], b[:, 1][None]
        y = cy[:, None]
        up = (ay <= y) & (by > y)
        down = (ay > y) & (by <= y)
        r_idx, e_idx = np.nonzero(up | down)
        if r_idx.size == 0:
            return np.zeros(0, np.int64)
        t = (cy[r_idx] - a[e_idx, 1]) / (b[e_idx, 1] - a[e_idx, 1])
        x_cross = a[e_idx, 0] + t * (b[e_idx, 0] - a[e_idx, 0])
        direction = np.where(up[r_idx, e_idx], 1, -1)
        # cell-centre columns c with x0 + (ix0 + c + 0.5) h < x_cross
        k = np.clip(np.ceil((x_cross - self.x0) / h - 0.5 - ix0), 0, cols).astype(np.int64)
        diff = np.zeros((rows, cols + 1), np.int64)
        np.add.at(diff, (r_idx, np.zeros_like(r_idx)), direction)
        np.add.at(diff, (r_idx, k), -direction)
        inside = np.cumsum(diff, axis=1)[:, :cols] != 0
        iy, ix = np.nonzero(inside)
        return (iy + iy0) * self.nx + (ix + ix0)

    def cell_of(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index of points and whether the point is on the grid at all."""
        ix = np.floor((px - self.x0) / self.cell_m)
        iy = np.floor((py - self.y0) / self.cell_m)
        ok = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        cell = (np.where(ok, iy, 0) * self.nx + np.where(ok, ix, 0)).astype(np.int64)
        return cell, ok

    def memberships(self, px: np.ndarray, py: np.ndarray, subset: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """All (point index, polygon id) pairs with the point strictly inside the polygon.

        ``px``, ``py`` 1-D. ``subset``: optional bool (M,) restricting the polygons considered.
        """
        cell, ok = self.cell_of(px, py)
        pts = np.nonzero(ok)[0]
        cell = cell[pts]
        out_pt, out_poly = [], []
        for ptr, ids, exact in ((self.full_ptr, self.full_ids, False), (self.part_ptr, self.part_ids, True)):
            cnt = ptr[cell + 1] - ptr[cell]
            if cnt.sum() == 0:
                continue
            pt = np.repeat(pts, cnt)
            start = np.repeat(ptr[cell], cnt)
            within = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            poly = ids[start + within]
            if subset is not None:
                keep = subset[poly]
                pt, poly = pt[keep], poly[keep]
            if exact and pt.size:
                inside = self.polys.contains_pairs(px[pt], py[pt], poly)
                pt, poly = pt[inside], poly[inside]
            out_pt.append(pt)
            out_poly.append(poly)
        if not out_pt:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(out_pt), np.concatenate(out_poly)

    def in_any(self, px: np.ndarray, py: np.ndarray, subset: np.ndarray) -> np.ndarray:
        """Whether each point lies strictly inside at least one polygon of ``subset`` (bool (M,)); any shape."""
        shape = np.shape(px)
        fx, fy = np.ravel(px), np.ravel(py)
        out = np.zeros(fx.shape[0], bool)
        if not subset.any():
            return out.reshape(shape)
        cell, ok = self.cell_of(fx, fy)
        # FULL hits first: a cell fully inside any subset polygon settles the point without an edge test.
        full_hit = np.zeros(self.nx * self.ny, bool)
        part_any = np.zeros(self.nx * self.ny, bool)
        fc = np.repeat(np.arange(self.nx * self.ny), np.diff(self.full_ptr))
        full_hit[fc[subset[self.full_ids]]] = True
        pc = np.repeat(np.arange(self.nx * self.ny), np.diff(self.part_ptr))
        part_any[pc[subset[self.part_ids]]] = True
        out = ok & full_hit[cell]
        todo = np.nonzero(ok & ~out & part_any[cell])[0]
        if todo.size:
            pt, _ = self.memberships(fx[todo], fy[todo], subset)
            out[todo[np.unique(pt)]] = True
        return out.reshape(shape)


def polygon_intersects_aabb(ring: np.ndarray, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
    """Whether a polygon ring (closed region) intersects a closed axis-aligned rectangle (touching counts)."""
    if ring[:, 0].max() < xmin or ring[:, 0].min() > xmax or ring[:, 1].max() < ymin or ring[:, 1].min() > ymax:
        return False
    inside = (ring[:, 0] >= xmin) & (ring[:, 0] <= xmax) & (ring[:, 1] >= ymin) & (ring[:, 1] <= ymax)
    if inside.any():
        return True
    sq = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    # A rectangle corner inside (or on) the polygon: strict test plus edge checks below cover the boundary case.
    if points_in_polygon(sq, ring).any():
        return True
    a = ring
    b = np.roll(ring, -1, axis=0)
    for k in range(4):
        c, d = sq[k], sq[(k + 1) % 4]
        if _segments_intersect(a, b, c, d).any():
            return True
    return False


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
