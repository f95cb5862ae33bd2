"""LQR tracker + kinematic bicycle, profile fit and Savitzky-Golay operators."""

import numpy as np
import pytest

from pipeline.pdm.metrics import savgol_operator
from pipeline.pdm.simulate import (
    DEFAULT_TRACKER,
    SIM_DT_S,
    StateCol,
    fit_profiles,
    initial_state,
    resample_poses,
    simulate,
)

TIMES = np.arange(41) * 0.1


def _sim(poses_40x3, v0, a0=0.0):
    poses = np.concatenate([np.zeros((1, 3)), poses_40x3])[None]
    ref = resample_poses(poses, np.concatenate([[0.0], np.arange(1, 41) * 0.1]), TIMES)
    return simulate(ref, initial_state(np.array([v0, 0.0, a0, 0.0])))[0]


def test_straight_constant_speed_tracked_within_cm():
    t = np.arange(1, 41) * 0.1
    v = 10.0
    poses = np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1)
    st = _sim(poses, v)
    np.testing.assert_allclose(st[1:, StateCol.X], v * t, atol=0.03)
    np.testing.assert_allclose(st[:, StateCol.Y], 0.0, atol=1e-12)
    np.testing.assert_allclose(st[:, StateCol.VX], v, atol=0.02)


def _arc(v, kappa):
    s = v * np.arange(1, 41) * 0.1
    return np.stack([np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa, kappa * s], -1)


def test_constant_curvature_tracked_within_cm():
    """Started in steady state (steer = atan(L kappa)), a constant-curvature arc is tracked within a few cm."""
    v, kappa = 5.0, 0.01
    poses = _arc(v, kappa)
    init = initial_state(np.array([v, 0.0, 0.0, 0.0]))
    init[StateCol.STEER] = np.arctan(3.089 * kappa)
    init[StateCol.YAW_RATE] = v * kappa
    ref = np.concatenate([np.zeros((1, 3)), poses])[None]
    st = simulate(ref, init)[0]
    err = np.hypot(st[1:, StateCol.X] - poses[:, 0], st[1:, StateCol.Y] - poses[:, 1])
    assert err.max() < 0.04, err.max()
    assert abs(st[-1, StateCol.YAW] - poses[-1, 2]) < 0.01
    assert abs(st[-1, StateCol.STEER] - np.arctan(3.089 * kappa)) < 2e-3


def test_navsim_zero_steer_start_drifts_outward():
    """NAVSIM starts with steer 0 and integrates with explicit Euler: in a curve the ego drifts outward (errata)."""
    v, kappa = 8.0, 0.02
    poses = _arc(v, kappa)
    st = _sim(poses, v)
    r_sim = np.hypot(st[1:, StateCol.X], st[1:, StateCol.Y] - 1 / kappa)
    assert np.all(r_sim[2:20] > 1 / kappa)  # outside the circle during the steer ramp-up
    assert 0.1 < (r_sim - 1 / kappa).max() < 0.7
    assert abs(r_sim[-1] - 1 / kappa) < 0.3  # the LQR pulls it back
    # The yaw-acceleration spike of the steer ramp-up is in the first steps.
    assert np.argmax(np.abs(st[:, StateCol.YAW_ACC])) < 5


def test_profile_fit_equals_navsim_normal_equations():
    """Our constant-operator speed fit and tridiagonal curvature fit solve NAVSIM's pinv problems exactly."""
    rng = np.random.default_rng(0)
    k, n, dt = 5, 41, SIM_DT_S
    yaw = np.cumsum(rng.normal(0, 0.02, (k, n)), axis=1)
    step = 0.5 + rng.random((k, n))
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], -1), axis=1)
    poses = np.concatenate([xy, yaw[..., None]], -1)
    speed, curv = fit_profiles(poses)
    m = n - 1
    d = np.diff(poses, axis=1)
    for b in range(k):
        # NAVSIM's speed design (interleaved x/y rows) and banded regulariser, solved with pinv.
        a_mat = np.zeros((2 * m, m))
        for i in range(m):
            h = np.array([np.cos(poses[b, i, 2]), np.sin(poses[b, i, 2])])
            a_mat[2 * i:2 * i + 2, 0] = h * dt
            a_mat[2 * i:2 * i + 2, 1:i + 1] = h[:, None] * dt**2
        band = np.zeros((m - 2, m - 1))
        band[:, 1:] = np.eye(m - 2)
        band[:, :-1] = -np.eye(m - 2)
        r = np.concatenate([np.zeros((m - 2, 1)), band], 1)
        x = np.linalg.pinv(a_mat.T @ a_mat + DEFAULT_TRACKER.jerk_penalty * r.T @ r) @ a_mat.T @ d[b, :, :2].ravel()
        v_ref = x[0] + np.concatenate([[0], np.cumsum(x[1:] * dt)])
        np.testing.assert_allclose(speed[b], v_ref, atol=1e-8)
        dth = (d[b, :, 2] + np.pi) % (2 * np.pi) - np.pi
        c_mat = np.tri(m)
        c_mat[:, 0] = v_ref * dt
        c_mat[1:, 1:] *= (v_ref[1:] * dt**2)[:, None]
        q = 1e-2 * np.eye(m)
        q[0, 0] = 1e-10
        y = np.linalg.pinv(c_mat.T @ c_mat + q) @ c_mat.T @ dth
        k_ref = y[0] + np.concatenate([[0], np.cumsum(y[1:] * dt)])
        np.testing.assert_allclose(curv[b], k_ref, atol=1e-8)


def test_hard_brake_goes_negative_without_clamp():
    t = np.arange(1, 41) * 0.1
    poses = np.stack([5.0 * t - 0.5 * 8.0 * t**2, np.zeros_like(t), np.zeros_like(t)], -1)  # reverses after 0.6 s
    st = _sim(poses, 5.0)
    assert st[:, StateCol.VX].min() < 0.0  # NAVSIM does not clamp the bicycle speed at 0


def test_resample_holds_last_pose_and_unwraps():
    poses = np.array([[[0, 0, 3.1], [1, 0, -3.1], [2, 0, -3.0]]], float)
    out = resample_poses(poses, np.array([0.0, 0.5, 1.0]), np.array([0.0, 0.25, 1.0, 2.0]))
    assert out[0, 1, 2] == pytest.approx(3.1 + (2 * np.pi - 6.2) / 2)
    np.testing.assert_allclose(out[0, 3], out[0, 2])


@pytest.mark.parametrize("window,order,deriv", [(8, 2, 0), (41, 2, 0), (41, 2, 1), (5, 2, 1), (5, 3, 2), (15, 2, 1)])
def test_savgol_operator_matches_scipy(window, order, deriv):
    scipy_signal = pytest.importorskip("scipy.signal")
    rng = np.random.default_rng(1)
    y = rng.normal(size=(3, 41))
    try:
        ref = scipy_signal.savgol_filter(y, window, order, deriv=deriv, delta=0.1, axis=-1)
    except ValueError as e:  # a future scipy may refuse even windows again (scipy PR #25070)
        pytest.skip(f"scipy refuses this window: {e}")
    got = y @ savgol_operator(41, window, order, deriv, 0.1).T
    np.testing.assert_allclose(got, ref, atol=1e-9)
