"""Compiled (numba) inner loops of the PDM labeler, bit-identical to the numpy expressions they replace.

Only IEEE arithmetic (+, -, *, /, comparisons, abs), ``sqrt``/``hypot``/``sin``/``cos`` (the same libm results as
numpy's float64 loops) are used inside, each in the evaluation order of the numpy expression it stands for, and
numba's default ``fastmath=False`` forbids FMA contraction and reassociation. Functions whose numpy float64 loop
is not libm's (``tan``, ``arctan2``, ``arccos``, ``power``: numpy's SIMD implementations round differently) stay in
numpy, called between kernels (numba's ``objmode`` would call them from inside one, but costs about 25 µs per
entry in a kernel this size, more than the Python loop it saves).
``tests/test_pdm_regression.py`` checks every label bit against frozen outputs.

Compiled functions are cached next to this file (``__pycache__``, numba's ``cache=True``): the first run after an
install compiles them once (about 10 s), later processes (label workers included) load them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi
BOX_HIT, BOX_MISS, BOX_UNDECIDED = 1, 2, 3  # box-pair test states (pipeline.pdm.collision)
CELL_UNKNOWN, CELL_IN, CELL_OUT, CELL_MIXED = 0, 1, 2, 3  # grid cell states (pipeline.pdm.geometry.PolygonGrid)


@njit(cache=True, inline="always")
def _room(rows, n):
    """``rows`` (R, C), or a copy with twice the rows when row ``n`` does not fit: output tables of unknown length
    start small and double when full."""
    if n < rows.shape[0]:
        return rows
    out = np.empty((2 * rows.shape[0], rows.shape[1]), rows.dtype)
    out[:n] = rows
    return out


@njit(cache=True, inline="always")
def _lower_bound(a, x) -> int:
    """numpy's ``searchsorted(a, x)`` (side left) on a sorted 1-D array."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


# ------------------------------------------------------------------------------------------------ tracker


@njit(cache=True, inline="always", error_model="numpy")
def wrap(a: float) -> float:
    """:func:`dawam_core.se2.wrap_angle` (``(a + pi) % (2 pi) - pi``) of one value, bit for bit, without the slow
    float modulo where it is not needed: for ``a + pi`` in [-2 pi, 4 pi) numpy's remainder is the exact ``fmod``
    (the argument itself, or minus 2 pi by Sterbenz' lemma) plus, for negative arguments, one rounded addition of
    2 pi -- the same operations are done here; anything else goes through the float modulo."""
    y = a + _PI
    if 0.0 <= y < _TWO_PI:
        r = y
    elif -_TWO_PI <= y < 0.0:
        r = y + _TWO_PI
    elif _TWO_PI <= y < 2.0 * _TWO_PI:
        r = y - _TWO_PI
    elif y != y:  # NaN
        r = y
    else:  # Python's float modulo: numpy's remainder (fmod, then the divisor's sign)
        r = y % _TWO_PI
    return r - _PI


@njit(cache=True, error_model="numpy")
def wrap_angles(a):
    """:func:`wrap` of every value of a 1-D array."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = wrap(a[i])
    return out


@njit(cache=True, error_model="numpy")
def tracker_step(k: int, rx, ry, rh, sr, cr, v_ref_all, ref_slow, ksum, st_prev, st, tan_dl, consts) -> None:
    """One tracker + bicycle step of :func:`pipeline.pdm.simulate._step_loop` for all rows: reads the states of step
    ``k`` (``st_prev`` (11, B)) and ``tan_dl`` (tan of their steer angles), writes step ``k + 1`` into ``st`` --
    all columns but YAW_RATE and YAW_ACC, which need ``tan`` of the new steer angle (:func:`yaw_rates`)."""
    (hzn, dt, wb, q0, q1, long_gain, s1, s2, ba, bb, bc, c_acc, c_steer, dt2, mdt, mdt2, c_b1, c_b0, b2q2, den2,
     stop_v, max_steer, stop_gain, r_lat) = consts
    n = st.shape[1]
    for i in range(n):
        x = st_prev[0, i]
        y = st_prev[1, i]
        th = st_prev[2, i]
        v = st_prev[3, i]
        a = st_prev[5, i]
        dl = st_prev[7, i]
        dv = v - v_ref_all[k, i]
        stop = ref_slow[k, i] and v <= stop_v
        a_cmd = stop_gain * dv if stop else long_gain * dv
        # Lateral LQR: error state at the reference pose of the *current* index.
        e_lat = -(x - rx[k, i]) * sr[k, i] + (y - ry[k, i]) * cr[k, i]
        e_head = wrap(th - rh[k, i])
        al = a_cmd * dt  # linearisation speeds v_j = v + al * j
        hv = hzn * v
        vv = v * v
        va = v * al
        aa = al * al
        p_ = dt * (hv + al * s1)  # sum_j v_j dt
        sq = dt2 * (hv * v + 2.0 * v * al * s1 + aa * s2)  # sum_j (v_j dt)^2
        q_ = p_ / wb
        r_ = (p_ * p_ - sq) / (2.0 * wb)
        b1 = c_b1 * (v * s1 + al * s2)
        b0 = c_b0 * (vv * ba + va * bb + aa * bc)
        g1 = mdt * (v * ksum[k, 0, i] + al * ksum[k, 1, i])
        g0 = mdt2 * (vv * ksum[k, 2, i] + va * ksum[k, 3, i] + aa * ksum[k, 4, i])
        z0 = e_lat + p_ * e_head + r_ * dl + g0
        z1 = wrap(e_head + q_ * dl + g1)  # NAVSIM wraps with arctan2(sin, cos): same value up to rounding
        # z2 = steer angle, already within +-pi/3: its wrap is the identity.
        b0q0 = b0 * q0
        b1q1 = b1 * q1
        steer_rate_cmd = -(b0q0 * z0 + b1q1 * z1 + b2q2 * dl) / (b0q0 * b0 + b1q1 * b1 + den2 + r_lat)
        if stop:
            steer_rate_cmd = 0.0
        # Kinematic bicycle with first-order command lag; integration uses the old speed, heading and steer.
        a_new = c_acc * (a_cmd - a) + a
        d_filt = c_steer * ((dt * steer_rate_cmd + dl) - dl) + dl
        d_rate = (d_filt - dl) / dt
        st[5, i] = a_new
        st[8, i] = d_rate
        st[0, i] = x + v * math.cos(th) * dt
        st[1, i] = y + v * math.sin(th) * dt
        st[2, i] = wrap(th + v * tan_dl[i] / wb * dt)
        st[3, i] = v + a_new * dt
        d_new = dl + d_rate * dt
        # np.clip: NaN stays NaN
        st[7, i] = d_new if d_new != d_new else min(max(d_new, -max_steer), max_steer)


@njit(cache=True, error_model="numpy")
def yaw_rates(st_prev, st, tan_dl, wb: float, dt: float) -> None:
    """YAW_RATE and YAW_ACC of step ``st`` from its speed and ``tan_dl`` = tan of its steer angle."""
    for i in range(st.shape[1]):
        om = st[3, i] * tan_dl[i] / wb
        st[9, i] = om
        st[10, i] = (om - st_prev[9, i]) / dt


# ------------------------------------------------------------------------------------ boxes and contacts


@njit(cache=True, inline="always", error_model="numpy")
def box_precheck(c1x, c1y, yaw1, cos1, sin1, hl1, hw1, c2x, c2y, yaw2, cos2, sin2, hl2, hw2, margin, quick_tol,
                 deep_m, quick) -> int:
    """The certain part of :func:`pipeline.pdm.collision.boxes_intersect` for one pair of boxes (centre, heading and
    its cos/sin, half length/width): HIT (inscribed circles overlap, or the boxes overlap by more than ``deep_m`` on
    all four separating axes), MISS (bounding circles apart, or a separating axis with a gap above ``margin``) or
    UNDECIDED (near touching: FCL decides).

    ``quick``: first reject, without trigonometry, the pairs that the separating-axis test certainly rejects: the
    relative angle's |cos| and |sin| are taken from the products of the headings' cos/sin (off by < 1e-9 for
    headings below 1e6 rad) and the gap must exceed the margin by another ``quick_tol``, far above any difference
    between the two evaluations -- so exactly the same pairs come out MISS, at a fraction of the cost.
    """
    if quick and abs(yaw1) < 1e6 and abs(yaw2) < 1e6:
        d0 = c2x - c1x
        d1 = c2y - c1y
        cr = abs(cos1 * cos2 + sin1 * sin2)
        sr = abs(sin2 * cos1 - cos2 * sin1)
        m = margin + quick_tol
        if (abs(d0 * cos1 + d1 * sin1) > hl1 + hl2 * cr + hw2 * sr + m
                or abs(-d0 * sin1 + d1 * cos1) > hw1 + hl2 * sr + hw2 * cr + m
                or abs(d0 * cos2 + d1 * sin2) > hl2 + hl1 * cr + hw1 * sr + m
                or abs(-d0 * sin2 + d1 * cos2) > hw2 + hl1 * sr + hw1 * cr + m):
            return BOX_MISS
    d0 = c2x - c1x
    d1 = c2y - c1y
    dist = math.hypot(d0, d1)
    if dist < min(hl1, hw1) + min(hl2, hw2) - margin:
        return BOX_HIT
    if not dist <= math.hypot(hl1, hw1) + math.hypot(hl2, hw2) + margin:
        return BOX_MISS
    rel = yaw2 - yaw1
    cr = abs(math.cos(rel))
    sr = abs(math.sin(rel))
    along = abs(d0 * cos1 + d1 * sin1)
    across = abs(-d0 * sin1 + d1 * cos1)
    along2 = abs(d0 * cos2 + d1 * sin2)
    across2 = abs(-d0 * sin2 + d1 * cos2)
    r_along = hl1 + hl2 * cr + hw2 * sr
    r_across = hw1 + hl2 * sr + hw2 * cr
    r_along2 = hl2 + hl1 * cr + hw1 * sr
    r_across2 = hw2 + hl1 * sr + hw1 * cr
    if (along < r_along - deep_m and across < r_across - deep_m and along2 < r_along2 - deep_m
            and across2 < r_across2 - deep_m):
        return BOX_HIT
    if (along > r_along + margin or across > r_across + margin or along2 > r_along2 + margin
            or across2 > r_across2 + margin):
        return BOX_MISS
    return BOX_UNDECIDED


@njit(cache=True, error_model="numpy")
def precheck_pairs(c1x, c1y, yaw1, cos1, sin1, hl1, hw1, c2x, c2y, yaw2, cos2, sin2, hl2, hw2, margin, quick_tol,
                   deep_m, quick):
    """:func:`box_precheck` of pair arrays (P,) (half sizes too): int8 HIT / MISS / UNDECIDED."""
    out = np.empty(c1x.shape[0], np.int8)
    for i in range(c1x.shape[0]):
        out[i] = box_precheck(c1x[i], c1y[i], yaw1[i], cos1[i], sin1[i], hl1[i], hw1[i], c2x[i], c2y[i], yaw2[i],
                              cos2[i], sin2[i], hl2[i], hw2[i], margin, quick_tol, deep_m, quick)
    return out


@njit(cache=True, error_model="numpy")
def window_pairs(emin_x, emin_y, emax_x, emax_y, amin_x, amin_y, amax_x, amax_y, order, cluster):
    """:func:`pipeline.pdm.collision._window_pairs` after its per-window bounds: (window, candidate, agent) of every
    candidate whose window box meets the agent's, in (window, cluster, agent, member) order; clusters of
    ``cluster`` consecutive candidates of ``order`` are tested first with the union of their members' boxes."""
    kk, nw = emin_x.shape
    na = amin_x.shape[1]
    out = np.empty((1024, 3), np.int64)
    n = 0
    for w in range(nw):
        for g0 in range(0, kk, cluster):
            g1 = min(g0 + cluster, kk)
            k0 = order[g0]
            gx0, gy0, gx1, gy1 = emin_x[k0, w], emin_y[k0, w], emax_x[k0, w], emax_y[k0, w]
            for j in range(g0 + 1, g1):
                kj = order[j]
                gx0 = min(gx0, emin_x[kj, w])
                gy0 = min(gy0, emin_y[kj, w])
                gx1 = max(gx1, emax_x[kj, w])
                gy1 = max(gy1, emax_y[kj, w])
            for a in range(na):
                if not (gx0 <= amax_x[w, a] and gx1 >= amin_x[w, a] and gy0 <= amax_y[w, a]
                        and gy1 >= amin_y[w, a]):
                    continue
                for j in range(g0, g1):
                    kj = order[j]
                    if (emin_x[kj, w] <= amax_x[w, a] and emax_x[kj, w] >= amin_x[w, a]
                            and emin_y[kj, w] <= amax_y[w, a] and emax_y[kj, w] >= amin_y[w, a]):
                        out = _room(out, n)
                        out[n, 0], out[n, 1], out[n, 2] = w, kj, a
                        n += 1
    return out[:n, 0].copy(), out[:n, 1].copy(), out[:n, 2].copy()


@njit(cache=True, error_model="numpy")
def morton_codes(x, y, x_min, y_min, cell_m):
    """Z-order codes of points on a ``cell_m`` grid from (x_min, y_min): 16 bits per axis interleaved, cells
    clipped to 0 .. 65535."""
    out = np.empty(x.shape[0], np.uint64)
    for i in range(x.shape[0]):
        ix = np.uint64(min(max(math.floor((x[i] - x_min) / cell_m), 0.0), 65535.0))
        iy = np.uint64(min(max(math.floor((y[i] - y_min) / cell_m), 0.0), 65535.0))
        code = np.uint64(0)
        for b in range(16):
            code |= ((ix >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b)
            code |= ((iy >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + 1)
        out[i] = code
    return out


@njit(cache=True, error_model="numpy")
def contact_entries(k, a, t0, t1, offsets, projected, use_moving, e_cx, e_cy, e_yaw, e_cos, e_sin, dir_x, dir_y,
                    moving, hl1, hw1, ego_r, a_cx, a_cy, a_r, a_valid, a_yaw, a_cos, a_sin, a_hl, a_hw, margin,
                    quick_tol, deep_m):
    """The entries of :meth:`pipeline.pdm.collision._Scorer.entries` for pairs (candidate ``k[p]``, live agent
    ``a[p]``) x steps ``t0 .. t1-1`` x ``offsets``, in (pair, step, offset) order: bounding circles meet at the
    (projected) ego centre and a valid agent frame, and the box test is not a certain MISS. Returns (pair, step,
    offset index, status) as the columns of an int64 table, and the projected (x, y) as those of a float table."""
    ints = np.empty((1024, 4), np.int64)
    xy = np.empty((1024, 2))
    n = 0
    n_off = offsets.shape[0]
    for p in range(k.shape[0]):
        kp = k[p]
        ap = a[p]
        for t in range(t0, t1):
            if use_moving and not moving[kp, t]:
                continue
            ex = e_cx[kp, t]
            ey = e_cy[kp, t]
            for oi in range(n_off):
                off = offsets[oi]
                f = t + off
                if not a_valid[ap, f]:
                    continue
                if off != 0 and projected:
                    dt = off * 0.1
                    qx = ex + dir_x[kp, t] * dt
                    qy = ey + dir_y[kp, t] * dt
                else:
                    qx = ex
                    qy = ey
                dx = qx - a_cx[ap, f]
                dy = qy - a_cy[ap, f]
                lim = ego_r + a_r[ap, f] + margin
                if not dx * dx + dy * dy <= lim * lim:
                    continue
                st = box_precheck(qx, qy, e_yaw[kp, t], e_cos[kp, t], e_sin[kp, t], hl1, hw1, a_cx[ap, f],
                                  a_cy[ap, f], a_yaw[ap, f], a_cos[ap, f], a_sin[ap, f], a_hl[ap, f], a_hw[ap, f],
                                  margin, quick_tol, deep_m, True)
                if st == BOX_MISS:
                    continue
                ints, xy = _room(ints, n), _room(xy, n)
                ints[n, 0], ints[n, 1], ints[n, 2], ints[n, 3] = p, t, oi, st
                xy[n, 0], xy[n, 1] = qx, qy
                n += 1
    return ints[:n], xy[:n]


@njit(cache=True, error_model="numpy")
def box_corner_points(cx, cy, cos, sin, half_length, half_width):
    """Corners FL, RL, RR, FR of boxes (N,) as (4, N) x and y (the arithmetic of
    :func:`pipeline.pdm.geometry.box_corners`)."""
    n = cx.shape[0]
    px = np.empty((4, n))
    py = np.empty((4, n))
    for i in range(n):
        hc, hs = half_length * cos[i], half_length * sin[i]
        wc, ws = half_width * cos[i], half_width * sin[i]
        px[0, i], py[0, i] = (cx[i] + hc) - ws, (cy[i] + hs) + wc
        px[1, i], py[1, i] = (cx[i] - hc) - ws, (cy[i] - hs) + wc
        px[2, i], py[2, i] = (cx[i] - hc) + ws, (cy[i] - hs) - wc
        px[3, i], py[3, i] = (cx[i] + hc) + ws, (cy[i] + hs) - wc
    return px, py


@njit(cache=True, inline="always", error_model="numpy")
def _segment_box_distance(p0x, p0y, p1x, p1y, cx, cy, yaw, hl, hw) -> float:
    """:func:`pipeline.pdm.geometry.segments_box_distance` of one segment and one oriented box."""
    c = math.cos(yaw)
    s = math.sin(yaw)
    e0x, e0y, e1x, e1y = p0x - cx, p0y - cy, p1x - cx, p1y - cy
    ax, bx = c * e0x + s * e0y, c * e1x + s * e1y  # box-frame ends
    ay, by = -s * e0x + c * e0y, -s * e1x + c * e1y
    dx, dy = bx - ax, by - ay
    # Liang-Barsky against |x| <= hl, |y| <= hw: p * t <= q for the four sides
    t_lo, t_hi = 0.0, 1.0
    meets = True
    for side in range(4):
        if side == 0:
            p, q = -dx, ax + hl
        elif side == 1:
            p, q = dx, hl - ax
        elif side == 2:
            p, q = -dy, ay + hw
        else:
            p, q = dy, hw - ay
        if p < 0:
            t_lo = max(t_lo, q / p)
        elif p > 0:
            t_hi = min(t_hi, q / p)
        elif p == 0 and q < 0:
            meets = False
    if meets and t_lo <= t_hi:
        return 0.0
    d_end = min(math.hypot(max(abs(ax) - hl, 0.0), max(abs(ay) - hw, 0.0)),
                math.hypot(max(abs(bx) - hl, 0.0), max(abs(by) - hw, 0.0)))
    seg2 = max(dx * dx + dy * dy, 1e-300)
    d_corner = np.inf
    for corner in range(4):  # FL, RL, RR, FR
        kx = hl if corner == 0 or corner == 3 else -hl
        ky = hw if corner <= 1 else -hw
        f = min(max(((kx - ax) * dx + (ky - ay) * dy) / seg2, 0.0), 1.0)
        d_corner = min(d_corner, math.hypot(kx - (ax + f * dx), ky - (ay + f * dy)))
    return min(d_end, d_corner)


@njit(cache=True, error_model="numpy")
def segments_box_distance(p0x, p0y, p1x, p1y, cx, cy, yaw, hl, hw):
    """Distance of closed segments to oriented boxes (0 when they meet), elementwise over 1-D arrays."""
    out = np.empty(p0x.shape[0])
    for i in range(p0x.shape[0]):
        out[i] = _segment_box_distance(p0x[i], p0y[i], p1x[i], p1y[i], cx[i], cy[i], yaw[i], hl[i], hw[i])
    return out


@njit(cache=True, inline="always", error_model="numpy")
def _edges_box_distance(cx, cy, yaw, hl, hw, ox, oy, oyaw, ohl, ohw) -> float:
    """The smallest distance of box (cx, cy, yaw, hl, hw)'s four edges to box O (corners as
    :func:`pipeline.pdm.geometry.box_corners`: FL, RL, RR, FR; x + lon cos - lat sin, y + lon sin + lat cos)."""
    c = math.cos(yaw)
    s = math.sin(yaw)
    flx, fly = cx + hl * c - hw * s, cy + hl * s + hw * c
    rlx, rly = cx + -hl * c - hw * s, cy + -hl * s + hw * c
    rrx, rry = cx + -hl * c - -hw * s, cy + -hl * s + -hw * c
    frx, fry = cx + hl * c - -hw * s, cy + hl * s + -hw * c
    d = _segment_box_distance(flx, fly, rlx, rly, ox, oy, oyaw, ohl, ohw)
    d = min(d, _segment_box_distance(rlx, rly, rrx, rry, ox, oy, oyaw, ohl, ohw))
    d = min(d, _segment_box_distance(rrx, rry, frx, fry, ox, oy, oyaw, ohl, ohw))
    return min(d, _segment_box_distance(frx, fry, flx, fly, ox, oy, oyaw, ohl, ohw))


@njit(cache=True, inline="always", error_model="numpy")
def _box_distance(ax, ay, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw) -> float:
    """Distance between oriented boxes A and B (0 when they overlap): A's edges against B, B's edges against A."""
    return min(_edges_box_distance(ax, ay, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw),
               _edges_box_distance(bx, by, byaw, bhl, bhw, ax, ay, ayaw, ahl, ahw))


@njit(cache=True, error_model="numpy")
def boxes_distance(ax, ay, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw):
    """:func:`_box_distance` elementwise over 1-D arrays."""
    out = np.empty(ax.shape[0])
    for i in range(ax.shape[0]):
        out[i] = _box_distance(ax[i], ay[i], ayaw[i], ahl[i], ahw[i], bx[i], by[i], byaw[i], bhl[i], bhw[i])
    return out


# ------------------------------------------------------------------------------------------ map containment


@njit(cache=True, inline="always", error_model="numpy")
def _contains(x, y, m, ax, ay, bx, by, heights, h_start, elem_start, elem_ptr, elem_edges) -> bool:
    """Strict-interior test of point (x, y) against polygon m over the edges of the point's elementary y-interval
    (non-zero winding; a zero orientation inside the edge's bounding box is "on the boundary": False)."""
    lo = h_start[m]
    n_h = h_start[m + 1] - lo
    r = _lower_bound(heights[lo:lo + n_h], y)  # the polygon's distinct vertex heights below y
    if r < n_h and heights[lo + r] == y:
        el = elem_start[m] + 2 * r
    elif 0 < r < n_h:
        el = elem_start[m] + 2 * r - 1
    else:
        return False
    wn = 0
    for q in range(elem_ptr[el], elem_ptr[el + 1]):
        e = elem_edges[q]
        eax, eay, ebx, eby = ax[e], ay[e], bx[e], by[e]
        s = (ebx - eax) * (y - eay) - (eby - eay) * (x - eax)
        if eay <= y and eby > y and s > 0:
            wn += 1
        elif eay > y and eby <= y and s < 0:
            wn -= 1
        if s == 0 and min(eax, ebx) <= x <= max(eax, ebx) and min(eay, eby) <= y <= max(eay, eby):
            return False
    return wn != 0


@njit(cache=True, error_model="numpy")
def contains_pairs(px, py, poly, ax, ay, bx, by, heights, h_start, elem_start, elem_ptr, elem_edges):
    """:meth:`pipeline.pdm.geometry.PolygonSet.contains_pairs`: point i strictly inside polygon ``poly[i]``."""
    out = np.zeros(px.shape[0], np.bool_)
    for i in range(px.shape[0]):
        out[i] = _contains(px[i], py[i], poly[i], ax, ay, bx, by, heights, h_start, elem_start, elem_ptr,
                           elem_edges)
    return out


@njit(cache=True, error_model="numpy")
def slab_index(ay, by, edge_start):
    """The y-slab edge index of :class:`pipeline.pdm.geometry.PolygonSet`: per polygon its sorted distinct vertex
    heights (``heights``, offsets ``h_start``) and the CSR lists (``elem_ptr`` / ``elem_edges``, edges ascending)
    of the edges whose closed y-range contains each elementary interval (each height alone, then each open gap
    between consecutive heights: 2 n - 1 per polygon, offsets ``elem_start``)."""
    m_all = edge_start.shape[0] - 1
    n_e = ay.shape[0]
    heights = np.empty(n_e)
    h_start = np.zeros(m_all + 1, np.int64)
    elem_start = np.zeros(m_all + 1, np.int64)
    lo_of = np.empty(n_e, np.int64)
    hi_of = np.empty(n_e, np.int64)
    n_h_all = 0
    for m in range(m_all):
        e0, e1 = edge_start[m], edge_start[m + 1]
        hs = np.sort(ay[e0:e1])
        n_h = 0
        for i in range(hs.shape[0]):
            if n_h == 0 or hs[i] != heights[n_h_all + n_h - 1]:
                heights[n_h_all + n_h] = hs[i]
                n_h += 1
        base = n_h_all
        for e in range(e0, e1):
            y_lo, y_hi = min(ay[e], by[e]), max(ay[e], by[e])
            lo_of[e] = _lower_bound(heights[base:base + n_h], y_lo)
            hi_of[e] = _lower_bound(heights[base:base + n_h], y_hi)
        n_h_all += n_h
        h_start[m + 1] = n_h_all
        elem_start[m + 1] = elem_start[m] + max(2 * n_h - 1, 0)
    n_el = elem_start[m_all]
    elem_ptr = np.zeros(n_el + 1, np.int64)
    for m in range(m_all):
        for e in range(edge_start[m], edge_start[m + 1]):
            for el in range(elem_start[m] + 2 * lo_of[e], elem_start[m] + 2 * hi_of[e] + 1):
                elem_ptr[el + 1] += 1
    for el in range(n_el):
        elem_ptr[el + 1] += elem_ptr[el]
    fill = elem_ptr[:-1].copy()
    elem_edges = np.empty(elem_ptr[n_el], np.int64)
    for m in range(m_all):
        for e in range(edge_start[m], edge_start[m + 1]):
            for el in range(elem_start[m] + 2 * lo_of[e], elem_start[m] + 2 * hi_of[e] + 1):
                elem_edges[fill[el]] = e
                fill[el] += 1
    return heights[:n_h_all].copy(), h_start, elem_start, elem_ptr, elem_edges


@njit(cache=True, error_model="numpy")
def partial_keys(ax, ay, bx, by, edge_start, x0, y0, h, nx, ny, slack):
    """:class:`pipeline.pdm.geometry.PolygonGrid`'s PARTIAL keys, sorted: ``cell * M + polygon`` for every grid cell
    whose closed square some edge of the polygon touches (exact segment-vs-square SAT widened by 1e-9 m; each edge's
    cells enumerated column by column over the segment's slack-widened y-range, as the numpy version did)."""
    eps = 1e-9
    m_all = edge_start.shape[0] - 1
    mm = max(m_all, 1)
    ncell = nx * ny
    last = np.full(ncell, -1, np.int64)
    pairs = np.empty((4096, 2), np.int64)  # (cell, polygon)
    n = 0
    for m in range(m_all):
        for e in range(edge_start[m], edge_start[m + 1]):
            eax, eay, ebx, eby = ax[e], ay[e], bx[e], by[e]
            lo_x = max(np.int64(math.floor(((min(eax, ebx) - x0) - eps) / h)), 0)
            lo_y = max(np.int64(math.floor(((min(eay, eby) - y0) - eps) / h)), 0)
            hi_x = min(np.int64(math.floor(((max(eax, ebx) - x0) + eps) / h)), nx - 1)
            hi_y = min(np.int64(math.floor(((max(eay, eby) - y0) + eps) / h)), ny - 1)
            if hi_y - lo_y + 1 <= 0:
                continue
            dx = ebx - eax
            dy = eby - eay
            slope = dy / dx
            vertical = not np.isfinite(slope) or abs(dx) < 1e-12
            n0, n1 = -dy, dx
            tol = eps * (abs(n0) + abs(n1) + 1.0)
            hx, hy = h * n0, h * n1
            for ix in range(lo_x, hi_x + 1):
                x_lo = max(x0 + ix * h - slack, min(eax, ebx))
                x_hi = min(x0 + (ix + 1) * h + slack, max(eax, ebx))
                if vertical:
                    ya, yb = min(eay, eby), max(eay, eby)
                else:
                    ya, yb = eay + slope * (x_lo - eax), eay + slope * (x_hi - eax)
                iy_lo = max(np.int64(math.floor((min(ya, yb) - y0 - slack) / h)), lo_y)
                iy_hi = min(np.int64(math.floor((max(ya, yb) - y0 + slack) / h)), hi_y)
                cx0 = x0 + ix * h - eax
                for iy in range(iy_lo, iy_hi + 1):
                    cy0 = y0 + iy * h - eay
                    p00 = cx0 * n0 + cy0 * n1
                    p10 = p00 + hx
                    p01 = p00 + hy
                    p11 = p10 + hy
                    pmin = min(min(p00, p10), min(p01, p11))
                    pmax = max(max(p00, p10), max(p01, p11))
                    if pmin <= tol and pmax >= -tol:
                        c = iy * nx + ix
                        if last[c] != m:
                            last[c] = m
                            pairs = _room(pairs, n)
                            pairs[n, 0], pairs[n, 1] = c, m
                            n += 1
    # counting sort by cell (stable: polygons ascending within a cell) -> the sorted unique keys
    start = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        start[pairs[i, 0] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    keys = np.empty(n, np.int64)
    for i in range(n):
        c = pairs[i, 0]
        keys[start[c]] = c * mm + pairs[i, 1]
        start[c] += 1
    return keys


@njit(cache=True, error_model="numpy")
def grid_cells(px, py, x0, y0, inv, nx, ny):
    """Flat grid cell of each point (``nx * ny``, a sentinel, off the grid)."""
    out = np.empty(px.shape[0], np.int64)
    for i in range(px.shape[0]):
        fx = (px[i] - x0) * inv
        fy = (py[i] - y0) * inv
        if fx >= 0 and fx < nx and fy >= 0 and fy < ny:
            out[i] = np.int64(fy) * nx + np.int64(fx)
        else:
            out[i] = nx * ny
    return out


@njit(cache=True, error_model="numpy")
def unknown_cells(cell, status):
    """The distinct cells of ``cell`` whose status is still UNKNOWN, ascending."""
    seen = np.zeros(status.shape[0], np.bool_)
    cnt = 0
    for c in cell:
        if status[c] == CELL_UNKNOWN and not seen[c]:
            seen[c] = True
            cnt += 1
    out = np.empty(cnt, np.int64)
    j = 0
    for c in range(status.shape[0]):
        if seen[c]:
            out[j] = c
            j += 1
    return out


@njit(cache=True, error_model="numpy")
def classify_cells(cells, subset, part_key, bbox_key, bbox, m, x0, y0, h, nx, coarse_h, cnx, cny, ax, ay, bx, by,
                   heights, h_start, elem_start, elem_ptr, elem_edges):
    """:meth:`pipeline.pdm.geometry.PolygonGrid._classify`: per distinct on-grid cell, IN (its centre strictly
    inside a subset polygon that no edge of which touches the cell), else MIXED (a subset polygon touches it), else
    OUT; and the subset's PARTIAL (cell index, polygon) pairs, grouped by cell."""
    n = cells.shape[0]
    status = np.empty(n, np.int8)
    pairs = np.empty((256, 2), np.int64)  # (cell index, polygon)
    k = 0
    for i in range(n):
        c = cells[i]
        mixed = False
        for q in range(_lower_bound(part_key, c * m), _lower_bound(part_key, (c + 1) * m)):
            poly = part_key[q] % m
            if subset[poly]:
                mixed = True
                pairs = _room(pairs, k)
                pairs[k, 0], pairs[k, 1] = i, poly
                k += 1
        iy = c // nx
        ix = c - iy * nx
        px = x0 + (ix + 0.5) * h
        py = y0 + (iy + 0.5) * h
        full = False
        gx = math.floor((px - x0) / coarse_h)
        gy = math.floor((py - y0) / coarse_h)
        if gx >= 0 and gx < cnx and gy >= 0 and gy < cny:
            cc = np.int64(gy * cnx + gx)
            for q in range(_lower_bound(bbox_key, cc * m), _lower_bound(bbox_key, (cc + 1) * m)):
                poly = bbox_key[q] % m
                if not (px >= bbox[poly, 0] and px <= bbox[poly, 2] and py >= bbox[poly, 1]
                        and py <= bbox[poly, 3] and subset[poly]):
                    continue
                key = c * m + poly
                pos = _lower_bound(part_key, key)
                if pos < part_key.shape[0] and part_key[pos] == key:
                    continue  # touched: its cells are MIXED, not decided by the centre
                if _contains(px, py, poly, ax, ay, bx, by, heights, h_start, elem_start, elem_ptr, elem_edges):
                    full = True
                    break
        status[i] = CELL_IN if full else (CELL_MIXED if mixed else CELL_OUT)
    return status, pairs[:k, 0].copy(), pairs[:k, 1].copy()


@njit(cache=True, error_model="numpy")
def grid_in_any(px, py, cell, status, slot, ptr, mixed_polys, ax, ay, bx, by, heights, h_start, elem_start,
                elem_ptr, elem_edges):
    """Point strictly inside some polygon of a subset, from its classified cells: IN, OUT, or for a MIXED cell the
    exact test against the subset polygons touching the cell (CSR ``slot`` / ``ptr`` / ``mixed_polys``)."""
    out = np.zeros(px.shape[0], np.bool_)
    for i in range(px.shape[0]):
        c = cell[i]
        st = status[c]
        if st == CELL_IN:
            out[i] = True
        elif st == CELL_MIXED:
            s = slot[c]
            for q in range(ptr[s - 1], ptr[s]):
                if _contains(px[i], py[i], mixed_polys[q], ax, ay, bx, by, heights, h_start, elem_start, elem_ptr,
                             elem_edges):
                    out[i] = True
                    break
    return out


@njit(cache=True, inline="always", error_model="numpy")
def _orient(px, py, qx, qy, rx, ry) -> float:
    return (qx - px) * (ry - py) - (qy - py) * (rx - px)


@njit(cache=True, inline="always", error_model="numpy")
def _on_segment(px, py, qx, qy, rx, ry) -> bool:
    """r within the bounding box of p-q (r on the segment when the three are collinear)."""
    return min(px, qx) <= rx <= max(px, qx) and min(py, qy) <= ry <= max(py, qy)


@njit(cache=True, inline="always", error_model="numpy")
def _segments_meet(ax, ay, bx, by, cx, cy, dx, dy) -> bool:
    """Closed segments a-b and c-d intersect (touching counts): proper crossing, or an end point on the other."""
    o1, o2 = _orient(ax, ay, bx, by, cx, cy), _orient(ax, ay, bx, by, dx, dy)
    o3, o4 = _orient(cx, cy, dx, dy, ax, ay), _orient(cx, cy, dx, dy, bx, by)
    if ((o1 > 0 and o2 < 0) or (o1 < 0 and o2 > 0)) and ((o3 > 0 and o4 < 0) or (o3 < 0 and o4 > 0)):
        return True
    return ((o1 == 0 and _on_segment(ax, ay, bx, by, cx, cy)) or (o2 == 0 and _on_segment(ax, ay, bx, by, dx, dy))
            or (o3 == 0 and _on_segment(cx, cy, dx, dy, ax, ay)) or (o4 == 0 and _on_segment(cx, cy, dx, dy, bx, by)))


@njit(cache=True, error_model="numpy")
def polygon_meets_aabb(x, y, xmin, ymin, xmax, ymax) -> bool:
    """:func:`pipeline.pdm.geometry.polygon_intersects_aabb`: an open ring (x, y) as a closed region against a
    closed axis-aligned rectangle (touching counts): a vertex in the rectangle, a rectangle corner strictly inside
    the polygon (non-zero winding, not on an edge), or an edge crossing a rectangle side."""
    n = x.shape[0]
    if x.max() < xmin or x.min() > xmax or y.max() < ymin or y.min() > ymax:
        return False
    for i in range(n):
        if xmin <= x[i] <= xmax and ymin <= y[i] <= ymax:
            return True
    sx = (xmin, xmax, xmax, xmin)
    sy = (ymin, ymin, ymax, ymax)
    for k in range(4):
        px, py = sx[k], sy[k]
        wn = 0
        on = False
        for i in range(n):
            j = (i + 1) % n
            s = _orient(x[i], y[i], x[j], y[j], px, py)
            if y[i] <= py and y[j] > py and s > 0:
                wn += 1
            elif y[i] > py and y[j] <= py and s < 0:
                wn -= 1
            if s == 0 and _on_segment(x[i], y[i], x[j], y[j], px, py):
                on = True
        if wn != 0 and not on:
            return True
    for k in range(4):
        cx, cy, dx, dy = sx[k], sy[k], sx[(k + 1) % 4], sy[(k + 1) % 4]
        for i in range(n):
            j = (i + 1) % n
            if _segments_meet(x[i], y[i], x[j], y[j], cx, cy, dx, dy):
                return True
    return False


# ------------------------------------------------------------------------------------------------ polylines


@njit(cache=True, error_model="numpy")
def chunk_circles(x, y, c_start, c_count):
    """Bounding circles of consecutive-segment chunks of a polyline (points ``c_start .. c_start + count``): centre
    of the points' bounding box and the largest distance to it, widened by 1e-12 relative + 1e-12 m."""
    nc = c_start.shape[0]
    center = np.empty((nc, 2))
    radius = np.empty(nc)
    for c in range(nc):
        i0, i1 = c_start[c], c_start[c] + c_count[c] + 1
        x0, x1, y0, y1 = x[i0], x[i0], y[i0], y[i0]
        for i in range(i0 + 1, i1):
            x0, x1 = min(x0, x[i]), max(x1, x[i])
            y0, y1 = min(y0, y[i]), max(y1, y[i])
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        r = 0.0
        for i in range(i0, i1):
            dx, dy = x[i] - cx, y[i] - cy
            r = max(r, math.sqrt(dx * dx + dy * dy))
        center[c, 0], center[c, 1] = cx, cy
        radius[c] = r * (1 + 1e-12) + 1e-12
    return center, radius


@njit(cache=True, error_model="numpy")
def polyline_nearest(px, py, ax, ay, sx, sy, seg_len2, c_center, c_radius, c_start, c_count, chunk):
    """:meth:`pipeline.pdm.metrics.Polyline._nearest` for points (P,): per point the first segment at the minimum
    squared distance and that distance. Chunks of ``chunk`` consecutive segments with bounding circles prune the
    search: the chunk with the lowest bound ``|p - c| - r`` gives an upper bound (its best segment, widened by a
    1e-9 relative + 1e-9 m slack), and every chunk whose bound does not exceed it is scanned -- the minimum and its
    first segment are those of a full scan."""
    n = px.shape[0]
    m = ax.shape[0]
    nc = c_center.shape[0]
    jmin = np.empty(n, np.int64)
    best = np.empty(n)
    lb = np.empty(nc)
    for i in range(n):
        qx, qy = px[i], py[i]
        c1 = 0
        for c in range(nc):
            dx, dy = qx - c_center[c, 0], qy - c_center[c, 1]
            lb[c] = math.sqrt(dx * dx + dy * dy) - c_radius[c]
            if lb[c] < lb[c1]:
                c1 = c
        d2_1 = np.inf
        for o in range(chunk):
            j = min(c_start[c1] + o, m - 1)
            d2_1 = min(d2_1, _segment_d2(qx, qy, ax[j], ay[j], sx[j], sy[j], seg_len2[j]))
        ub = math.sqrt(d2_1) * (1 + 1e-9) + 1e-9
        b, bj = np.inf, -1
        for c in range(nc):
            if lb[c] <= ub:
                for j in range(c_start[c], c_start[c] + c_count[c]):
                    d2 = _segment_d2(qx, qy, ax[j], ay[j], sx[j], sy[j], seg_len2[j])
                    if d2 < b or bj < 0:
                        b, bj = d2, j
        jmin[i] = bj
        best[i] = b
    return jmin, best


@njit(cache=True, inline="always", error_model="numpy")
def _segment_d2(qx, qy, ax, ay, sx, sy, len2) -> float:
    f = min(max(((qx - ax) * sx + (qy - ay) * sy) / len2, 0.0), 1.0)
    dx = qx - (ax + f * sx)
    dy = qy - (ay + f * sy)
    return dx * dx + dy * dy


# ------------------------------------------------------------------------------------------------ PDM-Closed


@njit(cache=True, inline="always", error_model="numpy")
def _strictly_inside(x, y, rx, ry) -> bool:
    """:func:`pipeline.geometry.points_in_polygon` of one point and one open ring: non-zero winding number, False on
    the boundary (same orientation expression)."""
    n = rx.shape[0]
    wn = 0
    for e in range(n):
        ax, ay = rx[e], ry[e]
        bx, by = rx[(e + 1) % n], ry[(e + 1) % n]
        s = (bx - ax) * (y - ay) - (by - ay) * (x - ax)
        if s == 0 and min(ax, bx) <= x <= max(ax, bx) and min(ay, by) <= y <= max(ay, by):
            return False
        if ay <= y and by > y and s > 0:
            wn += 1
        elif ay > y and by <= y and s < 0:
            wn -= 1
    return wn != 0


@njit(cache=True, inline="always", error_model="numpy")
def _path_pose_raw(q, base, n, length, progress, states, out, r, heading_sin, heading_cos) -> None:
    """``pipeline.pdm.reference._lerp`` before its heading wrap: row ``r`` of ``out`` = the path (``n`` points from
    ``base`` in the flat ``progress``/``states``) at progress ``q`` clipped to [1e-5, length], SciPy ``interp1d``'s
    arithmetic; the heading's sine and cosine go to ``heading_sin/cos`` (numpy wraps it with ``arctan2``)."""
    if q != q:
        hi = n - 1
    else:
        q = min(max(q, 1e-5), length)
        hi = min(max(_lower_bound(progress[base:base + n], q), 1), n - 1)
    hi += base
    lo = hi - 1
    dp = progress[hi] - progress[lo]
    for c in range(3):
        out[r, c] = (states[hi, c] - states[lo, c]) / dp * (q - progress[lo]) + states[lo, c]
    heading_sin[r] = math.sin(out[r, 2])
    heading_cos[r] = math.cos(out[r, 2])


@njit(cache=True, inline="always", error_model="numpy")
def _path_pose_finish(out, r, heading) -> None:
    """The rest of ``_lerp``: the wrapped heading, then NaN (a zero-length segment) -> 0 in every column."""
    out[r, 2] = heading
    for c in range(3):
        if out[r, c] != out[r, c]:
            out[r, c] = 0.0


@njit(cache=True, error_model="numpy")
def corridor_hits(cx, cy, ignored, yaw, hl, hw, reach, corridor, half_w):
    """PDM-Closed's driving-corridor members: the (step, object) pairs, step-major then object order, whose box
    comes within ``half_w`` of a segment of the ``corridor`` line (K, 2); ``cx``/``cy`` (T, N) the forecast centres,
    ``reach`` (N,) circumradius + ``half_w``. Pairs beyond the corridor's bounding box by ``reach``, and segments
    whose bounding box is, are not measured (they cannot be that close)."""
    n_steps, n_obj = cx.shape
    lo_x, lo_y = corridor[:, 0].min(), corridor[:, 1].min()
    hi_x, hi_y = corridor[:, 0].max(), corridor[:, 1].max()
    out_t = np.empty(n_steps * n_obj, np.int64)
    out_n = np.empty(n_steps * n_obj, np.int64)
    k = 0
    for t in range(n_steps):
        for n in range(n_obj):
            x, y, r = cx[t, n], cy[t, n], reach[n]
            if ignored[n] or not (x + r >= lo_x and y + r >= lo_y and x - r <= hi_x and y - r <= hi_y):
                continue
            for j in range(corridor.shape[0] - 1):
                ax, ay, bx, by = corridor[j, 0], corridor[j, 1], corridor[j + 1, 0], corridor[j + 1, 1]
                if (min(ax, bx) <= x + r and max(ax, bx) >= x - r and min(ay, by) <= y + r
                        and max(ay, by) >= y - r
                        and _segment_box_distance(ax, ay, bx, by, x, y, yaw[n], hl[n], hw[n]) <= half_w):
                    out_t[k], out_n[k] = t, n
                    k += 1
                    break
    return out_t[:k], out_n[:k]


@njit(cache=True, error_model="numpy")
def idm_begin(t, heading, poses, prog, vel, v_target, path_of, upd_ptr, upd_prog, upd_cx, upd_cy, upd_yaw, upd_hl,
              upd_hw, upd_speed, ring_prog, ring_ptr, ring_x, ring_y, consts, lead, ratio, rel_sin, rel_cos) -> None:
    """First half of PDM-Closed's IDM step ``t`` for every proposal (row), in place (the arithmetic and order of
    NAVSIM's per-proposal loop; :func:`pipeline.pdm.reference._unroll` runs the loop):

    - finishes the poses of step ``t - 1`` with their wrapped ``heading`` (numpy's ``arctan2``, computed between);
    - at a leading-object update step (``t`` a multiple of the interval), the nearest object or red light ahead of
      each proposal: ``lead`` columns 3.. (ahead?, its progress ``prog + distance``, its speed) and the sine and
      cosine of its yaw relative to the ego (``rel_sin/cos``; numpy's ``arctan2`` wraps it before
      :func:`idm_advance`);
    - ``ratio`` = v / v_target (numpy raises it to the IDM exponent).

    Tables of update step ``u`` (steps ``every, 2 every, ..``): the union of the paths' corridor objects
    ``upd_ptr[u]:upd_ptr[u + 1]`` (observation order) with their forecast centre, yaw, half sizes and speed;
    ``upd_prog`` holds, from ``n_paths * upd_ptr[u]`` on, an (n_paths, nu) table of their centroid progress on each
    path (NaN: not in that path's corridor). Red lights: ``ring_prog`` (n_paths, R), polygons ``ring_ptr`` into
    ``ring_x/y``. ``consts``: a_max, b_max, min gap, headway, exponent, dt, rear axle to centre, ego half length,
    ego half width, update interval."""
    rac, hl_e, hw_e, every = consts[6], consts[7], consts[8], int(consts[9])
    m = prog.shape[0]
    for r in range(m):
        _path_pose_finish(poses[:, t - 1], r, heading[r])
        ratio[r] = vel[r, t - 1] / v_target[r]
    if t % every != 0:  # the steps between updates keep the previous lead
        return
    u = t // every - 1
    o0, nu = upd_ptr[u], upd_ptr[u + 1] - upd_ptr[u]
    n_paths, n_rings = ring_prog.shape[0], ring_ptr.shape[0] - 1
    h_e = math.hypot(hl_e, hw_e)
    d_ring = np.empty(n_rings)
    d_centre = np.empty(nu)  # ego centre to object centre, for the objects ahead
    for r in range(m):
        p = path_of[r]
        cur = prog[r, t - 1]
        ex, ey, eyaw = poses[r, t - 1, 0], poses[r, t - 1, 1], poses[r, t - 1, 2]
        cx, cy = ex + rac * math.cos(eyaw), ey + rac * math.sin(eyaw)
        # red lights: 0 with the ego centre inside, else the ring edges' distance to the ego box
        ring_d = np.inf
        for c in range(n_rings):
            rx, ry = ring_x[ring_ptr[c]:ring_ptr[c + 1]], ring_y[ring_ptr[c]:ring_ptr[c + 1]]
            if _strictly_inside(cx, cy, rx, ry):
                d_ring[c] = 0.0
            else:
                d = np.inf
                k = rx.shape[0]
                for e in range(k):
                    d = min(d, _segment_box_distance(rx[e], ry[e], rx[(e + 1) % k], ry[(e + 1) % k], cx, cy, eyaw,
                                                     hl_e, hw_e))
                d_ring[c] = d
            if ring_prog[p, c] > cur:
                ring_d = min(ring_d, d_ring[c])
        # objects: exact box distances only where an object could be the nearest (the centre distance bounds it from
        # above, minus both circumradii from below; 1e-6 m slack for rounding)
        tab = n_paths * o0 + p * nu
        ub = ring_d
        for j in range(nu):
            if upd_prog[tab + j] > cur:
                d_centre[j] = math.hypot(cx - upd_cx[o0 + j], cy - upd_cy[o0 + j])
                ub = min(ub, d_centre[j])
        # argmin over [objects, red lights] of the distance where ahead, first on ties
        best, k_best, ahead = np.inf, 0, False
        for j in range(nu):
            o = o0 + j
            if upd_prog[tab + j] > cur:
                ahead = True
                if d_centre[j] - math.hypot(upd_hl[o], upd_hw[o]) - h_e <= ub + 1e-6:
                    d = _box_distance(cx, cy, eyaw, hl_e, hw_e, upd_cx[o], upd_cy[o], upd_yaw[o], upd_hl[o],
                                      upd_hw[o])
                    if d < best:
                        best, k_best = d, j
        for c in range(n_rings):
            if ring_prog[p, c] > cur:
                ahead = True
                if d_ring[c] < best:
                    best, k_best = d_ring[c], nu + c
        if best == np.inf and nu == 0:  # np.argmin of an all-inf row: column 0, unmasked
            best = d_ring[0]
        # agents only move; static objects and red lights stand still
        speed, yaw = (upd_speed[o0 + k_best], upd_yaw[o0 + k_best]) if k_best < nu else (0.0, 0.0)
        lead[r, 3], lead[r, 4], lead[r, 5] = 1.0 if ahead else 0.0, cur + best, speed
        rel = yaw - eyaw
        rel_sin[r] = math.sin(rel)
        rel_cos[r] = math.cos(rel)


@njit(cache=True, error_model="numpy")
def idm_advance(t, update, rel_wrapped, ratio_pow, poses, prog, vel, path_of, path_base, path_n, path_length,
                progress, states, free, consts, lead, heading_sin, heading_cos) -> None:
    """Second half of PDM-Closed's IDM step ``t`` (after :func:`idm_begin`): at an update step the new lead (the
    object found ahead moving at its speed projected on the ego heading, ``cos(rel_wrapped)``; nothing ahead:
    ``free``), then the IDM acceleration with ``ratio_pow`` = (v / v_target) ** exponent, clipped to
    [-b_max, a_max]; progress, speed and the path pose at the new progress (its heading's sine and cosine in
    ``heading_sin/cos``, wrapped by numpy's ``arctan2`` and stored by the next :func:`idm_begin`). ``lead`` (M, 6):
    the current lead (progress, velocity, rear length), then what :func:`idm_begin` found."""
    a, b, g0, hw, dt = consts[0], consts[1], consts[2], consts[3], consts[5]
    denom = 2 * math.sqrt(a * b)
    for r in range(prog.shape[0]):
        if update:
            if lead[r, 3] != 0.0:
                lead[r, 0] = lead[r, 4]
                lead[r, 1] = lead[r, 5] * math.cos(rel_wrapped[r]) if lead[r, 5] > 0 else 0.0
                lead[r, 2] = 0.0
            else:
                lead[r, 0], lead[r, 1], lead[r, 2] = free[r, 0], free[r, 1], free[r, 2]
        x, v = prog[r, t - 1], vel[r, t - 1]
        s_star = g0 + v * hw + (v * (v - lead[r, 1])) / denom
        gap = lead[r, 0] - x - lead[r, 2]
        s_alpha = gap if (gap > g0 or gap != gap) else g0  # np.maximum: NaN propagates
        q = s_star / s_alpha
        v_dot = a * (1 - ratio_pow[r] - q * q)
        if v_dot < -b:
            v_dot = -b
        elif v_dot > a:
            v_dot = a
        prog[r, t] = x + dt * v
        vel[r, t] = v + dt * v_dot
        p = path_of[r]
        _path_pose_raw(prog[r, t], path_base[p], path_n[p], path_length[r], progress, states, poses[:, t], r,
                       heading_sin, heading_cos)


@njit(cache=True, error_model="numpy")
def path_poses_raw(q, path_of, path_base, path_n, path_length, progress, states, out, heading_sin, heading_cos):
    """:func:`_path_pose_raw` for every row (the unroll's first poses)."""
    for r in range(q.shape[0]):
        p = path_of[r]
        _path_pose_raw(q[r], path_base[p], path_n[p], path_length[r], progress, states, out, r, heading_sin,
                       heading_cos)


@njit(cache=True, error_model="numpy")
def path_poses_finish(out, heading):
    """:func:`_path_pose_finish` for every row (the unroll's last poses)."""
    for r in range(out.shape[0]):
        _path_pose_finish(out, r, heading[r])


__all__ = ["wrap", "wrap_angles", "tracker_step", "yaw_rates", "box_precheck", "precheck_pairs", "window_pairs",
           "morton_codes", "contact_entries", "box_corner_points", "segments_box_distance", "boxes_distance",
           "contains_pairs", "slab_index", "polygon_meets_aabb", "partial_keys", "grid_cells", "unknown_cells",
           "classify_cells", "grid_in_any", "chunk_circles", "polyline_nearest", "corridor_hits", "idm_begin",
           "idm_advance", "path_poses_raw", "path_poses_finish"]
