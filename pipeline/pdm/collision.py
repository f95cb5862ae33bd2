"""Ego-vs-agent box collisions: vectorised numpy culling, python-fcl narrowphase, and NAVSIM's NC and TTC loops.

Box-box ``intersects`` (touching counts, as shapely's predicate in NAVSIM) is decided in three stages:

1. bounding-circle rejection and inscribed-circle acceptance in numpy (both certain, with a 1e-6 m safety margin);
2. a separating-axis rejection on the four box axes in numpy (certain, same margin), so FCL only sees pairs that
   overlap or come within the margin of touching;
3. every remaining pair goes to python-fcl: ``fcl.Box(length, width, h)`` with one height for every object, yaw-only
   rotation (quaternion ``[w, x, y, z]``), which reports exactly touching boxes as colliding.

The NC and TTC loops run over time steps (and TTC projection offsets) in NAVSIM's order, vectorised over candidates
and agents, each candidate keeping its own ignore lists, so the time-order semantics of NAVSIM hold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import fcl
import numpy as np

from pipeline.pdm.geometry import FL, FR, box_corners, relative_angle_rad, segment_intersects_box

FCL_BOX_HEIGHT_M = 2.0  # one height for every box: the 3-D overlap is exactly the 2-D one
_MARGIN_M = 1e-6
STOPPED_SPEED_MPS = 0.05  # ego and track "stopped" in the collision classifier (errata: 0.05, not 5e-3)
TTC_STOPPED_SPEED_MPS = 5e-3  # TTC is skipped below this ego speed
AHEAD_DEG = 30.0
BEHIND_DEG = 150.0
TTC_OFFSETS = (0, 3, 6, 9)  # steps: np.arange(0, int(1.0 * 10), 3) in NAVSIM


class FclNarrowphase:
    """Reusable python-fcl objects for box pairs; counts the calls it makes."""

    def __init__(self) -> None:
        self._geoms: dict[tuple[float, float], fcl.CollisionObject] = {}
        self._req = fcl.CollisionRequest()
        self.calls = 0

    def _obj(self, length: float, width: float, slot: int) -> fcl.CollisionObject:
        key = (length, width, slot)
        o = self._geoms.get(key)
        if o is None:
            o = fcl.CollisionObject(fcl.Box(length, width, FCL_BOX_HEIGHT_M), fcl.Transform())
            self._geoms[key] = o
        return o

    def collide(self, c1, yaw1, l1, w1, c2, yaw2, l2, w2) -> np.ndarray:
        """Exact verdicts for pair arrays (P,) with full lengths/widths; one FCL call per pair."""
        n = len(yaw1)
        out = np.zeros(n, bool)
        q1 = np.stack([np.cos(yaw1 / 2), np.zeros(n), np.zeros(n), np.sin(yaw1 / 2)], -1)
        q2 = np.stack([np.cos(yaw2 / 2), np.zeros(n), np.zeros(n), np.sin(yaw2 / 2)], -1)
        t1 = np.concatenate([c1, np.zeros((n, 1))], -1)
        t2 = np.concatenate([c2, np.zeros((n, 1))], -1)
        for i in range(n):
            o1 = self._obj(float(l1[i]), float(w1[i]), 0)
            o2 = self._obj(float(l2[i]), float(w2[i]), 1)
            o1.setTransform(fcl.Transform(q1[i], t1[i]))
            o2.setTransform(fcl.Transform(q2[i], t2[i]))
            out[i] = fcl.collide(o1, o2, self._req, fcl.CollisionResult()) > 0
        self.calls += n
        return out


def boxes_intersect(c1: np.ndarray, yaw1: np.ndarray, hl1, hw1, c2: np.ndarray, yaw2: np.ndarray, hl2, hw2,
                    narrow: FclNarrowphase | None = None) -> np.ndarray:
    """Whether closed oriented boxes intersect (touching counts), pair arrays of length P; half sizes broadcast."""
    narrow = narrow or FclNarrowphase()
    p = len(yaw1)
    hl1, hw1 = np.broadcast_to(hl1, (p,)), np.broadcast_to(hw1, (p,))
    hl2, hw2 = np.broadcast_to(hl2, (p,)), np.broadcast_to(hw2, (p,))
    d = c2 - c1
    dist = np.hypot(d[:, 0], d[:, 1])
    out = dist < np.minimum(hl1, hw1) + np.minimum(hl2, hw2) - _MARGIN_M  # inscribed circles overlap: certain hit
    maybe = ~out & (dist <= np.hypot(hl1, hw1) + np.hypot(hl2, hw2) + _MARGIN_M)
    idx = np.nonzero(maybe)[0]
    if idx.size:
        # Separating-axis rejection on all four box axes (certain when the gap exceeds the margin).
        c, s = np.cos(yaw1[idx]), np.sin(yaw1[idx])
        dd = d[idx]
        rel = yaw2[idx] - yaw1[idx]
        cr, sr = np.abs(np.cos(rel)), np.abs(np.sin(rel))
        a1, b1, a2, b2 = hl1[idx], hw1[idx], hl2[idx], hw2[idx]
        along = np.abs(dd[:, 0] * c + dd[:, 1] * s)
        across = np.abs(-dd[:, 0] * s + dd[:, 1] * c)
        co2, si2 = np.cos(yaw2[idx]), np.sin(yaw2[idx])
        along2 = np.abs(dd[:, 0] * co2 + dd[:, 1] * si2)
        across2 = np.abs(-dd[:, 0] * si2 + dd[:, 1] * co2)
        sep = ((along > a1 + a2 * cr + b2 * sr + _MARGIN_M) | (across > b1 + a2 * sr + b2 * cr + _MARGIN_M)
               | (along2 > a2 + a1 * cr + b1 * sr + _MARGIN_M) | (across2 > b2 + a1 * sr + b1 * cr + _MARGIN_M))
        idx = idx[~sep]
    if idx.size:
        out[idx] = narrow.collide(c1[idx], yaw1[idx], 2 * hl1[idx], 2 * hw1[idx], c2[idx], yaw2[idx], 2 * hl2[idx],
                                  2 * hw2[idx])
    return out


@dataclass(frozen=True)
class AgentTracks:
    """Agents per 0.1 s frame in the scene frame (box centre). Invalid entries are never collided with.

    Attributes:
        center_xy: (F, N, 2); yaw: (F, N); half_length, half_width: (F, N); valid: (F, N) bool.
        is_agent_type: (N,) bool, vehicle/pedestrian/bicycle (NC 0) vs static object (NC 0.5).
        stopped: (N,) bool, NAVSIM's ``is_track_stopped`` on the first-seen object (static type or speed <= 0.05).
    """

    center_xy: np.ndarray
    yaw: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    valid: np.ndarray
    is_agent_type: np.ndarray
    stopped: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.valid.shape[1])

    @property
    def radius(self) -> np.ndarray:
        return np.hypot(self.half_length, self.half_width)


class WindowCuller:
    """Conservative broadphase over time windows: for each window of steps, the (candidate, agent) pairs whose
    swept centre boxes (expanded by both bounding radii) overlap; per step only those pairs get the circle test.

    ``ego_lo``/``ego_hi`` (K, S, 2) bound the ego box centres queried at step t; they are checked against agent frames
    ``t .. t + max_offset`` (TTC projections; NC: 0).
    """

    def __init__(self, ego_lo: np.ndarray, ego_hi: np.ndarray, ego_r: float, tracks: AgentTracks, steps: int,
                 max_offset: int = 0, window: int = 8):
        self.ego_r, self.tracks, self.window = ego_r, tracks, window
        self._radius = tracks.radius
        self.steps = max(0, min(steps, tracks.num_frames))
        self._pairs: list[tuple[np.ndarray, np.ndarray]] = []
        if self.steps == 0:
            return
        starts = np.arange(0, self.steps, window)
        emin = np.minimum.reduceat(ego_lo[:, :self.steps], starts, axis=1) - ego_r - _MARGIN_M  # (K, W, 2)
        emax = np.maximum.reduceat(ego_hi[:, :self.steps], starts, axis=1) + ego_r + _MARGIN_M
        big = 1e18
        rad = np.where(tracks.valid, tracks.radius, 0.0)
        lo_all = np.where(tracks.valid[..., None], tracks.center_xy, big)
        hi_all = np.where(tracks.valid[..., None], tracks.center_xy, -big)
        for w, w0 in enumerate(starts):
            fr = slice(w0, min(w0 + window, self.steps) + max_offset)
            r = rad[fr].max(0)
            amin = lo_all[fr].min(0) - r[:, None]
            amax = hi_all[fr].max(0) + r[:, None]
            ov = ((emin[:, w, None, 0] <= amax[None, :, 0]) & (emax[:, w, None, 0] >= amin[None, :, 0])
                  & (emin[:, w, None, 1] <= amax[None, :, 1]) & (emax[:, w, None, 1] >= amin[None, :, 1]))
            self._pairs.append(np.nonzero(ov))

    def pairs(self, t: int, ego_c: np.ndarray, frame: int, active: np.ndarray, allowed: np.ndarray,
              ego_v: np.ndarray | None = None, dt_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pairs (k, n) whose bounding circles touch, and their ego centres (P, 2).

        Ego centres are ``ego_c[k, t] + ego_v[k, t] * dt_s`` (TTC projection; ``ego_v`` None: no shift) against the
        agents at ``frame``; ``active`` (K,) and ``allowed`` (K, N) filter.
        """
        if t >= self.steps or frame >= self.tracks.num_frames:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros((0, 2))
        k, n = self._pairs[t // self.window]
        keep = active[k] & allowed[k, n] & self.tracks.valid[frame, n]
        k, n = k[keep], n[keep]
        c = ego_c[k, t] if ego_v is None else ego_c[k, t] + ego_v[k, t] * dt_s
        d = c - self.tracks.center_xy[frame, n]
        lim = self.ego_r + self._radius[frame, n] + _MARGIN_M
        keep = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= lim * lim
        return k[keep], n[keep], c[keep]


@dataclass
class CollisionResult:
    """Outputs of the NC loop, per candidate."""

    nc: np.ndarray  # (K,) {0, 0.5, 1}
    step: np.ndarray  # (K,) first at-fault step, inf = none
    agent: np.ndarray  # (K,) agent index of the first at-fault collision, -1 = none


def no_at_fault_collision(rear_xyh: np.ndarray, speed_mps: np.ndarray, ego_center: np.ndarray, ego_corners: np.ndarray,
                          ego_hl: float, ego_hw: float, tracks: AgentTracks, non_drivable: np.ndarray,
                          multiple_lanes: Callable[[np.ndarray, np.ndarray], np.ndarray],
                          narrow: FclNarrowphase) -> CollisionResult:
    """NAVSIM's ``_calculate_no_at_fault_collision`` for K candidates over S = 41 steps.

    ``rear_xyh`` (K, S, 3), ``speed_mps`` (K, S) = hypot(vx, vy), ``ego_center`` (K, S, 2), ``ego_corners``
    (K, S, 4, 2), ``non_drivable`` (K, S) bool; ``multiple_lanes(k, t)`` evaluates the MULTIPLE_LANES flag lazily for
    pair arrays (only lateral contacts need it).
    """
    kk, ss = speed_mps.shape
    nn = tracks.num_agents
    nc = np.ones(kk)
    step = np.full(kk, np.inf)
    agent = np.full(kk, -1, np.int64)
    allowed = np.ones((kk, nn), bool)  # False: on the ignore list, or nothing left to learn from this pair
    ego_r = float(np.hypot(ego_hl, ego_hw))
    yaw = rear_xyh[..., 2]
    culler = WindowCuller(ego_center, ego_center, ego_r, tracks, ss)
    for t in range(min(ss, tracks.num_frames)):
        # NC 0 is final: later contacts cannot change NC or the first step.
        k, n, ck = culler.pairs(t, ego_center, t, nc > 0.0, allowed)
        if k.size == 0:
            continue
        hit = boxes_intersect(ck, yaw[k, t], ego_hl, ego_hw, tracks.center_xy[t, n], tracks.yaw[t, n],
                              tracks.half_length[t, n], tracks.half_width[t, n], narrow)
        k, n = k[hit], n[hit]
        if k.size == 0:
            continue
        ego_stopped = speed_mps[k, t] <= STOPPED_SPEED_MPS
        track_stopped = tracks.stopped[n]
        ang = relative_angle_rad(rear_xyh[k, t, :2], yaw[k, t], tracks.center_xy[t, n])
        with np.errstate(invalid="ignore"):
            behind = ang > np.deg2rad(BEHIND_DEG)
        abox = box_corners(tracks.center_xy[t, n], tracks.yaw[t, n], tracks.half_length[t, n], tracks.half_width[t, n])
        front = segment_intersects_box(ego_corners[k, t, FL], ego_corners[k, t, FR], abox)
        at_fault = ~ego_stopped & (track_stopped | (~behind & front))
        lateral = ~ego_stopped & ~track_stopped & ~behind & ~front
        if lateral.any():
            li = np.nonzero(lateral)[0]
            bad = non_drivable[k[li], t] | multiple_lanes(k[li], np.full(li.size, t))
            at_fault[li[bad]] = True
        # Not at fault: onto the ignore list for the rest of NC.
        allowed[k[~at_fault], n[~at_fault]] = False
        if at_fault.any():
            fk, fn = k[at_fault], n[at_fault]
            val = np.where(tracks.is_agent_type[fn], 0.0, 0.5)
            # Lowest value first so that the recorded agent is the worst contact at the first at-fault step.
            order = np.lexsort((fn, val, fk))
            fk, fn, val = fk[order], fn[order], val[order]
            first = np.ones(fk.size, bool)
            first[1:] = fk[1:] != fk[:-1]
            uk, un, uv = fk[first], fn[first], val[first]
            new_first = ~np.isfinite(step[uk])
            agent[uk[new_first]] = un[new_first]
            step[uk] = np.minimum(step[uk], t)
            nc[uk] = np.minimum(nc[uk], uv)
            # An at-fault static contact repeats the same 0.5 later: nothing new to learn from that pair.
            allowed[fk, fn] = False
    return CollisionResult(nc=nc, step=step, agent=agent)


def time_to_collision(rear_xyh: np.ndarray, speed_mps: np.ndarray, ego_center: np.ndarray, ego_hl: float,
                      ego_hw: float, tracks: AgentTracks, num_steps: int, non_drivable: np.ndarray,
                      multiple_lanes: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      rear_in_intersection: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      narrow: FclNarrowphase) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's ``_calculate_ttc``: returns (ttc (K,) {0, 1}, first violating step (K,), inf = none).

    Ego steps ``0 .. num_steps-1`` (v1: 41, v2: 32); each ego box is translated (not rotated) by speed * dt along its
    heading for dt = 0, 0.3, 0.6, 0.9 s and checked against the agents at frame ``t + offset``.
    """
    kk, ss = speed_mps.shape
    nn = tracks.num_agents
    ttc = np.ones(kk)
    step = np.full(kk, np.inf)
    allowed = np.ones((kk, nn), bool)
    ego_r = float(np.hypot(ego_hl, ego_hw))
    yaw = rear_xyh[..., 2]
    dir_xy = np.stack([np.cos(yaw) * speed_mps, np.sin(yaw) * speed_mps], -1)  # (K, S, 2) m/s
    ahead_rad, behind_rad = np.deg2rad(AHEAD_DEG), np.deg2rad(BEHIND_DEG)
    steps = min(num_steps, ss)
    # The projection is linear in the offset: the box spanned by offsets 0 and max bounds all of them.
    far = ego_center[:, :steps] + dir_xy[:, :steps] * (max(TTC_OFFSETS) * 0.1)
    culler = WindowCuller(np.minimum(ego_center[:, :steps], far), np.maximum(ego_center[:, :steps], far), ego_r,
                          tracks, steps, max(TTC_OFFSETS))
    for t in range(steps):
        moving = speed_mps[:, t] >= TTC_STOPPED_SPEED_MPS
        for off in TTC_OFFSETS:
            f = t + off
            if f >= tracks.num_frames:
                continue
            k, n, ck = culler.pairs(t, ego_center, f, moving & (ttc > 0.0), allowed, dir_xy, off * 0.1)
            if k.size == 0:
                continue
            hit = boxes_intersect(ck, yaw[k, t], ego_hl, ego_hw, tracks.center_xy[f, n], tracks.yaw[f, n],
                                  tracks.half_length[f, n], tracks.half_width[f, n], narrow)
            k, n = k[hit], n[hit]
            if k.size == 0:
                continue
            ang = relative_angle_rad(rear_xyh[k, t, :2], yaw[k, t], tracks.center_xy[f, n])
            with np.errstate(invalid="ignore"):
                ahead = ang < ahead_rad
                behind = ang > behind_rad
            viol = ahead.copy()
            rest = np.nonzero(~ahead & ~behind)[0]
            if rest.size:
                tt = np.full(rest.size, t)
                area = non_drivable[k[rest], t] | multiple_lanes(k[rest], tt) | rear_in_intersection(k[rest], tt)
                viol[rest[area]] = True
            allowed[k[~viol], n[~viol]] = False
            vk = np.unique(k[viol])
            ttc[vk] = 0.0
            step[vk] = np.minimum(step[vk], t)
    return ttc, step
