"""Evaluate simulated ego states against a scene context: every factor but EP's normalisation, then aggregation.

Both the scorer (:mod:`pipeline.pdm.score`) and the PDM-Closed reference planner (:mod:`pipeline.pdm.reference`)
evaluate through here, which keeps the dependency order ``context`` ← ``evaluate`` ← ``reference`` ← ``score``.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.pdm.collision import FclNarrowphase, cluster_order, no_at_fault_collision, time_to_collision
from pipeline.pdm.context import SceneContext
from pipeline.pdm.geometry import EgoBoxes, boxes_intersect_polygon
from pipeline.pdm.kernels import box_corner_points
from pipeline.pdm.labels import PDMS_V1_WEIGHTS
from pipeline.pdm.metrics import (
    comfort,
    driving_direction,
    history_comfort,
    lane_keeping,
    normalised_progress,
    raw_progress,
)


class _EgoAreas:
    """NAVSIM's ego-area flags for simulated boxes; MULTIPLE_LANES and the rear-axle intersection test are lazy,
    because only lateral contacts and TTC conflicts need them."""

    def __init__(self, ctx: SceneContext, boxes: EgoBoxes, blocks: list[tuple[int, int]]):
        self.ctx, self.boxes = ctx, boxes
        g = ctx.grid
        kk, ss = boxes.cx.shape
        self.non_drivable = np.empty((kk, ss), bool)  # (K, S)
        self.oncoming = np.empty((kk, ss), bool)
        for b0, b1 in blocks:
            blk = boxes.rows(b0, b1)
            px, py = box_corner_points(blk.cx.ravel(), blk.cy.ravel(), blk.cos.ravel(), blk.sin.ravel(),
                                       boxes.half_length, boxes.half_width)  # (4, B * S): FL, RL, RR, FR
            inside = g.in_any(px, py, ctx.drivable)
            self.non_drivable[b0:b1] = ~(inside[0] & inside[1] & inside[2] & inside[3]).reshape(b1 - b0, ss)
            self.oncoming[b0:b1] = ~g.in_any(blk.cx, blk.cy, ctx.route_lanes)

    def multiple_lanes(self, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        """MULTIPLE_LANES for pair arrays: > 1 lane holds a corner and no lane holds all four."""
        if k.size == 0 or not self.ctx.lanes.any():
            return np.zeros(k.size, bool)
        pts = self.boxes.corners_at(k, t).reshape(-1, 2)
        m = self.ctx.polys.num
        pt, lane = self.ctx.grid.memberships(pts[:, 0], pts[:, 1], self.ctx.lanes)
        box = pt // 4
        key = np.unique(box * m + lane)  # (box, lane) with >= 1 corner
        n_lanes = np.bincount(key // m, minlength=k.size)
        cnt = np.bincount(box * m + lane)  # corners per (box, lane)
        full = np.zeros(k.size, bool)
        full[np.nonzero(cnt == 4)[0] // m] = True
        return (n_lanes > 1) & ~full

    def rear_in_intersection(self, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.ctx.grid.in_any(self.boxes.x[k, t], self.boxes.y[k, t], self.ctx.intersections)

    def center_in_intersection(self, blocks: list[tuple[int, int]]) -> np.ndarray:
        out = np.empty(self.boxes.cx.shape, bool)
        for b0, b1 in blocks:
            out[b0:b1] = self.ctx.grid.in_any(self.boxes.cx[b0:b1], self.boxes.cy[b0:b1], self.ctx.intersections)
        return out


EVAL_BLOCK = 1024  # candidates per pass of the per-candidate stages: their (B, S) temporaries stay small


def _blocks(kk: int, block: int, min_rows: int = 64) -> list[tuple[int, int]]:
    """[start, stop) blocks of at most ``block`` rows; a last block shorter than ``min_rows`` joins the previous (so
    every matrix product sees >= 64 rows whenever K does, where BLAS rounding does not depend on the batch)."""
    starts = list(range(0, kk, max(block, 1)))
    if len(starts) > 1 and kk - starts[-1] < min_rows:
        starts.pop()
    bounds = starts + [kk]
    return list(zip(bounds[:-1], bounds[1:]))


def _ego_boxes(states: np.ndarray, ctx: SceneContext, blocks: list[tuple[int, int]]) -> EgoBoxes:
    """:meth:`EgoBoxes.from_states`, filled block by block (same arithmetic)."""
    ego = ctx.ego
    x, y, yaw = (np.ascontiguousarray(states[..., i]) for i in range(3))
    kk, ss = x.shape
    c, s, cx, cy, speed = (np.empty((kk, ss)) for _ in range(5))
    r = ego.rear_axle_to_center_m
    for b0, b1 in blocks:
        np.cos(yaw[b0:b1], out=c[b0:b1])
        np.sin(yaw[b0:b1], out=s[b0:b1])
        np.add(x[b0:b1], r * c[b0:b1], out=cx[b0:b1])
        np.add(y[b0:b1], r * s[b0:b1], out=cy[b0:b1])
        np.hypot(states[b0:b1, :, 3], states[b0:b1, :, 4], out=speed[b0:b1])
    return EgoBoxes(x, y, yaw, c, s, cx, cy, speed, ego.length_m / 2, ego.width_m / 2)


def eval_blocks(kk: int, block: int | None = None) -> list[tuple[int, int]]:
    """The blocks :func:`evaluate_states` uses for K candidates (default size :data:`EVAL_BLOCK`)."""
    return _blocks(kk, EVAL_BLOCK if block is None else block)


def evaluate_states(ctx: SceneContext, states: np.ndarray, timings: dict | None = None,
                    block: int | None = None, blocks: list[tuple[int, int]] | None = None) -> dict:
    """All factors for simulated states (K, 41, 11) except EP normalisation; returns a dict of (K,) arrays.

    ``multiplier`` is the product of the mode's multiplicative metrics that masks progress (v1: NC*DAC, v2:
    NC*DAC*DDC*TLC). The per-candidate stages (map areas, DDC, progress, comfort, LK, HC) run in blocks of
    ``block`` candidates (or the given ``blocks``, covering all rows in order: comfort's matrix products see exactly
    one block's rows); NC and TTC see all candidates at once.
    """
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    kk, ss = states.shape[:2]
    blocks = eval_blocks(kk, block) if blocks is None else blocks
    boxes = _ego_boxes(states, ctx, blocks)
    areas = _EgoAreas(ctx, boxes, blocks)
    v2 = ctx.mode == "v2"
    in_inter = areas.center_in_intersection(blocks) if v2 else None
    ddc, prog = np.empty(kk), np.empty(kk)
    for b0, b1 in blocks:
        blk = slice(b0, b1)
        oncoming = areas.oncoming[blk] & ~in_inter[blk] if v2 else areas.oncoming[blk]
        ddc[blk] = driving_direction(boxes.cx[blk], boxes.cy[blk], oncoming)
        # box centre at t0 and at 4 s
        ends = np.stack([boxes.cx[blk][:, [0, -1]], boxes.cy[blk][:, [0, -1]]], -1)
        prog[blk] = raw_progress(ctx.centerline, ends)
    off = areas.non_drivable.any(axis=1)
    dac = np.where(off, 0.0, 1.0)
    dac_step = np.where(off, np.argmax(areas.non_drivable, axis=1).astype(np.float64), np.inf)
    t1 = time.perf_counter()
    timings["map"] = timings.get("map", 0.0) + (t1 - t0)

    narrow = FclNarrowphase()
    order = cluster_order(boxes)  # the broadphase's candidate order, shared by NC and TTC
    col = no_at_fault_collision(boxes, ctx.tracks, areas.non_drivable, areas.multiple_lanes, narrow, order)
    t2 = time.perf_counter()
    timings["collision"] = timings.get("collision", 0.0) + (t2 - t1)
    ttc, ttc_step, ttc_agent = time_to_collision(boxes, ctx.tracks, ctx.ttc_steps, areas.non_drivable,
                                                 areas.multiple_lanes, areas.rear_in_intersection, narrow, order)
    t3 = time.perf_counter()
    timings["ttc"] = timings.get("ttc", 0.0) + (t3 - t2)
    timings["fcl_calls"] = timings.get("fcl_calls", 0) + narrow.calls

    c = np.empty(kk)
    lk, hc = (np.empty(kk), np.empty(kk)) if v2 else (None, None)
    for b0, b1 in blocks:
        blk = slice(b0, b1)
        c[blk] = np.where(comfort(states[blk]).all(axis=1), 1.0, 0.0)
        if v2:
            lk[blk] = lane_keeping(ctx.centerline, np.stack([boxes.cx[blk], boxes.cy[blk]], -1), in_inter[blk])
            hc[blk] = (np.where(history_comfort(ctx.ego_history, states[blk]), 1.0, 0.0)
                       if ctx.ego_history is not None else 1.0)
    nan = np.full(kk, np.nan)
    out = dict(nc=col.nc, dac=dac, ddc=ddc, ttc=ttc, c=c, progress_raw_m=prog, collision_step=col.step,
               ttc_step=ttc_step, collision_agent=col.agent, ttc_agent=ttc_agent, dac_step=dac_step, tlc=nan, lk=nan,
               hc=nan)
    if not v2:
        out["multiplier"] = col.nc * dac
    else:
        out["tlc"] = traffic_light_compliance(ctx, boxes)
        out["lk"], out["hc"] = lk, hc
        out["multiplier"] = col.nc * dac * ddc * out["tlc"]
    timings["metrics"] = timings.get("metrics", 0.0) + (time.perf_counter() - t3)
    return out


def traffic_light_compliance(ctx: SceneContext, boxes: EgoBoxes) -> np.ndarray:
    """(K,) TLC (v2): 0 when at some step 0..40 the ego box intersects the polygon of a lane connector that is red at
    that step (NAVSIM's red-light pseudo-objects: whole on-route connector polygons; no speed or stop-line logic)."""
    kk, ss = boxes.cx.shape
    tlc = np.ones(kk)
    for ring, on in zip(ctx.red_light_rings, ctx.red_light_on.T):
        steps = np.flatnonzero(on[:ss])
        if not steps.size:
            continue
        k, t = np.nonzero(np.ones((kk, steps.size), bool))
        hit = boxes_intersect_polygon(boxes.corners_at(k, steps[t]), ring)
        tlc[np.unique(k[hit])] = 0.0
    return tlc


def aggregate(ctx: SceneContext, ev: dict, masked_ref: float) -> dict:
    mult = ev["multiplier"]
    masked = ev["progress_raw_m"] * mult
    ep = normalised_progress(ev["progress_raw_m"], masked, mult, masked_ref, ctx.mode)
    if ctx.mode == "v1":
        w = PDMS_V1_WEIGHTS
        pdms = ev["nc"] * ev["dac"] * (w["EP"] * ep + w["TTC"] * ev["ttc"] + w["C"] * ev["c"]) / sum(w.values())
        epdms = pdms
    else:
        pdms = mult * (5 * ep + 5 * ev["ttc"] + 2 * ev["lk"] + 2 * ev["hc"]) / 14.0
        epdms = pdms
    return dict(ep=ep, pdms=pdms, epdms=epdms)
