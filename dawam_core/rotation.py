"""Quaternions and rotation matrices through SciPy's ``Rotation``; yaw-only quaternions in closed form.

Layout v1 stores headings as yaw-only quaternions ``(0, 0, sin(yaw/2), cos(yaw/2))`` and reads them back as
``2·atan2(z, w)``: that inverts the encoding to ~1 ulp over (-2π, 2π], so unwrapped headings survive a round trip.
SciPy's ``as_euler`` would wrap them into (-π, π], so only general (roll/pitch-carrying) quaternions go through it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def yaw_to_quat_xyzw(yaw_rad: np.ndarray) -> np.ndarray:
    """(...,) yaw about z → (..., 4) unit quaternions ``x, y, z, w``."""
    half = 0.5 * np.asarray(yaw_rad, np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quat_xyzw_to_yaw(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions ``x, y, z, w`` → (...,) yaw about z (rad).

    Yaw-only quaternions (x = y = 0) invert :func:`yaw_to_quat_xyzw`; general ones give the ZYX (intrinsic) yaw in
    (-π, π], dropping roll and pitch.
    """
    q = np.asarray(q_xyzw, np.float64)
    yaw_only = 2.0 * np.arctan2(q[..., 2], q[..., 3])
    general = (q[..., 0] != 0.0) | (q[..., 1] != 0.0)
    if not general.any():
        return yaw_only
    flat = q.reshape(-1, 4)[general.reshape(-1)]
    out = yaw_only.copy()
    out[general] = Rotation.from_quat(flat).as_euler("ZYX")[:, 0]
    return out


def rotmat_to_quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix → (4,) unit quaternion ``x, y, z, w``."""
    return Rotation.from_matrix(np.asarray(rotation, np.float64)).as_quat()


def quat_xyzw_to_rotmat(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions ``x, y, z, w`` (any norm > 0) → (..., 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quat_wxyz_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) scalar-first quaternions ``w, x, y, z`` (Argoverse 2's order) → (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, np.float64)
    return quat_xyzw_to_rotmat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))
