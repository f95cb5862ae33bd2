"""Pure trajectory transformations for bank augmentation and synthetic mining candidates, plus 2 Hz <-> 10 Hz.

Every function takes poses ``(..., T, 3)`` (columns ``TrajCol``: x, y in m, yaw in rad) in the **t0 rear-axle
frame**, on a uniform time grid ``t_i = (i + 1) * dt_s`` for ``i = 0 .. T-1``; the t0 pose ``(0, 0, 0)`` is implied and
not stored. None of them needs ``dt_s``: the transformations depend only on the fraction ``u_i = (i + 1) / T`` of the
horizon, so the same parameter gives the same positions on the 2 Hz (T = 8) and the 10 Hz (T = 40) grid at the
common times. Perturb the 10 Hz poses and derive the 2 Hz ones with :func:`resample_10hz_to_2hz`.

Parameters broadcast against the batch shape ``poses.shape[:-2]`` (numpy rules): ``perturb_lateral(p[:, None],
offsets[None, :])`` gives every (trajectory, offset) pair as ``(N, M, T, 3)``. Output yaws are wrapped to [-pi, pi).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bank.schema import MIRRORED_COMMAND, PARENT_FIELD, POSES_2HZ, POSES_10HZ, STRIDE_10HZ_TO_2HZ, SourceKind, TrajCol
from dawam_core.se2 import wrap_angle

_MIN_STEP_M = 1e-3  # below this much progress per step a trajectory counts as standing still (no heading change)



def _check(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    p = np.asarray(poses)
    if p.ndim < 2 or p.shape[-1] != 3 or p.shape[-2] < 1:
        raise ValueError(f"{name}: expected shape (..., T, 3), got {p.shape}")
    return p


def _broadcast(poses: np.ndarray, param: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    p = _check(poses)
    v = np.asarray(param, dtype=np.float64)
    try:
        batch = np.broadcast_shapes(p.shape[:-2], v.shape)
    except ValueError as e:
        raise ValueError(f"{name} of shape {v.shape} does not broadcast with poses batch shape {p.shape[:-2]}") from e
    return np.broadcast_to(p, batch + p.shape[-2:]), np.broadcast_to(v, batch)


def _with_origin(poses: np.ndarray) -> np.ndarray:
    """(..., T, 3) -> (..., T + 1, 3) with the implied t0 pose (0, 0, 0) in front, float64."""
    origin = np.zeros(poses.shape[:-2] + (1, 3))
    return np.concatenate([origin, poses.astype(np.float64)], axis=-2)


def _unwrapped_yaw(full: np.ndarray) -> np.ndarray:
    return np.unwrap(full[..., TrajCol.YAW], axis=-1)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    return u * u * (3.0 - 2.0 * u)


def mirror(poses: np.ndarray) -> np.ndarray:
    """Mirror trajectories about the ego x axis: ``(x, y, yaw) -> (x, -y, -yaw)``. A left turn becomes a right turn."""
    p = _check(poses)
    out = np.array(p, copy=True)
    out[..., TrajCol.Y] = -p[..., TrajCol.Y]
    out[..., TrajCol.YAW] = wrap_angle(-p[..., TrajCol.YAW])
    return out.astype(p.dtype, copy=False)


def perturb_lateral(poses: np.ndarray, offsets_m: Any) -> np.ndarray:
    """Shift trajectories sideways along their own left normal, ramping the shift in smoothly.

    Pose i moves by ``d_i = offset * s(u_i)`` along ``(-sin yaw_i, cos yaw_i)`` with the smoothstep
    ``s(u) = 3u^2 - 2u^3`` and ``u_i = (i + 1) / T``: zero shift and zero lateral velocity at t0, the full offset
    (and the original heading) at the horizon, like a lane change completed at 4 s. The heading changes by
    ``atan2(dd, ds)``, with ``dd``/``ds`` the central-difference lateral/forward steps along the path (t0 included);
    where the trajectory stands still (``ds`` below 1 mm per step) the heading is kept.

    Args:
        poses: (..., T, 3).
        offsets_m: final lateral offsets in m (+ = left), broadcast against ``poses.shape[:-2]``.

    Returns:
        (broadcast batch, T, 3), dtype of ``poses``.
    """
    p, off = _broadcast(poses, offsets_m, "offsets_m")
    t = p.shape[-2]
    full = _with_origin(p)  # (..., T+1, 3)
    u = np.arange(t + 1, dtype=np.float64) / t
    d = off[..., None] * _smoothstep(u)  # (..., T+1), d[0] = 0
    step = np.diff(full[..., :2], axis=-2)
    s = np.concatenate([np.zeros(p.shape[:-2] + (1,)), np.cumsum(np.hypot(step[..., 0], step[..., 1]), axis=-1)],
                       axis=-1)
    dd = np.gradient(d, axis=-1)
    ds = np.gradient(s, axis=-1)
    dyaw = np.where(ds > _MIN_STEP_M, np.arctan2(dd, np.maximum(ds, _MIN_STEP_M)), 0.0)[..., 1:]
    yaw = full[..., 1:, TrajCol.YAW]
    out = np.empty(p.shape, dtype=np.float64)
    out[..., TrajCol.X] = full[..., 1:, TrajCol.X] - d[..., 1:] * np.sin(yaw)
    out[..., TrajCol.Y] = full[..., 1:, TrajCol.Y] + d[..., 1:] * np.cos(yaw)
    out[..., TrajCol.YAW] = wrap_angle(yaw + dyaw)
    return out.astype(p.dtype, copy=False)


def perturb_longitudinal(poses: np.ndarray, scales: Any) -> np.ndarray:
    """Re-time trajectories along their own path: the progress at every time is multiplied by ``scale``.

    The path is the polyline t0 -> pose 0 -> ... -> pose T-1. Pose i moves to arc length ``scale * s_i`` on it
    (positions and unwrapped yaw linearly interpolated between vertices); beyond the path end it continues straight
    along the final heading. ``scale = 1`` returns the input, ``< 1`` is slower (``0`` stands still at t0),
    ``> 1`` faster. Speeds, including the implied initial speed, scale by the same factor.

    Args:
        poses: (..., T, 3).
        scales: progress scales >= 0, broadcast against ``poses.shape[:-2]``.

    Returns:
        (broadcast batch, T, 3), dtype of ``poses``.
    """
    p, sc = _broadcast(poses, scales, "scales")
    if np.any(sc < 0):
        raise ValueError("scales must be >= 0")
    t = p.shape[-2]
    full = _with_origin(p)
    xy = full[..., :2]
    yaw = _unwrapped_yaw(full)
    seg = np.hypot(*np.moveaxis(np.diff(xy, axis=-2), -1, 0))  # (..., T)
    s = np.concatenate([np.zeros(p.shape[:-2] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)  # (..., T+1)
    target = sc[..., None] * s[..., 1:]  # (..., T)
    # j = number of vertices 1..T strictly before the target: the target lies on segment (j, j+1], past the end
    # if j == T.
    j = (s[..., None, 1:] < target[..., :, None]).sum(axis=-1)  # (..., T)
    jc = np.minimum(j, t - 1)
    s0 = np.take_along_axis(s, jc, axis=-1)
    s1 = np.take_along_axis(s, jc + 1, axis=-1)
    w = np.clip(np.divide(target - s0, s1 - s0, out=np.zeros_like(target), where=(s1 - s0) > 0), 0.0, 1.0)
    p0 = np.take_along_axis(xy, jc[..., None], axis=-2)
    p1 = np.take_along_axis(xy, jc[..., None] + 1, axis=-2)
    y0 = np.take_along_axis(yaw, jc, axis=-1)
    y1 = np.take_along_axis(yaw, jc + 1, axis=-1)
    pos = p0 + w[..., None] * (p1 - p0)
    hd = y0 + w * (y1 - y0)
    past = j >= t
    extra = np.where(past, target - s[..., -1:], 0.0)  # distance beyond the path end
    end_yaw = yaw[..., -1:]
    end_xy = xy[..., -1:, :]
    out = np.empty(p.shape, dtype=np.float64)
    out[..., TrajCol.X] = np.where(past, end_xy[..., 0] + extra * np.cos(end_yaw), pos[..., 0])
    out[..., TrajCol.Y] = np.where(past, end_xy[..., 1] + extra * np.sin(end_yaw), pos[..., 1])
    out[..., TrajCol.YAW] = wrap_angle(np.where(past, end_yaw, hd))
    return out.astype(p.dtype, copy=False)


def perturb_heading(poses: np.ndarray, yaw_offsets_rad: Any) -> np.ndarray:
    """Rotate trajectories rigidly about the t0 pose by ``yaw_offset`` (+ = counter-clockwise, i.e. to the left).

    Models leaving t0 with a different heading: every position is rotated and every yaw offset by the same angle.
    """
    p, th = _broadcast(poses, yaw_offsets_rad, "yaw_offsets_rad")
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    x, y = p[..., TrajCol.X].astype(np.float64), p[..., TrajCol.Y].astype(np.float64)
    out = np.empty(p.shape, dtype=np.float64)
    out[..., TrajCol.X] = c * x - s * y
    out[..., TrajCol.Y] = s * x + c * y
    out[..., TrajCol.YAW] = wrap_angle(p[..., TrajCol.YAW] + th[..., None])
    return out.astype(p.dtype, copy=False)


def constant_curvature_trajectories(kappa_1pm: np.ndarray, accel_mps2: np.ndarray, v0_mps: float) -> np.ndarray:
    """(K, 40, 3) rear-axle poses at 0.1 .. 4.0 s of K constant-curvature / constant-acceleration motions from t0
    (speed clamped at 0), integrated at the midpoint heading of each 0.1 s step: a synthetic candidate set."""
    kappa = np.asarray(kappa_1pm, np.float64)[:, None]
    t = np.arange(1, POSES_10HZ + 1) * 0.1
    v = np.maximum(v0_mps + np.asarray(accel_mps2, np.float64)[:, None] * t, 0.0)
    th = kappa * np.cumsum(v * 0.1, axis=1)
    x = np.cumsum(v * 0.1 * np.cos(th - kappa * v * 0.05), axis=1)
    y = np.cumsum(v * 0.1 * np.sin(th - kappa * v * 0.05), axis=1)
    return np.stack([x, y, th], -1)


def resample_10hz_to_2hz(poses_10hz: np.ndarray) -> np.ndarray:
    """(..., 40, 3) at 0.1 .. 4.0 s -> (..., 8, 3) at 0.5 .. 4.0 s (rows 4, 9, ..., 39; exact, no interpolation)."""
    p = _check(poses_10hz, "poses_10hz")
    if p.shape[-2] != POSES_10HZ:
        raise ValueError(f"poses_10hz: expected {POSES_10HZ} poses, got shape {p.shape}")
    return np.ascontiguousarray(p[..., STRIDE_10HZ_TO_2HZ - 1::STRIDE_10HZ_TO_2HZ, :])


def interpolate_2hz_to_10hz(poses: np.ndarray) -> np.ndarray:
    """(..., 8, 3) at 0.5 .. 4.0 s -> (..., 40, 3) at 0.1 .. 4.0 s by linear interpolation.

    The t0 pose (0, 0, 0) is prepended before interpolating (so 0.1 .. 0.4 s lie between t0 and the first pose);
    yaw is unwrapped first. The 2 Hz poses come back unchanged at rows 4, 9, ..., 39. Linear interpolation cuts
    corners slightly on curves; the bank keeps logged 10 Hz poses for experts and uses this only where none exist.
    """
    p = _check(poses)
    if p.shape[-2] != POSES_2HZ:
        raise ValueError(f"poses: expected {POSES_2HZ} poses, got shape {p.shape}")
    full = _with_origin(p)
    full[..., TrajCol.YAW] = _unwrapped_yaw(full)
    k = STRIDE_10HZ_TO_2HZ
    frac = (np.arange(1, POSES_10HZ + 1) % k) / k  # fraction inside each 0.5 s interval; 0 at the 2 Hz poses
    lo = (np.arange(1, POSES_10HZ + 1) - 1) // k  # vertex before (index into full)
    hi = lo + 1
    frac = np.where(frac == 0, 1.0, frac)  # exact 2 Hz times take the upper vertex
    a, b = full[..., lo, :], full[..., hi, :]
    out = a + frac[:, None] * (b - a)
    out[..., TrajCol.YAW] = wrap_angle(out[..., TrajCol.YAW])
    return out.astype(p.dtype, copy=False)


def augment_experts(poses_10hz: np.ndarray, meta: Mapping[str, np.ndarray], *, mirrored: bool = False,
                    lateral_offsets_m: Sequence[float] = (), longitudinal_scales: Sequence[float] = (),
                    heading_offsets_rad: Sequence[float] = ()) -> tuple[np.ndarray, np.ndarray,
                                                                         dict[str, np.ndarray]]:
    """Append augmented copies of expert entries, each marked in the metadata.

    Rows come in blocks: the N inputs, then (if ``mirrored``) N mirrored copies, then N per lateral offset, per
    longitudinal scale and per heading offset, in the order given. For the copies, ``kind`` is the
    ``SourceKind``, ``param`` the offset/scale (0 for mirrored), ``command`` swaps LEFT/RIGHT when mirrored,
    ``speed_mps`` is multiplied by the scale for longitudinal copies (it stays the entry's implied initial speed), and
    ``parent`` (added if absent: ``arange(N)`` for the inputs) is the input row the copy came from.

    Args:
        poses_10hz: (N, 40, 3) expert poses at 0.1 .. 4.0 s.
        meta: (N,) arrays with at least ``bank.schema.META_FIELDS``.

    Returns:
        ``(poses_2hz (M, 8, 3), poses_10hz (M, 40, 3), meta (M,) arrays)`` with M = N * (1 + number of copies).
    """
    p = _check(poses_10hz, "poses_10hz")
    if p.ndim != 3 or p.shape[1] != POSES_10HZ:
        raise ValueError(f"poses_10hz: expected shape (N, {POSES_10HZ}, 3), got {p.shape}")
    n = p.shape[0]
    base = {k: np.asarray(v) for k, v in meta.items()}
    for k, v in base.items():
        if v.shape != (n,):
            raise ValueError(f"meta[{k!r}]: expected shape ({n},), got {v.shape}")
    for k in ("command", "kind", "param", "speed_mps"):
        if k not in base:
            raise ValueError(f"meta: missing field {k!r}")
    if PARENT_FIELD not in base:
        base[PARENT_FIELD] = np.arange(n, dtype=np.int64)

    blocks_p = [p]
    blocks_m = [base]

    def add(poses: np.ndarray, kind: SourceKind, param: float, **changes: np.ndarray) -> None:
        m = dict(base)
        m["kind"] = np.full(n, int(kind), dtype=base["kind"].dtype)
        m["param"] = np.full(n, param, dtype=base["param"].dtype)
        m.update(changes)
        blocks_p.append(poses.astype(p.dtype, copy=False))
        blocks_m.append(m)

    if mirrored:
        cmd = base["command"].astype(np.int64)
        swapped = np.where((cmd >= 0) & (cmd < len(MIRRORED_COMMAND)), MIRRORED_COMMAND[np.clip(cmd, 0, 3)], cmd)
        add(mirror(p), SourceKind.MIRRORED, 0.0, command=swapped.astype(base["command"].dtype))
    for off in lateral_offsets_m:
        add(perturb_lateral(p, off), SourceKind.LATERAL, float(off))
    for sc in longitudinal_scales:
        add(perturb_longitudinal(p, sc), SourceKind.LONGITUDINAL, float(sc),
            speed_mps=(base["speed_mps"] * sc).astype(base["speed_mps"].dtype))
    for th in heading_offsets_rad:
        add(perturb_heading(p, th), SourceKind.HEADING, float(th))

    p10 = np.concatenate(blocks_p, axis=0)
    meta_out = {k: np.concatenate([m[k] for m in blocks_m]) for k in base}
    return resample_10hz_to_2hz(p10), p10, meta_out
