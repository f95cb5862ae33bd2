"""NAVSIM's PDM-Closed, the planner whose trajectory is the EP reference of the metric cache (spec §1.4).

A re-implementation of NAVSIM v1.1's ``PDMClosedPlanner`` at its first (and, in metric caching, only) iteration,
with the same numbers and orders (``navsim/planning/simulation/planner/pdm_planner/``):

- **Paths**: the route centerline (a discrete path ``x, y, heading``; heading unwrapped, progress = cumulative point
  distance, interpolated linearly with SciPy ``interp1d``'s arithmetic, as PDMPath does), then its parallels at
  -1 m and +1 m (to the right and the left of each point's heading).
- **Proposals**: 3 paths x 5 IDM target speeds (fractions 0.2 .. 1.0 of the starting lane's speed limit, else of
  15 m/s), index = 5 * path + speed. Each starts on its path at the projection of the rear axle, with the ego's
  longitudinal speed, and is unrolled for 40 steps of 0.1 s: IDM (min gap 1 m, headway 1.5 s, a_max 1.5, b_max 3.0,
  exponent 10, acceleration clipped to [-b_max, a_max], no speed floor), the pose = the path at the new progress.
- **Leading object**, updated at even steps only (odd steps reuse the previous one; step 1 reuses the zero-initialised
  step 0, so every proposal brakes in its first step, as in NAVSIM): among objects of the observation at that step
  that meet the driving corridor (the path from the ego's progress on, ``max target speed x 5 s`` long, buffered by
  half the ego width) and whose centroid projects ahead of the proposal's last progress, the one nearest to the ego
  box at its last pose; the lead is at ``progress + that distance``, moving at the object's t0 speed projected on the
  ego heading (0 for static objects and red lights); nothing ahead: the path end, minus half the ego length.
- **Observation** (``PDMObservation.update`` on the t0 detections): objects within 100 m of the ego centre (the
  nearest 50 vehicles, 25 pedestrians, 10 bicycles, 50 static objects), moved at constant velocity along their
  heading (reversed if they drive backwards) and held for 0.2 s (forecast sampled every 2 steps); the red on-route
  lane connectors at t0 as static polygons. Objects the ego box touches at t0 (red lights: only when the ego is inside
  one) are ignored throughout.
- **Selection**: the 15 proposals are simulated (LQR + bicycle, :mod:`pipeline.pdm.simulate`) and scored by the same
  scorer as the candidates but against that forecast (red lights are not obstacles for NC/TTC), EP normalised within
  the 15; the first best PDMS wins. Its 41 poses (0 .. 4 s) are the reference; the scorer simulates them again with
  the candidates.

Known, documented differences: the corridor's square end caps are rounded (distance test), shapely's polygonal
circle approximation of the round joins is exact here, and STRtree result order (which only breaks exact distance
ties between two leading objects) is the objects' order above.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.pdm.collision import STOPPED_SPEED_MPS, AgentTracks
from pipeline.pdm.evaluate import aggregate, evaluate_states
from pipeline.pdm.geometry import (
    box_corners,
    boxes_intersect_polygon,
    ego_footprint,
    polygon_polyline_distance,
    within_polygon,
)
from pipeline.pdm.kernels import corridor_hits, idm_advance, idm_begin, path_poses_finish, path_poses_raw
from pipeline.pdm.metrics import Polyline
from pipeline.pdm.simulate import SIM_DT_S, SIM_STEPS, simulate
from pipeline.types import AGENT_TYPES

VEHICLE, PEDESTRIAN, BICYCLE = AGENT_TYPES


@dataclass(frozen=True)
class ReferencePlannerParams:
    """PDM-Closed as NAVSIM's metric caching configures it."""

    lateral_offsets_m: tuple[float, ...] = (-1.0, 1.0)  # paths after the centerline itself
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_speed_mps: float = 15.0
    min_gap_m: float = 1.0
    headway_s: float = 1.5
    accel_max_mps2: float = 1.5
    decel_max_mps2: float = 3.0
    accel_exponent: float = 10.0
    leading_agent_update: int = 2
    map_radius_m: float = 100.0
    trajectory_steps: int = 50  # the planner's 5 s output: sets the corridor length
    forecast_res: int = 2  # the forecast holds each object position for 2 steps
    max_objects: tuple[tuple[str, int], ...] = ((VEHICLE, 50), (PEDESTRIAN, 25), (BICYCLE, 10))
    max_static_objects: int = 50


DEFAULT_REFERENCE = ReferencePlannerParams()


@dataclass(frozen=True)
class PlannerInputs:
    """What PDM-Closed sees at t0, in the labeler's local frame (ego rear axle at the origin, heading 0).

    Attributes:
        centerline: (C, 3) the route centerline as a discrete path ``x, y, heading``.
        speed_limit_mps: the starting lane's limit (None: the fallback speed).
        object_xy, object_yaw, object_length, object_width, object_vxy: (N, 2), (N,), (N,), (N,), (N, 2): the t0
            detections (box centre, heading, size, velocity; static objects have zero velocity).
        object_type: (N,) str object types (:data:`pipeline.types.OBJECT_TYPES`).
        red_light_rings: polygons of the red on-route lane connectors at t0.
    """

    centerline: np.ndarray
    speed_limit_mps: float | None
    object_xy: np.ndarray
    object_yaw: np.ndarray
    object_length: np.ndarray
    object_width: np.ndarray
    object_vxy: np.ndarray
    object_type: np.ndarray
    red_light_rings: tuple[np.ndarray, ...] = ()


class _Path:
    """PDMPath: a discrete path interpolated by progress (SciPy ``interp1d``, as NAVSIM), projected like shapely."""

    def __init__(self, states: np.ndarray):
        st = np.array(states, np.float64)
        st[:, 2] = np.unwrap(st[:, 2], axis=0)
        self.states = st
        d = np.diff(st[:, :2], axis=0)
        self.progress = np.cumsum(np.append(0.0, np.linalg.norm(d, axis=1)))
        self.length = float(self.progress[-1])
        self._line = Polyline(st[:, :2])

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """Poses (n, 3) at progress ``s`` (n,): SciPy ``interp1d(progress, states)`` on ``s`` clipped to
        [1e-5, length], heading wrapped, NaN (a zero-length segment) -> 0, as PDMPath
        (:func:`pipeline.pdm.kernels.path_poses_raw`, the unroll's own interpolation)."""
        q = np.ascontiguousarray(np.atleast_1d(s), np.float64)
        n = len(q)
        out, sin_h, cos_h = np.empty((n, 3)), np.empty(n), np.empty(n)
        path_poses_raw(q, np.zeros(n, np.int64), np.zeros(1, np.int64), np.array([len(self.progress)], np.int64),
                       np.full(n, self.length), self.progress, self.states, out, sin_h, cos_h)
        path_poses_finish(out, np.arctan2(sin_h, cos_h))
        return out

    def project(self, xy: np.ndarray) -> np.ndarray:
        return self._line.project(np.atleast_2d(xy))

    def substring(self, s0: float, s1: float) -> np.ndarray:
        """The path's points with progress in [s0, s1] (clipped to the path); fewer than 2: the interpolated ends."""
        s0, s1 = float(np.clip(s0, 0.0, self.length)), float(np.clip(s1, 0.0, self.length))
        inside = (s0 <= self.progress) & (self.progress <= s1)
        if inside.sum() > 1:
            return self.states[inside, :2]
        return self.interpolate(np.array([s0, s1]))[:, :2]

    @staticmethod
    def parallel(states: np.ndarray, offset_m: float) -> np.ndarray:
        theta = states[:, 2] + np.pi / 2
        return np.column_stack([states[:, 0] + np.cos(theta) * offset_m, states[:, 1] + np.sin(theta) * offset_m,
                                states[:, 2]])


@dataclass(frozen=True)
class _Objects:
    """The planner's observation: objects (static first, then vehicles, pedestrians, bicycles, each nearest first)
    and the red lights, with what the leading-agent search needs."""

    center0: np.ndarray  # (N, 2) t0 box centres
    yaw: np.ndarray  # (N,)
    half_length: np.ndarray  # (N,)
    half_width: np.ndarray  # (N,)
    dxy: np.ndarray  # (N, 2) forecast velocity
    speed: np.ndarray  # (N,) t0 speed (0 for static)
    is_agent: np.ndarray  # (N,)
    red_rings: tuple[np.ndarray, ...]
    ignored: np.ndarray  # (N + R,) touched by the ego at t0

    @property
    def num(self) -> int:
        return len(self.speed)


def _forecast_dt(step: int, res: int) -> float:
    """Seconds of constant-velocity motion in the planner's forecast at a 0.1 s step: each sample is held for
    ``res`` steps (PDMObservation samples every ``res`` steps; ``observation[t]`` is sample ``t // res``)."""
    return float(res * (int(step) // res)) * SIM_DT_S


def _objects(inp: PlannerInputs, ego_box: np.ndarray, params: ReferencePlannerParams) -> _Objects:
    ego_center = ego_box.mean(0)
    types = inp.object_type.astype(str)
    dist = np.hypot(inp.object_xy[:, 0] - ego_center[0], inp.object_xy[:, 1] - ego_center[1])
    near = dist <= params.map_radius_m
    static = np.flatnonzero(near & ~np.isin(types, AGENT_TYPES))
    groups = [static[np.argsort(dist[static], kind="stable")][:params.max_static_objects]]
    for typ, cap in params.max_objects:
        g = np.flatnonzero(near & (types == typ))
        groups.append(g[np.argsort(dist[g], kind="stable")][:cap])
    idx = np.concatenate(groups).astype(np.int64)
    is_agent = np.isin(types[idx], AGENT_TYPES)
    yaw = inp.object_yaw[idx]
    v = inp.object_vxy[idx]
    speed = np.where(is_agent, np.hypot(v[:, 0], v[:, 1]), 0.0)
    v_angle = np.arctan2(v[:, 1], v[:, 0])
    forward = np.abs(np.arctan2(np.sin(yaw - v_angle), np.cos(yaw - v_angle))) < np.pi / 2
    heading = np.where(forward, yaw, np.arctan2(np.sin(yaw + np.pi), np.cos(yaw + np.pi)))
    dxy = np.where(is_agent[:, None], np.stack([np.cos(heading) * speed, np.sin(heading) * speed], -1), 0.0)
    hl, hw = inp.object_length[idx] / 2, inp.object_width[idx] / 2
    corners = box_corners(inp.object_xy[idx], yaw, hl, hw)
    touched = boxes_intersect_polygon(corners, ego_box) if len(idx) else np.zeros(0, bool)
    red_touched = [bool(boxes_intersect_polygon(ego_box[None], r)[0] and within_polygon(ego_box, r))
                   for r in inp.red_light_rings]
    return _Objects(center0=inp.object_xy[idx], yaw=yaw, half_length=hl, half_width=hw, dxy=dxy, speed=speed,
                    is_agent=is_agent, red_rings=tuple(inp.red_light_rings),
                    ignored=np.concatenate([touched, red_touched]).astype(bool))


@dataclass(frozen=True)
class _PathPlan:
    """One path's fixed parts: where the ego starts on it, its corridor, and what meets the corridor when."""

    path: _Path
    s_init: float
    rings: list[int]  # red lights meeting the corridor (they do not move: tested once)
    ring_prog: np.ndarray
    member_step: np.ndarray  # (P,) update-step index (of every leading_agent_update steps), ascending
    member_obj: np.ndarray  # (P,) the object meeting the corridor then (observation order within a step)
    member_prog: np.ndarray  # (P,) the progress of its centroid on the path


@dataclass(frozen=True)
class _Forecast:
    """The observation at every leading-object update step (computed once, shared by the paths and the unroll)."""

    steps: np.ndarray  # (T,) the update steps: every leading_agent_update steps
    centers: np.ndarray  # (T, N, 2) the objects' forecast centres then


def _forecast(objs: _Objects, params: ReferencePlannerParams) -> _Forecast:
    steps = np.arange(params.leading_agent_update, SIM_STEPS + 1, params.leading_agent_update)
    dt = np.array([_forecast_dt(t, params.forecast_res) for t in steps])
    return _Forecast(steps, objs.center0[None] + dt[:, None, None] * objs.dxy[None])


def _path_plan(path: _Path, objs: _Objects, fc: _Forecast, ego, corridor_len_m: float) -> _PathPlan:
    s_init = float(path.project(np.zeros((1, 2)))[0])
    corridor = path.substring(s_init, s_init + corridor_len_m)
    half_w = ego.width_m / 2
    rings = [r for r, ring in enumerate(objs.red_rings)
             if not objs.ignored[objs.num + r] and polygon_polyline_distance(ring, corridor) <= half_w]
    ring_c = np.array([_centroid(objs.red_rings[r]) for r in rings]).reshape(-1, 2)
    ring_prog = path.project(ring_c) if rings else np.zeros(0)
    # every update step's corridor objects and their progress, found in one batch (the forecast is known upfront)
    return _PathPlan(path, s_init, rings, ring_prog, *_corridor_members(objs, fc, corridor, half_w, path))


def _unroll(plans: list[_PathPlan], objs: _Objects, fc: _Forecast, v0: float, targets: np.ndarray, ego,
            params: ReferencePlannerParams) -> np.ndarray:
    """The proposals (len(plans) * len(targets), 41, 3): path-major, all paths unrolled together, each step by the
    compiled :func:`pipeline.pdm.kernels.idm_begin` and :func:`~pipeline.pdm.kernels.idm_advance` with numpy's
    ``arctan2`` and ``power`` between them; each proposal's arithmetic is its own, in the order NAVSIM's
    per-proposal loop does it. Here: the tables they read. Per leading-object update step, the union of the paths'
    corridor objects (observation order) with their forecast boxes and, per path, their progress (NaN where an
    object is not in that path's corridor: a proposal sees only its own path's objects)."""
    n, n_paths = len(targets), len(plans)
    m = n * n_paths
    path_of = np.repeat(np.arange(n_paths), n)
    prog = np.zeros((m, SIM_STEPS + 1))
    vel = np.zeros((m, SIM_STEPS + 1))
    poses = np.zeros((m, SIM_STEPS + 1, 3))
    prog[:, 0] = np.array([pl.s_init for pl in plans])[path_of]
    vel[:, 0] = v0
    free = np.array([[pl.path.length, 0.0, ego.length_m / 2] for pl in plans])[path_of]  # nothing ahead
    progress = np.concatenate([pl.path.progress for pl in plans])
    states = np.concatenate([pl.path.states for pl in plans])
    path_n = np.array([len(pl.path.progress) for pl in plans], np.int64)
    path_base = np.concatenate([[0], np.cumsum(path_n)[:-1]]).astype(np.int64)
    path_length = np.array([pl.path.length for pl in plans])[path_of]
    # the leading-object tables, every update step's at once
    step_of = np.concatenate([pl.member_step for pl in plans]).astype(np.int64)
    path_ix = np.concatenate([np.full(len(pl.member_step), i) for i, pl in enumerate(plans)]).astype(np.int64)
    obj = np.concatenate([pl.member_obj for pl in plans]).astype(np.int64)
    obj_prog = np.concatenate([pl.member_prog for pl in plans]).astype(np.float64)
    n_obj = max(1, objs.num)
    key, inv = np.unique(step_of * n_obj + obj, return_inverse=True)
    u_of, union = key // n_obj, key % n_obj
    upd_ptr = np.searchsorted(u_of, np.arange(len(fc.steps) + 1)).astype(np.int64)
    nu = np.diff(upd_ptr)
    upd_prog = np.full(n_paths * len(key), np.nan)
    upd_prog[n_paths * upd_ptr[step_of] + path_ix * nu[step_of] + (inv - upd_ptr[step_of])] = obj_prog
    centers = fc.centers[u_of, union]
    rings = sorted({ri for pl in plans for ri in pl.rings})  # red lights meeting some path's corridor
    ring_prog = np.full((n_paths, len(rings)), np.nan)  # NaN: not on that path (never ahead)
    for i, pl in enumerate(plans):
        ring_prog[i, np.searchsorted(rings, pl.rings)] = pl.ring_prog
    ring_xy = [np.asarray(objs.red_rings[ri], np.float64) for ri in rings]
    ring_ptr = np.cumsum([0] + [len(r) for r in ring_xy]).astype(np.int64)
    ring_flat = np.concatenate(ring_xy) if ring_xy else np.zeros((0, 2))
    consts = np.array([params.accel_max_mps2, params.decel_max_mps2, params.min_gap_m, params.headway_s,
                       params.accel_exponent, SIM_DT_S, ego.rear_axle_to_center_m, ego.length_m / 2, ego.width_m / 2,
                       params.leading_agent_update], np.float64)
    upd = (upd_ptr, upd_prog, np.ascontiguousarray(centers[:, 0]), np.ascontiguousarray(centers[:, 1]),
           objs.yaw[union].astype(np.float64), objs.half_length[union].astype(np.float64),
           objs.half_width[union].astype(np.float64), objs.speed[union].astype(np.float64), ring_prog, ring_ptr,
           np.ascontiguousarray(ring_flat[:, 0]), np.ascontiguousarray(ring_flat[:, 1]))
    path = (path_of, path_base, path_n, path_length, progress, states)
    v_target = np.tile(targets, n_paths).astype(np.float64)
    lead = np.zeros((m, 6))  # the current lead (progress, velocity, rear length; step 0: zeros), then the found one
    ratio, rel_sin, rel_cos, sin_h, cos_h = (np.empty(m) for _ in range(5))
    rel = np.empty(m)
    path_poses_raw(prog[:, 0], *path, poses[:, 0], sin_h, cos_h)
    heading = np.arctan2(sin_h, cos_h)
    for t in range(1, SIM_STEPS + 1):  # numpy's arctan2 and power between the compiled halves of each step
        idm_begin(t, heading, poses, prog, vel, v_target, path_of, *upd, consts, lead, ratio, rel_sin, rel_cos)
        update = t % params.leading_agent_update == 0
        if update:
            np.arctan2(rel_sin, rel_cos, out=rel)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio_pow = ratio ** params.accel_exponent
        idm_advance(t, update, rel, ratio_pow, poses, prog, vel, *path, free, consts, lead, sin_h, cos_h)
        heading = np.arctan2(sin_h, cos_h)
    path_poses_finish(poses[:, SIM_STEPS], heading)
    return poses


def _centroid(ring: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon (shapely's ``centroid``)."""
    x, y = ring[:, 0], ring[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    if abs(area) < 1e-12:
        return ring.mean(0)
    return np.array([((x + xn) * cross).sum() / (6 * area), ((y + yn) * cross).sum() / (6 * area)])


def _corridor_members(objs: _Objects, fc: _Forecast, corridor: np.ndarray, half_w: float, path: _Path
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per update step (index into ``fc.steps``): the non-ignored objects (observation order) that meet the corridor
    (distance to the corridor line <= half the ego width) and the progress of their centroids on the path."""
    if not objs.num:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    centers = fc.centers
    reach = np.hypot(objs.half_length, objs.half_width) + half_w
    pt, pn = corridor_hits(np.ascontiguousarray(centers[..., 0]), np.ascontiguousarray(centers[..., 1]),
                           objs.ignored[:objs.num], objs.yaw.astype(np.float64), objs.half_length.astype(np.float64),
                           objs.half_width.astype(np.float64), reach.astype(np.float64),
                           np.ascontiguousarray(corridor, np.float64), float(half_w))
    return pt, pn, (path.project(centers[pt, pn]) if pt.size else np.zeros(0))


def forecast_tracks(objs: _Objects, n_frames: int, params: ReferencePlannerParams) -> AgentTracks:
    """The planner's observation as the scorer's agent tracks (red lights and t0-touched objects left out)."""
    keep = np.flatnonzero(~objs.ignored[:objs.num])
    dt = np.array([_forecast_dt(t, params.forecast_res) for t in range(n_frames)])
    center = objs.center0[keep][None] + dt[:, None, None] * objs.dxy[keep][None]
    ones = np.ones((n_frames, len(keep)))
    return AgentTracks(center_xy=center, yaw=ones * objs.yaw[keep], half_length=ones * objs.half_length[keep],
                       half_width=ones * objs.half_width[keep], valid=np.ones((n_frames, len(keep)), bool),
                       is_agent_type=objs.is_agent[keep],
                       stopped=~objs.is_agent[keep] | (objs.speed[keep] <= STOPPED_SPEED_MPS))


def proposal_poses(ctx, inp: PlannerInputs, params: ReferencePlannerParams = DEFAULT_REFERENCE
                   ) -> tuple[np.ndarray, _Objects]:
    """The 15 proposals as rear-axle poses (15, 41, 3) at 0..4 s, and the planner's observation."""
    ego = ctx.ego
    limit = inp.speed_limit_mps
    base = params.fallback_speed_mps if limit is None or not np.isfinite(limit) else float(limit)
    targets = np.asarray(params.speed_fractions, np.float64) * base
    corridor_len = abs(float(targets.max())) * params.trajectory_steps * SIM_DT_S
    objs = _objects(inp, ego_footprint(np.zeros(3), ego.length_m, ego.width_m, ego.rear_axle_to_center_m), params)
    center = np.asarray(inp.centerline, np.float64)
    paths = [center] + [_Path.parallel(center, off) for off in params.lateral_offsets_m]
    v0 = float(ctx.init_state[3])  # the rear axle's longitudinal velocity
    fc = _forecast(objs, params)
    plans = [_path_plan(_Path(p), objs, fc, ego, corridor_len) for p in paths]
    poses = _unroll(plans, objs, fc, v0, targets, ego, params)
    poses[..., 2] = np.unwrap(poses[..., 2], axis=1)
    return poses, objs


def plan_reference(ctx, inp: PlannerInputs, params: ReferencePlannerParams = DEFAULT_REFERENCE
                   ) -> tuple[np.ndarray, int]:
    """PDM-Closed's chosen proposal: its poses (1, 41, 3) and its index among the 15."""
    poses, objs = proposal_poses(ctx, inp, params)
    states = simulate(poses, ctx.init_state, ctx.ego)
    fctx = dataclasses.replace(ctx, tracks=forecast_tracks(objs, ctx.tracks.num_frames, params),
                               red_light_rings=(), red_light_on=np.zeros((ctx.red_light_on.shape[0], 0), bool),
                               pending_reference=None)
    ev = evaluate_states(fctx, states)
    masked = ev["progress_raw_m"] * ev["multiplier"]
    pdms = aggregate(fctx, ev, float(masked.max()))["pdms"]
    best = int(np.argmax(pdms))
    return poses[best:best + 1], best
