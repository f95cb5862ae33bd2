"""Per-candidate PDM sub-metrics that need no collision loop: DAC, DDC, progress, comfort, lane keeping.

Savitzky-Golay filters are linear, so each (window, order, derivative) filter becomes one (n, n) operator matrix
built in numpy with scipy >= 1.8 ``savgol_filter(mode="interp")`` semantics, including even windows (evaluated half a
sample off-centre in the interior) -- scipy itself is not needed.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np

from pipeline.pdm.kernels import chunk_circles, polyline_nearest
from pipeline.pdm.simulate import StateCol

# Comfort bounds (NAVSIM pdm_comfort_metrics); every check is strict.
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95

DDC_COMPLIANCE_M = 2.0
DDC_VIOLATION_M = 6.0
DDC_HORIZON_STEPS = 10
PROGRESS_THRESHOLD_M = 5.0
LK_MAX_DEVIATION_M = 0.5
LK_MAX_STEPS = 20


def _poly_eval_row(positions: np.ndarray, at: float, order: int, deriv: int, delta: float) -> np.ndarray:
    """Weights w such that w @ y = d^deriv/dx^deriv of the least-squares polynomial through (positions, y) at ``at``."""
    vander = positions[:, None] ** np.arange(order + 1)[None, :]
    pinv = np.linalg.pinv(vander)  # (order+1, w)
    ev = np.zeros(order + 1)
    for p in range(deriv, order + 1):
        ev[p] = factorial(p) / factorial(p - deriv) * at ** (p - deriv)
    return ev @ pinv / delta**deriv


@lru_cache(maxsize=64)
def savgol_operator(n: int, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """(n, n) matrix M with ``M @ y == scipy.signal.savgol_filter(y, window, order, deriv, delta, mode="interp")``."""
    window = min(window, n)
    if order >= window:
        raise ValueError(f"savgol: polyorder {order} must be less than window {window}")
    op = np.zeros((n, n))
    half = window // 2
    local = np.arange(window, dtype=np.float64)
    # Interior: the fit over samples [i - pos_lo, i - pos_lo + window) evaluated at the window's (fractional) centre.
    pos = half - 0.5 if window % 2 == 0 else float(half)
    lo = int(np.floor(pos))  # samples before i
    centre_row = _poly_eval_row(local - pos, 0.0, order, deriv, delta)
    for i in range(half, n - half):
        op[i, i - lo:i - lo + window] = centre_row
    # Edges: one polynomial fitted to the first / last window, evaluated at the edge samples.
    for i in range(half):
        op[i, :window] = _poly_eval_row(local, float(i), order, deriv, delta)
    for i in range(n - half, n):
        op[i, n - window:] = _poly_eval_row(local, float(i - (n - window)), order, deriv, delta)
    return op


def _savgol(y: np.ndarray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    return y @ savgol_operator(y.shape[-1], window, order, deriv, float(delta)).T


def _column_view(y: np.ndarray) -> np.ndarray:
    """``y`` laid out as a column of an interleaved state array (non-unit last stride).

    Matrix products pick their kernel from the operand layout, and kernels round differently: numpy's own loop for
    strided operands, BLAS for contiguous ones. Comfort has always filtered columns of the (K, S, 11) state array
    (strided), so a contiguous column is given that layout again before it is filtered.
    """
    if y.ndim != 2 or y.strides[-1] != y.itemsize:
        return y
    buf = np.empty(y.shape + (2,), y.dtype)
    buf[..., 0] = y
    return buf[..., 0]


def _phase_unwrap(h: np.ndarray) -> np.ndarray:
    adj = np.zeros_like(h)
    adj[..., 1:] = np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
    return h - 2 * np.pi * adj


def _within(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.all((v > lo) & (v < hi), axis=-1)


def comfort(states: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """NAVSIM v1 ``ego_is_comfortable`` over (K, S, 11) states; returns (K, 6) bool in NAVSIM's check order
    (lon accel, lat accel, jerk magnitude, lon jerk, yaw accel, yaw rate)."""
    n = states.shape[1]
    t = np.arange(n, dtype=np.float64) * dt
    delta = float(np.diff(t).mean())
    ax, ay = states[..., StateCol.AX], states[..., StateCol.AY]
    ax_c, ay_c = _column_view(ax), _column_view(ay)
    lon_acc = np.round(_savgol(ax_c, n, 2), 8)
    lat_acc = np.round(_savgol(ay_c, n, 2), 8)
    mag = np.round(_savgol(np.hypot(ax, ay), 8, 2), 8)
    jerk = np.round(_savgol(mag, n, 2, 1, delta), 8)
    lon_smooth = np.round(_savgol(ax_c, 8, 2), 8)
    lon_jerk = np.round(_savgol(lon_smooth, n, 2, 1, delta), 8)
    head = _phase_unwrap(states[..., StateCol.YAW])
    yaw_acc = np.round(_savgol(head, 5, 3, 2, delta), 8)
    yaw_rate = np.round(_savgol(head, 5, 2, 1, delta), 8)
    return np.stack([
        _within(lon_acc, MIN_LON_ACCEL, MAX_LON_ACCEL),
        _within(lat_acc, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
        _within(jerk, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
        _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
        _within(yaw_acc, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
        _within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    ], axis=-1)


def history_comfort(hist_states: np.ndarray, states: np.ndarray, dt: float = 0.1,
                    rear_axle_to_center_m: float = 1.461) -> np.ndarray:
    """v2 HC: history (H, 11) prepended to each candidate's states (K, S, 11); v2 windows, box-centre ax.

    Time axis arange(H + S) * dt as NAVSIM (the missing t0-0.1 s sample is not re-inserted).
    """
    kk = states.shape[0]
    allst = np.concatenate([np.broadcast_to(hist_states, (kk,) + hist_states.shape), states], axis=1)
    n = allst.shape[1]
    delta = float(np.diff(np.arange(n) * dt).mean())
    ax, ay = allst[..., StateCol.AX], allst[..., StateCol.AY]
    om, al = allst[..., StateCol.YAW_RATE], allst[..., StateCol.YAW_ACC]
    ax_c = ax + rear_axle_to_center_m * (om**2 + al)
    lon_acc = np.round(_savgol(ax_c, 8, 2), 8)
    lat_acc = np.round(_savgol(ay, 8, 2), 8)
    mag = np.round(_savgol(np.hypot(ax, ay), 8, 2), 8)
    jerk = np.round(_savgol(mag, 15, 2, 1, delta), 8)
    lon_jerk = np.round(_savgol(np.round(_savgol(ax_c, 8, 2), 8), 15, 2, 1, delta), 8)
    head = _phase_unwrap(allst[..., StateCol.YAW])
    yaw_acc = np.round(_savgol(head, 5, 3, 2, delta), 8)
    yaw_rate = np.round(_savgol(head, 5, 2, 1, delta), 8)
    ok = (_within(lon_acc, MIN_LON_ACCEL, MAX_LON_ACCEL) & _within(lat_acc, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL)
          & _within(jerk, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK) & _within(lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK)
          & _within(yaw_acc, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL)
          & _within(yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE))
    return ok


def driving_direction(cx: np.ndarray, cy: np.ndarray, oncoming: np.ndarray, horizon: int = DDC_HORIZON_STEPS
                      ) -> np.ndarray:
    """DDC {0, 0.5, 1} from box centres ``cx``, ``cy`` (K, S) and the ONCOMING flag (K, S) (zero it in
    intersections for v2)."""
    d = np.zeros(oncoming.shape)
    dx, dy = cx[:, 1:] - cx[:, :-1], cy[:, 1:] - cy[:, :-1]
    d[:, 1:] = np.sqrt(dx * dx + dy * dy)  # the Euclidean norm, as np.linalg.norm computes it
    d[~oncoming] = 0.0
    c = np.concatenate([np.zeros((d.shape[0], 1)), np.cumsum(d, axis=1)], axis=1)
    s = d.shape[1]
    hi = np.arange(s) + 1
    lo = np.maximum(0, np.arange(s) - horizon)
    worst = (c[:, hi] - c[:, lo]).max(axis=1)
    return np.where(worst < DDC_COMPLIANCE_M, 1.0, np.where(worst < DDC_VIOLATION_M, 0.5, 0.0))


class Polyline:
    """A 2-D polyline with arc length: shapely-style ``project`` (nearest segment, first wins on ties, endpoints
    clamp) and point-to-polyline distance.

    Exact search with pruning: consecutive segments are grouped into chunks with a bounding circle; a chunk can hold
    the nearest segment only if its lower bound ``|p - c| - r`` is at most the best upper bound ``min |p - c| + r``
    over chunks, so only those chunks' segments are evaluated. Every segment at the minimum distance survives the
    pruning, so ties resolve to the first segment exactly as a full scan would.
    """

    def __init__(self, xy: np.ndarray, chunk: int = 8):
        keep = np.ones(len(xy), bool)
        keep[1:] = np.any(np.diff(xy, axis=0) != 0, axis=1)  # zero-length segments never win a projection
        self.xy = np.asarray(xy, np.float64)[keep]
        if len(self.xy) < 2:
            raise ValueError("centerline needs at least 2 distinct points")
        self.a = self.xy[:-1]
        self.seg = self.xy[1:] - self.xy[:-1]
        self.seg_len2 = (self.seg**2).sum(-1)
        self.seg_len = np.sqrt(self.seg_len2)
        self._ax, self._ay = self.a[:, 0].copy(), self.a[:, 1].copy()
        self._sx, self._sy = self.seg[:, 0].copy(), self.seg[:, 1].copy()
        self.s0 = np.concatenate([[0.0], np.cumsum(self.seg_len)])[:-1]
        m = len(self.a)
        self.chunk = chunk
        starts = np.arange(0, m, chunk)
        self._c_start = starts
        self._c_count = np.minimum(chunk, m - starts)
        self._c_center, self._c_radius = chunk_circles(np.ascontiguousarray(self.xy[:, 0]),
                                                       np.ascontiguousarray(self.xy[:, 1]), starts, self._c_count)

    def _pair_d2(self, q: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Squared distance from points ``q`` (P, 2) to segments ``j`` (P,), and the foot's fraction along them."""
        return self._pair_d2_xy(q[:, 0], q[:, 1], j)

    def _pair_d2_xy(self, qx: np.ndarray, qy: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ax, ay, sx, sy = self._ax[j], self._ay[j], self._sx[j], self._sy[j]
        f = np.clip(((qx - ax) * sx + (qy - ay) * sy) / self.seg_len2[j], 0.0, 1.0)
        dx = qx - (ax + f * sx)
        dy = qy - (ay + f * sy)
        return dx * dx + dy * dy, f

    def _nearest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and distance of the nearest point for points (P, 2): the first segment at the minimum
        distance, as a full scan finds it (:func:`pipeline.pdm.kernels.polyline_nearest`, with chunk pruning)."""
        qx, qy = np.ascontiguousarray(p[:, 0], np.float64), np.ascontiguousarray(p[:, 1], np.float64)
        jmin, best = polyline_nearest(qx, qy, self._ax, self._ay, self._sx, self._sy, self.seg_len2, self._c_center,
                                      self._c_radius, self._c_start, self._c_count, self.chunk)
        _, fj = self._pair_d2(p, jmin)
        return self.s0[jmin] + fj * self.seg_len[jmin], np.sqrt(best)

    def _nearest_unique(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_nearest` over distinct points only (padded agent slots repeat one position many times)."""
        flat = p.reshape(-1, 2)
        if len(flat) > 256:
            u, inv = np.unique(flat, axis=0, return_inverse=True)
            if len(u) < 0.8 * len(flat):
                s, d = self._nearest(u)
                return s[inv.ravel()], d[inv.ravel()]
        return self._nearest(flat)

    def project(self, p: np.ndarray) -> np.ndarray:
        return self._nearest_unique(p)[0].reshape(p.shape[:-1])

    def distance(self, p: np.ndarray) -> np.ndarray:
        return self._nearest_unique(p)[1].reshape(p.shape[:-1])


def raw_progress(line: Polyline, center_xy: np.ndarray) -> np.ndarray:
    """max(0, s(end) - s(start)) of the box centre at t0 and at the last step, (K,)."""
    start = center_xy[:, 0]
    if np.all(start == start[:1]):  # every simulated candidate starts at the same t0 state: project once
        s0 = line.project(start[:1])
    else:
        s0 = line.project(start)
    return np.clip(line.project(center_xy[:, -1]) - s0, 0.0, None)


def lane_keeping(line: Polyline, center_xy: np.ndarray, in_intersection: np.ndarray) -> np.ndarray:
    """v2 LK {0, 1}: 0 once the centre is > 0.5 m off the centerline for 20 consecutive non-intersection steps."""
    dev = line.distance(center_xy) > LK_MAX_DEVIATION_M
    kk, ss = dev.shape
    run = np.zeros(kk, np.int64)
    fail = np.zeros(kk, bool)
    for t in range(ss):
        skip = in_intersection[:, t]
        run = np.where(skip, run, np.where(dev[:, t], run + 1, 0))
        fail |= run >= LK_MAX_STEPS
    return np.where(fail, 0.0, 1.0)


def normalised_progress(raw: np.ndarray, masked: np.ndarray, multiplier: np.ndarray, masked_ref: float,
                        mode: str) -> np.ndarray:
    """EP, pairwise against the reference (spec §2.5): M_i = max(masked_i, masked_ref)."""
    m = np.maximum(masked, masked_ref)
    big = m > PROGRESS_THRESHOLD_M
    with np.errstate(invalid="ignore", divide="ignore"):
        if mode == "v1":
            ep = np.where(big, masked / np.where(big, m, 1.0), np.where(multiplier == 0.0, 0.0, 1.0))
        else:
            ep = np.where(big, np.clip(raw / np.where(big, m, 1.0), 0.0, 1.0), 1.0)
    return ep
