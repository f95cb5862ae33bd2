"""NAVSIM's trajectory simulation, vectorised over candidates: resample to 41 states at 0.1 s, fit the reference speed
and curvature profiles, then a batched LQR tracker drives a kinematic bicycle model (spec pdm_labels.md §1.2).

Frame: the scene's t0 rear-axle frame (the ego starts at the origin with heading 0). Units: m, s, rad.

Two exact reformulations keep this fast without changing the numbers beyond float rounding:

* The speed fit's normal matrix ``AᵀA + λRᵀR`` does not depend on the headings (each displacement row carries
  ``cos²θ + sin²θ = 1``), so its (well-conditioned) pseudo-inverse is computed once, not per candidate.
* The curvature fit is rewritten in the curvature values themselves, where it is a tridiagonal system solved with a
  batched Thomas sweep instead of a 40x40 pseudo-inverse per candidate (same unique minimiser).

NAVSIM's banded "jerk" matrix quirk (issues #52, #136) is kept: the regulariser is a ridge on the accelerations plus a
single true jerk term on the last pair.

Layout and batching (bit-identical results): candidates are simulated as step-major columns (one contiguous row of
K values per step and state), the profile fit runs in cache-sized blocks, and the tracker steps all rows together
(one compiled pass per step, :func:`pipeline.pdm.kernels.tracker_step`; ``tan`` stays numpy's).
Every operation is per row except the speed-fit GEMM, whose BLAS rounding depends on the operand layout and, for
small batches, on the batch size; its operand keeps the layout it always had (column-major, batch-independent), and
:func:`simulate` derives it from its input array exactly as before. ``wrap_angle_fast`` is numpy's float modulo
reproduced bit for bit (compiled).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import numpy as np

from pipeline.pdm.kernels import tracker_step, wrap_angles, yaw_rates
from pipeline.types import PACIFICA, EgoSpec


def wrap_angle_fast(yaw_rad: np.ndarray) -> np.ndarray:
    """:func:`dawam_core.se2.wrap_angle` (``(a + pi) % (2 pi) - pi``), bit for bit and fast
    (:func:`pipeline.pdm.kernels.wrap`, elementwise); any shape."""
    a = np.asarray(yaw_rad, np.float64)
    return wrap_angles(np.ascontiguousarray(a).ravel()).reshape(a.shape)


SIM_DT_S = 0.1
SIM_STEPS = 40  # 41 states incl. t0


class StateCol(IntEnum):
    """Columns of simulated states (NAVSIM ``StateIndex``): rear axle; velocity/acceleration in the ego frame."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6
    STEER = 7
    STEER_RATE = 8
    YAW_RATE = 9
    YAW_ACC = 10


@dataclass(frozen=True)
class TrackerParams:
    """LQR tracker and bicycle parameters (NAVSIM defaults)."""

    q_long: float = 10.0
    r_long: float = 1.0
    q_lat: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lat: float = 1.0
    horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5
    stopping_speed_mps: float = 0.2
    max_steer_rad: float = np.pi / 3
    accel_tau_s: float = 0.2
    steer_tau_s: float = 0.05


DEFAULT_TRACKER = TrackerParams()


def _resample_index(times_s: np.ndarray, out_times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.clip(out_times_s, times_s[0], times_s[-1])
    idx = np.clip(np.searchsorted(times_s, t, side="right") - 1, 0, len(times_s) - 2)
    return idx, (t - times_s[idx]) / (times_s[idx + 1] - times_s[idx])


def resample_poses(poses_xyh: np.ndarray, times_s: np.ndarray, out_times_s: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses (K, T, 3) given at ``times_s`` (T,) to ``out_times_s`` (S,), headings unwrapped.

    Query times are clipped to ``[times_s[0], times_s[-1]]`` (a short trajectory holds its last pose), as nuPlan's
    ``InterpolatedTrajectory`` sampled by NAVSIM's ``get_trajectory_as_array``.
    """
    idx, w = _resample_index(times_s, out_times_s)
    p = poses_xyh.copy()
    p[..., 2] = np.unwrap(p[..., 2], axis=-1)
    a, b = p[:, idx], p[:, idx + 1]
    # (The result's memory layout -- step-major, from the fancy index -- is part of what the labeler always did:
    # :func:`simulate` derives its GEMM operand layout from it.)
    return a + (b - a) * w[None, :, None]


def resample_columns(poses_xyh: np.ndarray, times_s: np.ndarray, out_times_s: np.ndarray) -> np.ndarray:
    """:func:`resample_poses` as (3, S, K) columns x, y, heading (step-major: one contiguous row per step)."""
    idx, w = _resample_index(times_s, out_times_s)
    out = np.empty((3, len(out_times_s), poses_xyh.shape[0]))
    for c in range(3):
        col = np.ascontiguousarray(poses_xyh[..., c].T)  # (T, K)
        if c == 2:
            col = np.unwrap(col, axis=0)
        a, b = col[idx], col[idx + 1]
        out[c] = a + (b - a) * w[:, None]
    return out


@lru_cache(maxsize=8)
def _speed_fit_operator(n_disp: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """(n_disp, n_disp) map from projected displacements to [v0, a_0 .. a_{n-2}] (see module doc)."""
    # Row i of the (heading-free) design: [dt, dt^2 * 1{j <= i} for j = 1..n-1].
    rows = np.zeros((n_disp, n_disp))
    rows[:, 0] = dt
    rows[:, 1:] = np.tril(np.ones((n_disp, n_disp - 1)), k=-1) * dt**2
    normal = rows.T @ rows
    # NAVSIM's banded matrix: +I on the super-diagonal then -I over the first columns erases every +1 but the last.
    nb = n_disp - 2
    band = np.zeros((nb, nb + 1))
    band[:, 1:] = np.eye(nb)
    band[:, :-1] = -np.eye(nb)
    reg = np.concatenate([np.zeros((nb, 1)), band], axis=1)
    inv = np.linalg.pinv(normal + jerk_penalty * reg.T @ reg)
    return inv @ rows.T  # applied to the projected displacement vector


def fit_profiles(poses_xyh: np.ndarray, dt: float = SIM_DT_S, params: TrackerParams = DEFAULT_TRACKER
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Speed and curvature profiles (K, N-1) from reference poses (K, N, 3), as NAVSIM's batch LQR utils."""
    poses_xyh = np.asarray(poses_xyh, np.float64)
    cols = np.ascontiguousarray(poses_xyh.transpose(2, 1, 0))
    d = np.diff(poses_xyh, axis=1)
    h = poses_xyh[:, :-1, 2]
    speed, curv = _fit_profiles_cols(cols[0], cols[1], cols[2], dt, params,
                                     np.cos(h) * d[..., 0] + np.sin(h) * d[..., 1])
    return np.ascontiguousarray(speed.T), np.ascontiguousarray(curv.T)


def _fit_profiles_cols(rx: np.ndarray, ry: np.ndarray, rh: np.ndarray, dt: float, params: TrackerParams,
                       proj: np.ndarray | None = None, cos_sin: tuple[np.ndarray, np.ndarray] | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_profiles` on step-major (N, K) pose columns; returns (N-1, K) speed and curvature profiles.

    The speed fit is one GEMM of the (K, N-1) projected displacements with the constant operator. BLAS results
    depend on the operand layout for small batches, so the layout is the one the labeler always used: column-major
    (what the projection of :func:`resample_poses` output gave), whose rows do not depend on the batch size;
    ``proj`` overrides it with a precomputed (K, N-1) array (see :func:`simulate`).
    """
    dth = wrap_angle_fast(rh[1:] - rh[:-1])
    if proj is None:
        h = rh[:-1]
        cos_h = np.cos(h) if cos_sin is None else cos_sin[0][:-1]
        sin_h = np.sin(h) if cos_sin is None else cos_sin[1][:-1]
        proj = (cos_h * (rx[1:] - rx[:-1]) + sin_h * (ry[1:] - ry[:-1])).T  # (K, M) column-major
    m = proj.shape[1]
    x = proj @ _speed_fit_operator(m, float(dt), float(params.jerk_penalty)).T  # (K, M)
    xt = x.T  # v0, a_0 .. a_{M-2} per column
    speed = np.empty((m, x.shape[0]))
    speed[0] = xt[0] + 0.0
    speed[1:] = xt[:1] + np.cumsum(xt[1:] * dt, axis=0)
    curv = _fit_curvature_cols(dth, speed, dt, params.curvature_rate_penalty, params.initial_curvature_penalty)
    return speed, curv


def _fit_curvature_cols(dth: np.ndarray, speed: np.ndarray, dt: float, rate_pen: float, init_pen: float
                        ) -> np.ndarray:
    """:func:`_fit_curvature` on step-major (M, K) arrays: a batched Thomas sweep, one contiguous row per step."""
    m = dth.shape[0]
    mu = rate_pen / dt**2
    diag = (dt * speed) ** 2
    diag[0] += init_pen
    diag[:-1] += mu
    diag[1:] += mu
    off = -mu  # constant sub/super diagonal
    rhs = dt * speed * dth
    cp = np.empty_like(diag)
    dp = np.empty_like(diag)
    cp[0] = off / diag[0]
    dp[0] = rhs[0] / diag[0]
    for i in range(1, m):
        den = diag[i] - off * cp[i - 1]
        cp[i] = off / den
        dp[i] = (rhs[i] - off * dp[i - 1]) / den
    out = np.empty_like(diag)
    out[-1] = dp[-1]
    for i in range(m - 2, -1, -1):
        out[i] = dp[i] - cp[i] * out[i + 1]
    return out


def initial_state(ego_vx_vy_ax_ay: np.ndarray) -> np.ndarray:
    """t0 state (11,) at the origin: logged ego-frame velocity/acceleration, steer/yaw rate/yaw acc 0 (NAVSIM)."""
    s = np.zeros(len(StateCol))
    s[StateCol.VX:StateCol.AY + 1] = ego_vx_vy_ax_ay
    return s


@lru_cache(maxsize=4)
def _chain_constants(hzn: int) -> dict:
    """Index sums over the tracking horizon used by the closed-form chained lateral dynamics (see ``simulate``)."""
    j = np.arange(hzn, dtype=np.float64)
    ii, jj = np.meshgrid(j, j, indexing="ij")
    lower = ii < jj  # pairs i < j
    tail = np.array([j[i + 1:].sum() for i in range(hzn)])  # T_i = sum_{j > i} j
    return dict(
        s1=j.sum(), s2=(j * j).sum(),
        b0=np.array([(ii * lower).sum(), ((ii * ii + ii * jj) * lower).sum(), (ii * ii * jj * lower).sum()]),
        # weights on kappa_i for g1 (two terms) and g0 (three terms)
        w=np.stack([np.ones(hzn), j, (hzn - 1) - j, tail + j * ((hzn - 1) - j), j * tail], axis=1),
    )


def simulate(ref_xyh: np.ndarray, init: np.ndarray, ego: EgoSpec = PACIFICA, dt: float = SIM_DT_S,
             params: TrackerParams = DEFAULT_TRACKER) -> np.ndarray:
    """Track reference poses (K, 41, 3) from the t0 state ``init`` (11,); returns states (K, 41, len(StateCol)).

    Same control law and integration order as NAVSIM's ``PDMSimulator.simulate_proposals``. The lateral LQR chains
    ``horizon`` unitriangular step matrices built from linearisation speeds ``v + a_cmd*dt*j``; because those speeds
    are linear in j, the chained A, B and g have closed forms in index sums (``_chain_constants``) and fixed-weight
    window sums of the curvature profile, which replaces NAVSIM's per-step 3x3 matrix products.
    """
    ref_xyh = np.asarray(ref_xyh, np.float64)
    ref = np.ascontiguousarray(ref_xyh.transpose(2, 1, 0))  # (3, S, K)
    # The speed-fit projection exactly as computed from this array: its memory layout (which follows the input's)
    # picks the BLAS kernel, and small batches get layout-dependent rounding.
    d = np.diff(ref_xyh, axis=1)
    h = ref_xyh[:, :-1, 2]
    proj = np.cos(h) * d[..., 0] + np.sin(h) * d[..., 1]
    return np.ascontiguousarray(simulate_columns(ref, init, ego, dt, params, proj=proj).transpose(1, 2, 0))


SIM_BLOCK = 4096  # candidates stepped together: (K,) rows per step, few numpy calls per candidate


def simulate_columns(ref: np.ndarray, init: np.ndarray, ego: EgoSpec = PACIFICA, dt: float = SIM_DT_S,
                     params: TrackerParams = DEFAULT_TRACKER, block: int | None = None,
                     proj: np.ndarray | None = None,
                     fit_groups: list[tuple[int, int, np.ndarray | None]] | None = None) -> np.ndarray:
    """:func:`simulate` on step-major reference columns ``ref`` (3, S, K) (x, y, heading); returns the states as
    (len(StateCol), K, S) columns (``np.moveaxis(out, 0, -1)`` is the (K, S, 11) state array).

    The speed fit is the only step whose rounding can depend on the batch (a BLAS GEMM): its rows are fitted in
    ``fit_groups`` -- (start, stop, proj) row ranges, fitted on their own from the given projection array (its
    layout and row count decide the kernel, see :func:`simulate`) or, for None, in the column-major layout whose rows
    do not depend on the batch. Default: one group, with ``proj``. Everything else is per row, so the rows are then
    stepped together in blocks of ``block``.
    """
    kk = ref.shape[2]
    groups = fit_groups if fit_groups is not None else [(0, kk, proj)]
    setup = _setup(ref, dt, params, groups)
    out = np.empty((len(StateCol), kk, ref.shape[1]))
    for b0, b1 in _blocks(kk, SIM_BLOCK if block is None else block):
        st = _step_loop(ref[:, :, b0:b1], tuple(x[..., b0:b1] for x in setup), init, ego, dt, params)
        for c0, c1 in _blocks(b1 - b0, SETUP_BLOCK, 1):  # transpose in cache-sized pieces
            out[:, b0 + c0:b0 + c1] = st[:, :, c0:c1].transpose(0, 2, 1)
    return out


def _blocks(kk: int, block: int, min_rows: int = 64) -> list[tuple[int, int]]:
    """[start, stop) blocks of at most ``block`` rows; a last block shorter than ``min_rows`` joins the previous."""
    starts = list(range(0, kk, max(block, 1)))
    if len(starts) > 1 and kk - starts[-1] < min_rows:
        starts.pop()
    bounds = starts + [kk]
    return list(zip(bounds[:-1], bounds[1:]))


SETUP_BLOCK = 512  # candidates per profile-fit pass: its (S, B) temporaries stay small (no page-faulting churn)


def _setup(ref: np.ndarray, dt: float, params: TrackerParams, groups: list[tuple[int, int, np.ndarray | None]]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-step inputs of the step loop for all rows: curvature window sums (n-1, 5, K), reference speeds (n-1, K)
    and the reference headings' sin/cos (n, K), fitted group by group (see :func:`simulate_columns`)."""
    _, n, kk = ref.shape
    rx, ry, rh = ref[0], ref[1], ref[2]
    hzn = params.horizon
    cst = _chain_constants(hzn)
    ksum = np.empty((n - 1, 5, kk))
    v_ref_all = np.empty((n - 1, kk))
    sr_all, cr_all = np.empty((n, kk)), np.empty((n, kk))
    units = [(g0 + s0, g0 + s1, proj) if proj is not None else (g0 + s0, g0 + s1, None)
             for g0, g1, proj in groups for s0, s1 in _blocks(g1 - g0, g1 - g0 if proj is not None else SETUP_BLOCK)]
    for s0, s1, proj in units:
        np.sin(rh[:, s0:s1], out=sr_all[:, s0:s1])
        np.cos(rh[:, s0:s1], out=cr_all[:, s0:s1])
        speed_prof, curv_prof = _fit_profiles_cols(rx[:, s0:s1], ry[:, s0:s1], rh[:, s0:s1], dt, params, proj,
                                                   (cr_all[:, s0:s1], sr_all[:, s0:s1]))  # (n-1, b)
        n_prof = speed_prof.shape[0]
        # Curvature windows: step k uses profile[k : k + hzn], padded with the last value (NAVSIM). The window sums
        # are numpy's matmul over a sliding-window view of the (b, n-1+hzn+1) row-major padded profile, as always.
        curv_rows = curv_prof.T
        kap_pad = np.concatenate([curv_rows, np.repeat(curv_rows[:, -1:], hzn + 1, axis=1)], axis=1)
        win = np.lib.stride_tricks.sliding_window_view(kap_pad, hzn, axis=1)[:, : n - 1]  # (b, n-1, hzn)
        ksum[:, :, s0:s1] = (win @ cst["w"]).transpose(1, 2, 0)  # (n-1, 5, b)
        v_ref_all[:, s0:s1] = speed_prof[np.minimum(np.arange(n - 1) + hzn, n_prof - 1)]
    return ksum, v_ref_all, sr_all, cr_all


def _step_loop(ref: np.ndarray, setup: tuple[np.ndarray, ...], init: np.ndarray, ego: EgoSpec, dt: float,
               params: TrackerParams) -> np.ndarray:
    """The tracker + bicycle steps for a block of rows; returns (len(StateCol), S, B) step-major states."""
    _, n, kk = ref.shape
    rx, ry, rh = ref[0], ref[1], ref[2]
    ksum, v_ref_all, sr_all, cr_all = setup
    hzn = params.horizon
    wb = ego.wheel_base_m
    cst = _chain_constants(hzn)
    out = np.zeros((n, len(StateCol), kk))  # step-major: one contiguous (11, B) slab per step
    out[0] = init[:, None]
    q0, q1, q2 = params.q_lat
    long_gain = -1.0 / (hzn * dt * params.q_long * hzn * dt + params.r_long) * (hzn * dt) * params.q_long
    s1, s2 = cst["s1"], cst["s2"]
    ba, bb, bc = cst["b0"]
    b2 = hzn * dt
    c_acc = dt / (dt + params.accel_tau_s)
    c_steer = dt / (dt + params.steer_tau_s)
    b2q2, den2 = b2 * q2, b2 * q2 * b2
    consts = tuple(float(c) for c in (
        hzn, dt, wb, q0, q1, long_gain, s1, s2, ba, bb, bc, c_acc, c_steer, dt * dt, -dt, -dt * dt, dt * dt / wb,
        dt**3 / wb, b2q2, den2, params.stopping_speed_mps, params.max_steer_rad, -params.stopping_gain,
        params.r_lat))
    ref_slow = v_ref_all <= params.stopping_speed_mps
    tan_dl = np.tan(out[0, StateCol.STEER])
    for k in range(n - 1):
        tracker_step(k, rx, ry, rh, sr_all, cr_all, v_ref_all, ref_slow, ksum, out[k], out[k + 1], tan_dl, consts)
        tan_dl = np.tan(out[k + 1, StateCol.STEER])  # numpy's tan (its SIMD rounding), not libm's
        yaw_rates(out[k], out[k + 1], tan_dl, wb, dt)
    return out.transpose(1, 0, 2)
