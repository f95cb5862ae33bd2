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
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import numpy as np

from dawam_core.se2 import wrap_angle
from pipeline.types import PACIFICA, EgoSpec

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


def resample_poses(poses_xyh: np.ndarray, times_s: np.ndarray, out_times_s: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses (K, T, 3) given at ``times_s`` (T,) to ``out_times_s`` (S,), headings unwrapped.

    Query times are clipped to ``[times_s[0], times_s[-1]]`` (a short trajectory holds its last pose), as nuPlan's
    ``InterpolatedTrajectory`` sampled by NAVSIM's ``get_trajectory_as_array``.
    """
    t = np.clip(out_times_s, times_s[0], times_s[-1])
    idx = np.clip(np.searchsorted(times_s, t, side="right") - 1, 0, len(times_s) - 2)
    w = (t - times_s[idx]) / (times_s[idx + 1] - times_s[idx])
    p = poses_xyh.copy()
    p[..., 2] = np.unwrap(p[..., 2], axis=-1)
    a, b = p[:, idx], p[:, idx + 1]
    return a + (b - a) * w[None, :, None]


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
    d = np.diff(poses_xyh, axis=1)
    dth = wrap_angle(d[..., 2])
    h = poses_xyh[:, :-1, 2]
    proj = np.cos(h) * d[..., 0] + np.sin(h) * d[..., 1]  # (K, M): displacement along the step's start heading
    m = proj.shape[1]
    x = proj @ _speed_fit_operator(m, float(dt), float(params.jerk_penalty)).T  # (K, M): v0, a_0..a_{M-2}
    speed = x[:, :1] + np.concatenate([np.zeros((x.shape[0], 1)), np.cumsum(x[:, 1:] * dt, axis=1)], axis=1)
    curv = _fit_curvature(dth, speed, dt, params.curvature_rate_penalty, params.initial_curvature_penalty)
    return speed, curv


def _fit_curvature(dth: np.ndarray, speed: np.ndarray, dt: float, rate_pen: float, init_pen: float) -> np.ndarray:
    """Minimise sum (dth_i - dt v_i k_i)^2 + init_pen k_0^2 + rate_pen sum ((k_{i+1}-k_i)/dt)^2 (tridiagonal in k)."""
    k, m = dth.shape
    mu = rate_pen / dt**2
    diag = (dt * speed) ** 2
    diag[:, 0] += init_pen
    diag[:, :-1] += mu
    diag[:, 1:] += mu
    off = -mu  # constant sub/super diagonal
    rhs = dt * speed * dth
    # Thomas algorithm, vectorised over candidates.
    cp = np.empty((k, m))
    dp = np.empty((k, m))
    cp[:, 0] = off / diag[:, 0]
    dp[:, 0] = rhs[:, 0] / diag[:, 0]
    for i in range(1, m):
        den = diag[:, i] - off * cp[:, i - 1]
        cp[:, i] = off / den
        dp[:, i] = (rhs[:, i] - off * dp[:, i - 1]) / den
    out = np.empty((k, m))
    out[:, -1] = dp[:, -1]
    for i in range(m - 2, -1, -1):
        out[:, i] = dp[:, i] - cp[:, i] * out[:, i + 1]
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
    kk, n, _ = ref_xyh.shape
    speed_prof, curv_prof = fit_profiles(ref_xyh, dt, params)
    n_prof = speed_prof.shape[1]
    hzn = params.horizon
    wb = ego.wheel_base_m
    cst = _chain_constants(hzn)
    # Curvature windows: step k uses profile[k : k + hzn], padded with the last value (NAVSIM).
    kap_pad = np.concatenate([curv_prof, np.repeat(curv_prof[:, -1:], hzn + 1, axis=1)], axis=1)
    win = np.lib.stride_tricks.sliding_window_view(kap_pad, hzn, axis=1)[:, : n - 1]  # (K, n-1, hzn)
    ksum = win @ cst["w"]  # (K, n-1, 5)
    ref_idx = np.minimum(np.arange(n - 1) + hzn, n_prof - 1)
    v_ref_all = speed_prof[:, ref_idx]
    sr_all, cr_all = np.sin(ref_xyh[..., 2]), np.cos(ref_xyh[..., 2])
    out = np.zeros((kk, n, len(StateCol)))
    out[:, 0] = init
    x = np.zeros(kk) + init[StateCol.X]
    y = np.zeros(kk) + init[StateCol.Y]
    th = np.zeros(kk) + init[StateCol.YAW]
    v = np.zeros(kk) + init[StateCol.VX]
    a = np.zeros(kk) + init[StateCol.AX]
    dl = np.zeros(kk) + init[StateCol.STEER]
    om = np.zeros(kk) + init[StateCol.YAW_RATE]
    q0, q1, q2 = params.q_lat
    long_gain = -1.0 / (hzn * dt * params.q_long * hzn * dt + params.r_long) * (hzn * dt) * params.q_long
    s1, s2 = cst["s1"], cst["s2"]
    ba, bb, bc = cst["b0"]
    b2 = hzn * dt
    cos_th = np.cos(th)
    sin_th = np.sin(th)
    tan_dl = np.tan(dl)
    for k in range(n - 1):
        v_ref = v_ref_all[:, k]
        stop = (v_ref <= params.stopping_speed_mps) & (v <= params.stopping_speed_mps)
        a_cmd = np.where(stop, -params.stopping_gain * (v - v_ref), long_gain * (v - v_ref))
        # Lateral LQR: error state at the reference pose of the *current* index.
        dx, dy = x - ref_xyh[:, k, 0], y - ref_xyh[:, k, 1]
        e_lat = -dx * sr_all[:, k] + dy * cr_all[:, k]
        e_head = wrap_angle(th - ref_xyh[:, k, 2])
        al = a_cmd * dt  # linearisation speeds v_j = v + al * j
        p_ = dt * (hzn * v + al * s1)  # sum_j v_j dt
        sq = dt * dt * (hzn * v * v + 2 * v * al * s1 + al * al * s2)  # sum_j (v_j dt)^2
        q_ = p_ / wb
        r_ = (p_ * p_ - sq) / (2 * wb)
        b1 = dt * dt / wb * (v * s1 + al * s2)
        b0 = dt**3 / wb * (v * v * ba + v * al * bb + al * al * bc)
        ks = ksum[:, k]
        g1 = -dt * (v * ks[:, 0] + al * ks[:, 1])
        g0 = -dt * dt * (v * v * ks[:, 2] + v * al * ks[:, 3] + al * al * ks[:, 4])
        z0 = e_lat + p_ * e_head + r_ * dl + g0
        z1 = e_head + q_ * dl + g1
        z1 = wrap_angle(z1)  # NAVSIM wraps with arctan2(sin, cos): same value up to rounding
        # z2 = steer angle, already within +-pi/3: its wrap is the identity.
        steer_rate_cmd = -(b0 * q0 * z0 + b1 * q1 * z1 + b2 * q2 * dl) / (b0 * q0 * b0 + b1 * q1 * b1 + b2 * q2 * b2
                                                                        + params.r_lat)
        steer_rate_cmd = np.where(stop, 0.0, steer_rate_cmd)
        # Kinematic bicycle with first-order command lag; integration uses the old speed, heading and steer.
        a_new = dt / (dt + params.accel_tau_s) * (a_cmd - a) + a
        d_target = dt * steer_rate_cmd + dl
        d_filt = dt / (dt + params.steer_tau_s) * (d_target - dl) + dl
        d_rate = (d_filt - dl) / dt
        x_new = x + v * cos_th * dt
        y_new = y + v * sin_th * dt
        th_new = wrap_angle(th + v * tan_dl / wb * dt)
        v_new = v + a_new * dt
        dl_new = np.clip(dl + d_rate * dt, -params.max_steer_rad, params.max_steer_rad)
        tan_dl = np.tan(dl_new)
        om_new = v_new * tan_dl / wb
        st = out[:, k + 1]
        st[:, StateCol.X] = x_new
        st[:, StateCol.Y] = y_new
        st[:, StateCol.YAW] = th_new
        st[:, StateCol.VX] = v_new
        st[:, StateCol.AX] = a_new
        st[:, StateCol.STEER] = dl_new
        st[:, StateCol.STEER_RATE] = d_rate
        st[:, StateCol.YAW_RATE] = om_new
        st[:, StateCol.YAW_ACC] = (om_new - om) / dt
        x, y, th, v, a, dl, om = x_new, y_new, th_new, v_new, a_new, dl_new, om_new
        cos_th, sin_th = np.cos(th), np.sin(th)
    return out
