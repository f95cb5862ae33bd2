"""SE(2) helpers, array in / array out (metres and radians).

Poses are ``(..., 3)`` arrays ``x, y, yaw``. ``to_local_*(v, origin)`` expresses world values in the frame whose pose
in the world is ``origin`` (i.e. applies ``local_from_world``).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(yaw_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(yaw_rad) + np.pi) % (2.0 * np.pi) - np.pi


def to_local_xy(xy: np.ndarray, origin_xyyaw: np.ndarray) -> np.ndarray:
    """World points ``(..., 2)`` in the frame whose pose in the world is ``origin_xyyaw`` (3,)."""
    c, s = np.cos(origin_xyyaw[2]), np.sin(origin_xyyaw[2])
    d = np.asarray(xy, np.float64) - origin_xyyaw[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_local_poses(poses: np.ndarray, origin_xyyaw: np.ndarray) -> np.ndarray:
    """World poses ``(..., 3)`` → poses in the local frame of ``origin_xyyaw``."""
    out = np.empty_like(np.asarray(poses, np.float64))
    out[..., :2] = to_local_xy(poses[..., :2], origin_xyyaw)
    out[..., 2] = wrap_angle(poses[..., 2] - origin_xyyaw[2])
    return out


def rotate_vectors(v: np.ndarray, yaw_rad: float | np.ndarray) -> np.ndarray:
    """Rotate vectors ``(..., 2)`` by ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)
