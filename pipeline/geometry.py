"""Pure, vectorised 2-D geometry helpers (array in, array out; metres and radians).

Poses are ``(..., 3)`` arrays ``x, y, yaw``. ``a_from_b`` transforms map coordinates in frame ``b`` to frame ``a``.
"""

from __future__ import annotations

import numpy as np

from dawam_core.se2 import wrap_angle


def points_in_polygon(points_xy: np.ndarray, ring_xy: np.ndarray, chunk: int = 1 << 14) -> np.ndarray:
    """Strict-interior test of points ``(P, 2)`` against one open ring ``(n, 2)`` → (P,) bool.

    Non-zero winding number from the exact orientation ``cross(b - a, p - a)`` of every edge; a zero orientation with
    the point inside the edge's bounding box means "on the boundary" and gives False (NAVSIM's shapely ``contains``:
    exact, no tolerance).
    """
    p = np.asarray(points_xy, np.float64).reshape(-1, 2)
    a = np.asarray(ring_xy, np.float64)
    b = np.roll(a, -1, axis=0)
    ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
    out = np.zeros(len(p), bool)
    step = max(1, chunk // max(1, len(a)))
    for lo in range(0, len(p), step):
        x, y = p[lo:lo + step, 0:1], p[lo:lo + step, 1:2]
        s = (bx - ax) * (y - ay) - (by - ay) * (x - ax)
        wn = ((ay <= y) & (by > y) & (s > 0)).sum(1) - ((ay > y) & (by <= y) & (s < 0)).sum(1)
        on = ((s == 0) & (x >= np.minimum(ax, bx)) & (x <= np.maximum(ax, bx)) & (y >= np.minimum(ay, by))
              & (y <= np.maximum(ay, by))).any(1)
        out[lo:lo + step] = (wn != 0) & ~on
    return out


def polyline_arclength(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``(n,)`` of a polyline ``(n, 2)``, starting at 0."""
    if len(xy) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def resample_polyline(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a polyline at (about) uniform arc-length spacing, keeping both end points."""
    s = polyline_arclength(xy)
    if len(xy) < 2 or s[-1] <= 0:
        return np.asarray(xy, np.float64).copy()
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], -1)


def polyline_headings(xy: np.ndarray) -> np.ndarray:
    """Heading of each vertex of a polyline (forward difference, last repeats)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def project_to_polyline(points_xy: np.ndarray, line_xy: np.ndarray) -> np.ndarray:
    """Arc-length position ``(P,)`` of the closest point on the polyline for each point."""
    a, b = line_xy[:-1], line_xy[1:]
    s0 = polyline_arclength(line_xy)[:-1]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, -1), 1e-12)
    ap = points_xy[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], -1) / L2, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    d2 = np.sum((points_xy[:, None, :] - closest) ** 2, -1)
    j = np.argmin(d2, axis=1)
    return s0[j] + t[np.arange(len(points_xy)), j] * np.sqrt(L2[j])


def interp_poses(t_src: np.ndarray, poses_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses ``(T, 3)`` (yaw unwrapped) at times ``t_dst`` (clamped at the ends)."""
    yaw = np.unwrap(poses_src[:, 2])
    out = np.stack([np.interp(t_dst, t_src, poses_src[:, 0]), np.interp(t_dst, t_src, poses_src[:, 1]),
                    np.interp(t_dst, t_src, yaw)], -1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out
