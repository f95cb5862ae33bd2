"""A PDM-Closed-style rule planner that supplies the EP reference when none is given.

Like NAVSIM's PDM-Closed: 15 proposals = the route centerline at lateral offsets -1, 0, +1 m x IDM target speeds
{0.2, 0.4, 0.6, 0.8, 1.0} of the speed limit (fallback 15 m/s; plain scenes carry no limit), each simulated with the
same LQR + bicycle model and scored with the same scorer (EP normalised within the 15), the best PDMS kept (ties: the
first). Differences from PDM-Closed (documented in docs/labels.md): the leading object on a proposal path is found
from the scene's agent boxes by their projection onto the centerline (not an occupancy-map path polygon), its speed
by finite differences of that projection, and the path is the given centerline (no lane-graph search).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.pdm.evaluate import aggregate, evaluate_states
from pipeline.pdm.metrics import Polyline
from pipeline.pdm.simulate import SIM_DT_S, SIM_STEPS, simulate


@dataclass(frozen=True)
class ReferencePlannerParams:
    """PDM-Closed defaults."""

    lateral_offsets_m: tuple[float, ...] = (-1.0, 0.0, 1.0)
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    speed_limit_mps: float = 15.0
    min_gap_m: float = 1.0
    headway_s: float = 1.5
    accel_max_mps2: float = 1.5
    decel_max_mps2: float = 3.0
    idm_exponent: float = 4.0
    max_brake_mps2: float = 10.0


DEFAULT_REFERENCE = ReferencePlannerParams()


def _path_frames(line: Polyline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative arc length (C,), points (C, 2), unit tangents (C, 2) of the centerline vertices."""
    xy = line.xy
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    tan = np.gradient(xy, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return s, xy, tan


def _interp_path(s_q: np.ndarray, s: np.ndarray, xy: np.ndarray, tan: np.ndarray, offset_m: float | np.ndarray
                 ) -> np.ndarray:
    """Poses (..., 3) on the centerline shifted left by ``offset_m``; beyond the ends, extrapolate straight."""
    sq = np.asarray(s_q)
    idx = np.clip(np.searchsorted(s, sq, side="right") - 1, 0, len(s) - 2)
    w = (sq - s[idx]) / (s[idx + 1] - s[idx])
    seg = xy[idx + 1] - xy[idx]
    p = xy[idx] + w[..., None] * seg
    t = tan[idx] * (1 - np.clip(w, 0, 1))[..., None] + tan[idx + 1] * np.clip(w, 0, 1)[..., None]
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    normal = np.stack([-t[..., 1], t[..., 0]], -1)
    p = p + offset_m * normal
    return np.concatenate([p, np.arctan2(t[..., 1], t[..., 0])[..., None]], axis=-1)


def proposal_poses(ctx, params: ReferencePlannerParams = DEFAULT_REFERENCE) -> np.ndarray:
    """The 15 proposals as rear-axle poses (P, 41, 3) at 0..4 s (pose 0 = the ego at the origin)."""
    line = ctx.centerline
    s_cl, xy, tan = _path_frames(line)
    tracks = ctx.tracks
    ego = ctx.ego
    nf = min(tracks.num_frames, SIM_STEPS + 1)
    # Only agents present in some frame can lead a proposal (an absent one is never "ahead"); dropping the others
    # keeps the leader choice (first minimal gap, in column order) and the IDM arithmetic unchanged.
    valid = tracks.valid[:nf]
    cols = np.flatnonzero(valid.any(axis=0))
    valid = valid[:, cols]
    # Agents in path coordinates per frame: arc length and signed lateral offset of the box centre.
    ac = tracks.center_xy[:nf][:, cols]
    # Projection is per point: project each distinct position once (invalid entries all sit at the origin).
    flat = ac.reshape(-1, 2)
    s0 = float(line.project(np.zeros((1, 2)))[0])
    live = np.flatnonzero(valid.ravel() | np.any(flat != 0.0, axis=1))
    s_flat = np.full(flat.shape[0], s0)
    if live.size:
        s_flat[live] = line.project(flat[live])
    s_a = s_flat.reshape(ac.shape[:-1])
    foot = _interp_path(s_a, s_cl, xy, tan, 0.0)
    nrm = np.stack([-np.sin(foot[..., 2]), np.cos(foot[..., 2])], -1)
    l_a = ((ac - foot[..., :2]) * nrm).sum(-1)
    v_a = np.zeros_like(s_a)
    v_a[1:] = np.diff(s_a, axis=0) / SIM_DT_S
    v_a[0] = v_a[1] if len(v_a) > 1 else 0.0
    v_a = np.where(valid, v_a, 0.0)
    half_w = tracks.half_width[:nf][:, cols]
    half_l = tracks.half_length[:nf][:, cols]

    v_init = float(np.hypot(ctx.init_state[3], ctx.init_state[4]))
    front_m = ego.length_m / 2 + ego.rear_axle_to_center_m  # rear axle -> front bumper
    offs = np.repeat(np.asarray(params.lateral_offsets_m), len(params.speed_fractions))
    v_des = np.tile(np.asarray(params.speed_fractions) * params.speed_limit_mps, len(params.lateral_offsets_m))
    n_prop = offs.size
    s = np.full(n_prop, s0)
    v = np.full(n_prop, v_init)
    s_hist = np.zeros((n_prop, SIM_STEPS + 1))
    s_hist[:, 0] = s0
    sqrt_ab = np.sqrt(params.accel_max_mps2 * params.decel_max_mps2)
    v_des_floor = np.maximum(v_des, 1e-3)
    no_leader = np.full((n_prop, 1), np.inf)
    rows = np.arange(n_prop)
    for t in range(SIM_STEPS):
        f = min(t, nf - 1)
        on_path = valid[f][None, :] & (np.abs(l_a[f][None, :] - offs[:, None]) < ego.width_m / 2 + half_w[f][None, :])
        gap = s_a[f][None, :] - half_l[f][None, :] - (s[:, None] + front_m)
        ahead = on_path & (s_a[f][None, :] > s[:, None])
        gap = np.concatenate([np.where(ahead, gap, np.inf), no_leader], axis=1)  # + "no leader"
        j = np.argmin(gap, axis=1)
        g = gap[rows, j]
        v_lead = np.append(v_a[f], 0.0)[j]
        s_star = params.min_gap_m + v * params.headway_s + v * (v - v_lead) / (2 * sqrt_ab)
        with np.errstate(divide="ignore", invalid="ignore"):
            inter = np.where(np.isfinite(g), (np.maximum(s_star, 0.0) / np.maximum(g, 1e-3)) ** 2, 0.0)
        acc = params.accel_max_mps2 * (1 - (v / v_des_floor) ** params.idm_exponent - inter)
        acc = np.clip(acc, -params.max_brake_mps2, params.accel_max_mps2)
        v = np.maximum(v + acc * SIM_DT_S, 0.0)
        s = s + v * SIM_DT_S
        s_hist[:, t + 1] = s
    poses = _interp_path(s_hist, s_cl, xy, tan, offs[:, None, None])  # each proposal at its lateral offset
    poses[:, 0] = 0.0  # the proposals start at the ego's actual t0 pose
    poses[..., 2] = np.unwrap(poses[..., 2], axis=1)
    return poses


def plan_reference(ctx, params: ReferencePlannerParams = DEFAULT_REFERENCE, poses: np.ndarray | None = None
                   ) -> tuple[np.ndarray, dict]:
    """Simulated states (1, 41, 11) of the best-scoring proposal, and its per-candidate evaluation (each entry with
    a leading axis of 1), so the caller need not evaluate the reference again (evaluations are per candidate).
    ``poses``: the proposals when already planned (:func:`proposal_poses`)."""
    poses = proposal_poses(ctx, params) if poses is None else poses
    states = simulate(poses, ctx.init_state, ctx.ego)
    return best_proposal(ctx, states, evaluate_states(ctx, states))


def best_proposal(ctx, states: np.ndarray, ev: dict) -> tuple[np.ndarray, dict]:
    """The best-PDMS proposal (ties: the first) of simulated proposals (P, 41, 11) and their evaluation, with EP
    normalised within the proposals (PDM-Closed's batch)."""
    masked = ev["progress_raw_m"] * ev["multiplier"]
    pdms = aggregate(ctx, ev, float(masked.max()))["pdms"]  # EP normalised within the proposal batch
    best = int(np.argmax(pdms))
    k = states.shape[0]
    ev_best = {key: (v[best:best + 1] if isinstance(v, np.ndarray) and v.shape[:1] == (k,) else v)
               for key, v in ev.items()}
    return states[best:best + 1], ev_best
