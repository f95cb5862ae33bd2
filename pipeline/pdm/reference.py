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

from pipeline.geometry import points_in_polygon
from pipeline.pdm.collision import STOPPED_SPEED_MPS, AgentTracks
from pipeline.pdm.evaluate import aggregate, evaluate_states
from pipeline.pdm.geometry import (
    box_corners,
    boxes_distance,
    boxes_intersect_polygon,
    ego_footprint,
    polygon_polyline_distance,
    segments_box_distance,
    within_polygon,
)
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
        """Poses at progress ``s``: SciPy ``interp1d(progress, states)`` on ``s`` clipped to [1e-5, length], as
        PDMPath (see :func:`_lerp`)."""
        q = np.clip(np.asarray(s, np.float64), 1e-5, self.length)
        hi = np.clip(np.searchsorted(self.progress, q), 1, len(self.progress) - 1)
        return _lerp(self.progress, self.states, q, hi)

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


def _lerp(progress: np.ndarray, states: np.ndarray, q: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """SciPy ``interp1d``'s linear arithmetic (``slope * (q - x_lo) + y_lo`` with ``hi`` its left searchsorted index,
    >= 1), heading wrapped, NaN (zero-length segment) -> 0, as PDMPath. Written out because SciPy's call overhead
    was a quarter of the planner's time. Elementwise, so rows of several paths concatenated (``hi`` into the
    concatenation) give each path's own values."""
    lo = hi - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = (states[hi] - states[lo]) / (progress[hi] - progress[lo])[..., None]
    out = slope * (q - progress[lo])[..., None] + states[lo]
    out[..., 2] = np.arctan2(np.sin(out[..., 2]), np.cos(out[..., 2]))
    out[np.isnan(out)] = 0.0
    return out


class _Paths:
    """Several paths interpolated in one batch: row ``i`` of a query lies on path ``path_of[i]``."""

    def __init__(self, paths: list[_Path], path_of: np.ndarray):
        self.paths = paths
        self.rows = [np.flatnonzero(path_of == i) for i in range(len(paths))]
        self.progress = np.concatenate([p.progress for p in paths])
        self.states = np.concatenate([p.states for p in paths])
        self.base = np.cumsum([0] + [len(p.progress) for p in paths])[:-1]
        self.length = np.array([p.length for p in paths])[path_of]

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """(M,) progress, one per row -> (M, 3) poses."""
        q = np.clip(np.asarray(s, np.float64), 1e-5, self.length)
        hi = np.empty(q.shape, np.int64)
        for p, r, b in zip(self.paths, self.rows, self.base):
            hi[r] = np.clip(np.searchsorted(p.progress, q[r]), 1, len(p.progress) - 1) + b
        return _lerp(self.progress, self.states, q, hi)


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

    def centers_at(self, step: int, res: int) -> np.ndarray:
        return self.center0 + _forecast_dt(step, res) * self.dxy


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
    members: dict[int, np.ndarray]  # update step -> objects meeting the corridor (observation order)
    member_prog: dict[int, np.ndarray]


def _path_plan(path: _Path, objs: _Objects, ego, params: ReferencePlannerParams, corridor_len_m: float) -> _PathPlan:
    s_init = float(path.project(np.zeros((1, 2)))[0])
    corridor = path.substring(s_init, s_init + corridor_len_m)
    half_w = ego.width_m / 2
    rings = [r for r, ring in enumerate(objs.red_rings)
             if not objs.ignored[objs.num + r] and polygon_polyline_distance(ring, corridor) <= half_w]
    ring_c = np.array([_centroid(objs.red_rings[r]) for r in rings]).reshape(-1, 2)
    ring_prog = path.project(ring_c) if rings else np.zeros(0)
    # every update step's corridor objects and their progress, found in one batch (the forecast is known upfront)
    steps = np.arange(params.leading_agent_update, SIM_STEPS + 1, params.leading_agent_update)
    members, member_prog = _corridor_members(objs, steps, corridor, half_w, params, path)
    return _PathPlan(path, s_init, rings, ring_prog, members, member_prog)


def _unroll(plans: list[_PathPlan], objs: _Objects, v0: float, targets: np.ndarray, ego,
            params: ReferencePlannerParams) -> np.ndarray:
    """The proposals (len(plans) * len(targets), 41, 3): path-major, all paths unrolled together. Each proposal's
    arithmetic is its own (elementwise, in the order NAVSIM's per-proposal loop does it); batching only shares the
    numpy calls: one (proposal x object) table per update step holds every path's corridor objects, a proposal
    seeing only its own path's (the others are never ahead)."""
    n, n_paths = len(targets), len(plans)
    m = n * n_paths
    path_of = np.repeat(np.arange(n_paths), n)
    paths = _Paths([pl.path for pl in plans], path_of)
    v_target = np.tile(targets, n_paths)
    prog = np.zeros((m, SIM_STEPS + 1))
    vel = np.zeros((m, SIM_STEPS + 1))
    poses = np.zeros((m, SIM_STEPS + 1, 3))
    prog[:, 0] = np.array([pl.s_init for pl in plans])[path_of]
    poses[:, 0] = paths.interpolate(prog[:, 0])
    vel[:, 0] = v0
    lead = np.zeros((m, 3))  # the current leading object: progress, velocity, rear length (step 0: zeros)
    free = np.array([[pl.path.length, 0.0, ego.length_m / 2] for pl in plans])[path_of]  # nothing ahead
    hl_e, hw_e = ego.length_m / 2, ego.width_m / 2
    rings = sorted({ri for pl in plans for ri in pl.rings})  # red lights meeting some path's corridor
    ring_prog = np.full((n_paths, len(rings)), np.nan)  # NaN: not on that path (never ahead)
    for i, pl in enumerate(plans):
        ring_prog[i, np.searchsorted(rings, pl.rings)] = pl.ring_prog
    a, b, g0, hw = params.accel_max_mps2, params.decel_max_mps2, params.min_gap_m, params.headway_s
    rows = np.arange(m)
    for t in range(1, SIM_STEPS + 1):
        if t % params.leading_agent_update == 0:  # the steps between updates keep the previous lead
            union = np.unique(np.concatenate([pl.members[t] for pl in plans]))
            nu = union.size
            if nu + len(rings) == 0:
                lead = free
            else:
                ego_poses = poses[:, t - 1]
                ego_c = ego_poses[:, :2] + ego.rear_axle_to_center_m * np.stack(
                    [np.cos(ego_poses[:, 2]), np.sin(ego_poses[:, 2])], -1)
                d = np.empty((m, nu + len(rings)))  # columns: objects (observation order), then red lights
                obj_prog = np.full((n_paths, nu + len(rings)), np.nan)
                obj_prog[:, nu:] = ring_prog
                for i, pl in enumerate(plans):
                    obj_prog[i, np.searchsorted(union, pl.members[t])] = pl.member_prog[t]
                for c, ri in enumerate(rings):  # 0 with the ego centre inside, else the ring edges' distance
                    ring = objs.red_rings[ri]
                    d_edges = segments_box_distance(ring[None], np.roll(ring, -1, axis=0)[None], ego_c[:, None],
                                                    ego_poses[:, None, 2], hl_e, hw_e).min(1)
                    d[:, nu + c] = np.where(points_in_polygon(ego_c, ring), 0.0, d_edges)
                # per proposal: the nearest object whose centroid is ahead of its last progress (first on ties)
                cur = prog[:, t - 1]
                with np.errstate(invalid="ignore"):
                    ahead = obj_prog[path_of] > cur[:, None]
                if nu:
                    ring_d = np.where(ahead[:, nu:], d[:, nu:], np.inf).min(1, initial=np.inf)
                    d[:, :nu] = _nearest_box_distances(ego_c, ego_poses[:, 2], hl_e, hw_e, objs, union,
                                                       objs.centers_at(t, params.forecast_res)[union], ahead[:, :nu],
                                                       ring_d)
                speeds = np.concatenate([objs.speed[union], np.zeros(len(rings))])
                yaws = np.concatenate([objs.yaw[union], np.zeros(len(rings))])
                k = np.argmin(np.where(ahead, d, np.inf), axis=1)
                any_ahead = ahead.any(axis=1)
                rel = yaws[k] - ego_poses[:, 2]
                moving = speeds[k] > 0  # agents only; static objects and red lights stand still
                v_lead = np.where(moving, speeds[k] * np.cos(np.arctan2(np.sin(rel), np.cos(rel))), 0.0)
                lead = np.where(any_ahead[:, None], np.stack([cur + d[rows, k], v_lead, np.zeros(m)], -1), free)
        x, v = prog[:, t - 1], vel[:, t - 1]
        x_lead, v_lead, l_rear = lead[:, 0], lead[:, 1], lead[:, 2]
        s_star = g0 + v * hw + (v * (v - v_lead)) / (2 * np.sqrt(a * b))
        s_alpha = np.maximum(x_lead - x - l_rear, g0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            v_dot = a * (1 - (v / v_target) ** params.accel_exponent - (s_star / s_alpha) ** 2)
        v_dot = np.clip(v_dot, -b, a)
        prog[:, t] = x + SIM_DT_S * v
        vel[:, t] = v + SIM_DT_S * v_dot
        poses[:, t] = paths.interpolate(prog[:, t])
    return poses


def _nearest_box_distances(ego_c: np.ndarray, ego_yaw: np.ndarray, hl_e: float, hw_e: float, objs: _Objects,
                           union: np.ndarray, centers: np.ndarray, ahead: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """(M, U) exact ego-box to object-box distances where an object ahead could be a proposal's nearest, inf
    elsewhere: the centre distance bounds a box distance from above, minus both circumradii from below, so only
    objects whose lower bound reaches the row's smallest upper bound (or ``bound``, the red lights' distance) are
    measured; the others are certainly farther than the nearest one (1e-6 m slack for rounding)."""
    dc = np.hypot(ego_c[:, None, 0] - centers[None, :, 0], ego_c[:, None, 1] - centers[None, :, 1])  # (M, U)
    ub = np.minimum(np.where(ahead, dc, np.inf).min(1), bound)
    lb = dc - np.hypot(objs.half_length[union], objs.half_width[union])[None] - np.hypot(hl_e, hw_e)
    r, c = np.nonzero(ahead & (lb <= ub[:, None] + 1e-6))
    out = np.full(dc.shape, np.inf)
    if r.size:
        u = union[c]
        out[r, c] = boxes_distance(ego_c[r], ego_yaw[r], hl_e, hw_e, centers[c], objs.yaw[u], objs.half_length[u],
                                   objs.half_width[u])
    return out


def _centroid(ring: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon (shapely's ``centroid``)."""
    x, y = ring[:, 0], ring[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    if abs(area) < 1e-12:
        return ring.mean(0)
    return np.array([((x + xn) * cross).sum() / (6 * area), ((y + yn) * cross).sum() / (6 * area)])


def _corridor_members(objs: _Objects, steps: np.ndarray, corridor: np.ndarray, half_w: float,
                      params: ReferencePlannerParams, path: _Path
                      ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Per update step: the non-ignored objects (observation order) that meet the corridor (distance to the corridor
    line <= half the ego width) and the progress of their centroids on the path."""
    members = {int(t): np.zeros(0, np.int64) for t in steps}
    progress = {int(t): np.zeros(0) for t in steps}
    if not objs.num:
        return members, progress
    dt = np.array([_forecast_dt(t, params.forecast_res) for t in steps])
    centers = objs.center0[None] + dt[:, None, None] * objs.dxy[None]  # (T, N, 2)
    reach = np.hypot(objs.half_length, objs.half_width) + half_w
    lo, hi = corridor.min(0), corridor.max(0)
    ok = (~objs.ignored[:objs.num])[None] & np.all(centers + reach[None, :, None] >= lo, -1) \
        & np.all(centers - reach[None, :, None] <= hi, -1)
    pt, pn = np.nonzero(ok)  # (step, object) pairs, steps ascending then objects ascending
    if not pt.size:
        return members, progress
    # only the corridor segments whose bounding box comes within reach of a pair's centre
    a, b = corridor[:-1], corridor[1:]
    seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
    c, r = centers[pt, pn], reach[pn, None]
    near = ((seg_lo[None, :, 0] <= c[:, None, 0] + r) & (seg_hi[None, :, 0] >= c[:, None, 0] - r)
            & (seg_lo[None, :, 1] <= c[:, None, 1] + r) & (seg_hi[None, :, 1] >= c[:, None, 1] - r))
    i, j = np.nonzero(near)
    hit = np.zeros(pt.size, bool)
    if i.size:
        k = pn[i]
        d = segments_box_distance(a[j], b[j], c[i], objs.yaw[k], objs.half_length[k], objs.half_width[k])
        hit[np.unique(i[d <= half_w])] = True
    pt, pn = pt[hit], pn[hit]
    prog = path.project(centers[pt, pn]) if pt.size else np.zeros(0)
    for n_t, t in enumerate(steps):
        sel = pt == n_t
        members[int(t)] = pn[sel]
        progress[int(t)] = prog[sel]
    return members, progress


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
    plans = [_path_plan(_Path(p), objs, ego, params, corridor_len) for p in paths]
    poses = _unroll(plans, objs, v0, targets, ego, params)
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
