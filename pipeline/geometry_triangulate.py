"""Ear-clipping triangulation of simple polygons (pure numpy), for filled map areas in Foxglove.

Written here rather than taken from a library: trimesh's ``triangulate_polygon`` needs shapely plus an engine
(mapbox_earcut, manifold3d or triangle), and the project uses no shapely.
"""

from __future__ import annotations

import numpy as np

_REL_EPS = 1e-12  # area tolerance relative to the squared polygon extent: collinear below it


def ring_area_m2(xy_m: np.ndarray) -> float:
    """Signed shoelace area of an open ring (n, 2): positive when counter-clockwise."""
    xy = np.asarray(xy_m, np.float64)
    if len(xy) < 3:
        return 0.0
    xy = xy - xy.mean(axis=0)  # city coordinates are ~1e3-1e6 m: centring avoids cancellation
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def triangle_areas_m2(xy_m: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m,) signed areas of the triangles ``(m, 3)`` (vertex indices into ``xy_m``)."""
    xy = np.asarray(xy_m, np.float64)
    p = (xy - xy.mean(axis=0))[np.asarray(triangles, np.int64).reshape(-1, 3)] if len(xy) else np.zeros((0, 3, 2))
    return 0.5 * ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                  - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))


def triangulate_ring(xy_m: np.ndarray) -> np.ndarray:
    """Triangles covering a simple polygon given as an open ring (n, 2), as (at most n - 2, 3) int64 indices into
    ``xy_m``, every triangle counter-clockwise with a positive area.

    Either orientation is accepted. Repeated vertices (the closing vertex too) and collinear vertices are dropped
    without a triangle (they add no area). Ears are clipped one at a time: a convex vertex whose triangle holds no
    reflex vertex. A self-intersecting ring may leave no such ear; the corner with the largest triangle is then
    clipped anyway, so the call always ends (the fill of such a ring is approximate, never an exception).

    Raises:
        ValueError: ``xy_m`` is not (n, 2) finite values.
    """
    xy = np.asarray(xy_m, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"triangulate_ring needs finite (n, 2) vertices, got shape {xy.shape}")
    n = len(xy)
    if n < 3:
        return np.zeros((0, 3), np.int64)
    xy = xy - xy.mean(axis=0)  # precision of the corner tests far from the origin
    scale = float(np.max(np.ptp(xy, axis=0))) ** 2
    if scale == 0.0:
        return np.zeros((0, 3), np.int64)
    eps = _REL_EPS * scale
    idx = [i for i in range(n) if not np.array_equal(xy[i], xy[(i + 1) % n])]
    idx = _drop_straight(xy, idx, eps)
    if ring_area_m2(xy[idx]) < 0:
        idx.reverse()  # work counter-clockwise: ears are then the left turns
    return np.array([(idx[a], idx[b], idx[c]) for a, b, c in _clip_ears(xy[idx], eps)], np.int64).reshape(-1, 3)


def _drop_straight(xy: np.ndarray, idx: list[int], eps: float) -> list[int]:
    """The ring without the interior points of straight runs (collinear with both neighbours and between them): they
    add no triangle, but every ear test would check them (map polygons are often sampled every metre)."""
    if len(idx) <= 3:
        return idx
    p = xy[idx]
    a, c = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    cross = (p[:, 0] - a[:, 0]) * (c[:, 1] - p[:, 1]) - (p[:, 1] - a[:, 1]) * (c[:, 0] - p[:, 0])
    ahead = (p[:, 0] - a[:, 0]) * (c[:, 0] - p[:, 0]) + (p[:, 1] - a[:, 1]) * (c[:, 1] - p[:, 1]) > 0  # no spike
    keep = ~((np.abs(cross) <= eps) & ahead)
    if keep.sum() < 3:
        return idx
    return [i for i, k in zip(idx, keep) if k]


def _clip_ears(pts: np.ndarray, eps: float) -> list[tuple[int, int, int]]:
    """Ear clipping of a counter-clockwise ring on a doubly linked list; triangles as positions in ``pts``.

    Walks the ring: a flat corner (|cross| <= eps: a straight run or a spike) is unlinked without a triangle, a
    convex corner with no reflex vertex in its triangle is clipped, anything else is passed. Only the two neighbours
    of a removed corner change, so each step tests one corner against the (shrinking) reflex set."""
    m = len(pts)
    nxt, prv = [(i + 1) % m for i in range(m)], [(i - 1) % m for i in range(m)]
    xs, ys = pts[:, 0].tolist(), pts[:, 1].tolist()

    def cross(i: int) -> float:
        a, c = prv[i], nxt[i]
        return (xs[i] - xs[a]) * (ys[c] - ys[i]) - (ys[i] - ys[a]) * (xs[c] - xs[i])

    reflex = {i for i in range(m) if cross(i) <= eps}
    reflex_pts: np.ndarray | None = None
    out: list[tuple[int, int, int]] = []
    count, i, passed = m, 0, 0
    while count > 3:
        c = cross(i)
        clip = False
        if c > eps:
            if reflex_pts is None:
                reflex_pts = pts[sorted(reflex)] if reflex else np.zeros((0, 2))
            clip = not _holds_any(pts[[prv[i]]], pts[[i]], pts[[nxt[i]]], reflex_pts, eps)[0]
        if abs(c) > eps and not clip and passed <= count:
            i, passed = nxt[i], passed + 1
            continue
        if passed > count:  # a whole turn without an ear: the ring is not simple; clip its fattest corner
            i = max(_ring(nxt, i), key=cross)
            c = cross(i)
        if c > eps:
            out.append((prv[i], i, nxt[i]))
        a, b = prv[i], nxt[i]
        nxt[a], prv[b] = b, a
        count -= 1
        for j in (i, a, b):  # the removed corner leaves the reflex set; its neighbours' corners changed
            was = j in reflex
            now = j != i and cross(j) <= eps
            if was != now:
                reflex.symmetric_difference_update({j})
                reflex_pts = None
        i, passed = a, 0
    if count == 3:
        a, b = prv[i], nxt[i]
        if cross(i) > eps:
            out.append((a, i, b))
    return out


def _ring(nxt: list[int], start: int) -> list[int]:
    out, j = [start], nxt[start]
    while j != start:
        out.append(j)
        j = nxt[j]
    return out


def _holds_any(a: np.ndarray, b: np.ndarray, c: np.ndarray, pts: np.ndarray, eps: float) -> np.ndarray:
    """(m,) bool: some point of ``pts`` (r, 2) lies inside or on the counter-clockwise triangle ``a[i], b[i], c[i]``
    other than at a corner (a reflex vertex there would make the ear's cut leave the polygon)."""
    if not len(pts) or not len(a):
        return np.zeros(len(a), bool)
    q = pts[None]  # (1, r, 2) against (m, 1, 2) corners

    def side(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (v[:, None, 0] - u[:, None, 0]) * (q[..., 1] - u[:, None, 1]) \
            - (v[:, None, 1] - u[:, None, 1]) * (q[..., 0] - u[:, None, 0])

    inside = (side(a, b) >= -eps) & (side(b, c) >= -eps) & (side(c, a) >= -eps)
    corner = np.zeros_like(inside)
    for v in (a, b, c):
        corner |= np.all(q == v[:, None, :], axis=-1)
    return np.any(inside & ~corner, axis=1)
