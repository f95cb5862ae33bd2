"""Evaluate simulated ego states against a scene context: every factor but EP's normalisation, then aggregation.

Both the scorer (:mod:`pipeline.pdm.score`) and the PDM-Closed-style reference planner (:mod:`pipeline.pdm.reference`)
evaluate through here, which keeps the dependency order ``context`` ← ``evaluate`` ← ``reference`` ← ``score``.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.pdm.collision import FclNarrowphase, no_at_fault_collision, time_to_collision
from pipeline.pdm.context import SceneContext
from pipeline.pdm.geometry import box_corners, rear_axle_to_center
from pipeline.pdm.metrics import (
    comfort,
    driving_direction,
    history_comfort,
    lane_keeping,
    normalised_progress,
    raw_progress,
)
from pipeline.pdm.simulate import StateCol


class _EgoAreas:
    """NAVSIM's ego-area flags for simulated boxes; MULTIPLE_LANES and the rear-axle intersection test are lazy,
    because only lateral contacts and TTC conflicts need them."""

    def __init__(self, ctx: SceneContext, rear_xyh: np.ndarray, center: np.ndarray, corners: np.ndarray):
        self.ctx, self.rear, self.center, self.corners = ctx, rear_xyh, center, corners
        g = ctx.grid
        self.non_drivable = ~g.in_any(corners[..., 0], corners[..., 1], ctx.drivable).all(axis=-1)  # (K, S)
        self.oncoming = ~g.in_any(center[..., 0], center[..., 1], ctx.route_lanes)

    def multiple_lanes(self, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        """MULTIPLE_LANES for pair arrays: > 1 lane holds a corner and no lane holds all four."""
        if k.size == 0 or not self.ctx.lanes.any():
            return np.zeros(k.size, bool)
        pts = self.corners[k, t].reshape(-1, 2)
        pt, lane = self.ctx.grid.memberships(pts[:, 0], pts[:, 1], self.ctx.lanes)
        box = pt // 4
        key = np.unique(box * self.ctx.polys.num + lane)  # (box, lane) with >= 1 corner
        ub = key // self.ctx.polys.num
        n_lanes = np.bincount(ub, minlength=k.size)
        cnt = np.bincount(box * self.ctx.polys.num + lane)  # corners per (box, lane)
        full = np.zeros(k.size, bool)
        fk = np.nonzero(cnt == 4)[0] // self.ctx.polys.num
        full[fk] = True
        return (n_lanes > 1) & ~full

    def rear_in_intersection(self, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        p = self.rear[k, t, :2]
        return self.ctx.grid.in_any(p[:, 0], p[:, 1], self.ctx.intersections)

    def center_in_intersection(self) -> np.ndarray:
        return self.ctx.grid.in_any(self.center[..., 0], self.center[..., 1], self.ctx.intersections)


def evaluate_states(ctx: SceneContext, states: np.ndarray, timings: dict | None = None) -> dict:
    """All factors for simulated states (K, 41, 11) except EP normalisation; returns a dict of (K,) arrays.

    ``multiplier`` is the product of the mode's multiplicative metrics that masks progress (v1: NC*DAC, v2:
    NC*DAC*DDC*TLC).
    """
    timings = {} if timings is None else timings
    ego = ctx.ego
    hl, hw = ego.length_m / 2, ego.width_m / 2
    t0 = time.perf_counter()
    rear = states[..., :3]
    yaw = rear[..., 2]
    center = rear_axle_to_center(rear[..., :2], yaw, ego.rear_axle_to_center_m)
    corners = box_corners(center, yaw, hl, hw)
    areas = _EgoAreas(ctx, rear, center, corners)
    dac = np.where(areas.non_drivable.any(axis=1), 0.0, 1.0)
    off = areas.non_drivable.any(axis=1)
    dac_step = np.where(off, np.argmax(areas.non_drivable, axis=1).astype(np.float64), np.inf)
    in_inter = areas.center_in_intersection() if ctx.mode == "v2" else None
    oncoming = areas.oncoming & ~in_inter if ctx.mode == "v2" else areas.oncoming
    ddc = driving_direction(center, oncoming)
    prog = raw_progress(ctx.centerline, center)
    t1 = time.perf_counter()
    timings["map"] = timings.get("map", 0.0) + (t1 - t0)

    speed = np.hypot(states[..., StateCol.VX], states[..., StateCol.VY])
    narrow = FclNarrowphase()
    col = no_at_fault_collision(rear, speed, center, corners, hl, hw, ctx.tracks, areas.non_drivable,
                                areas.multiple_lanes, narrow)
    t2 = time.perf_counter()
    timings["collision"] = timings.get("collision", 0.0) + (t2 - t1)
    ttc, ttc_step = time_to_collision(rear, speed, center, hl, hw, ctx.tracks, ctx.ttc_steps, areas.non_drivable,
                                      areas.multiple_lanes, areas.rear_in_intersection, narrow)
    t3 = time.perf_counter()
    timings["ttc"] = timings.get("ttc", 0.0) + (t3 - t2)
    timings["fcl_calls"] = timings.get("fcl_calls", 0) + narrow.calls

    c = np.where(comfort(states).all(axis=1), 1.0, 0.0)
    kk = states.shape[0]
    nan = np.full(kk, np.nan)
    out = dict(nc=col.nc, dac=dac, ddc=ddc, ttc=ttc, c=c, progress_raw_m=prog, collision_step=col.step,
               ttc_step=ttc_step, collision_agent=col.agent, dac_step=dac_step, tlc=nan, lk=nan, hc=nan)
    if ctx.mode == "v1":
        out["multiplier"] = col.nc * dac
    else:
        out["tlc"] = np.ones(kk)  # no traffic-light data in plain scenes: nothing can be run (documented)
        out["lk"] = lane_keeping(ctx.centerline, center, in_inter)
        out["hc"] = (np.where(history_comfort(ctx.ego_history, states), 1.0, 0.0) if ctx.ego_history is not None
                     else np.ones(kk))
        out["multiplier"] = col.nc * dac * ddc * out["tlc"]
    timings["metrics"] = timings.get("metrics", 0.0) + (time.perf_counter() - t3)
    return out


def aggregate(ctx: SceneContext, ev: dict, masked_ref: float) -> dict:
    mult = ev["multiplier"]
    masked = ev["progress_raw_m"] * mult
    ep = normalised_progress(ev["progress_raw_m"], masked, mult, masked_ref, ctx.mode)
    if ctx.mode == "v1":
        pdms = ev["nc"] * ev["dac"] * (5 * ep + 5 * ev["ttc"] + 2 * ev["c"]) / 12.0
        epdms = pdms
    else:
        pdms = mult * (5 * ep + 5 * ev["ttc"] + 2 * ev["lk"] + 2 * ev["hc"]) / 14.0
        epdms = pdms
    return dict(ep=ep, pdms=pdms, epdms=epdms)
