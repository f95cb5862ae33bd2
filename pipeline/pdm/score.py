"""Score K candidate trajectories of one scene with NAVSIM PDM Score semantics (v1.1 PDMS or v2 EPDMS without EC).

Public entry points: :func:`score` (vectorised over candidates) and :func:`score_scene_file` (plain-array scene file
in, one array per label out; backs ``dawam-pipeline score-scene``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from pipeline.pdm.collision import FclNarrowphase, no_at_fault_collision, time_to_collision
from pipeline.pdm.context import SIM_TIMES_S, SceneContext, build_context
from pipeline.pdm.geometry import box_corners, rear_axle_to_center
from pipeline.pdm.metrics import (comfort, driving_direction, history_comfort, lane_keeping, normalised_progress,
                                  raw_progress)
from pipeline.pdm.simulate import StateCol, resample_poses, simulate
from pipeline.types import FUTURE_DT_S, PlainScene


class LabelCol(IntEnum):
    """Columns of :meth:`Labels.matrix`. The first seven are NAVSIM v1.1's PDMS columns; TLC, LK, HC (v2 extras) are
    appended after them and are NaN in v1 mode. In v2 mode the PDMS column holds EPDMS without EC."""

    NC = 0
    DAC = 1
    DDC = 2
    EP = 3
    TTC = 4
    C = 5
    PDMS = 6
    TLC = 7
    LK = 8
    HC = 9


@dataclass(frozen=True)
class Labels:
    """Per-candidate labels, arrays of shape (K,) in candidate order.

    ``collision_step``/``ttc_step``/``dac_step`` are the first 0.1 s step of an at-fault collision / TTC violation /
    off-road corner (inf = none); ``collision_agent`` indexes the scene's agents (-1 = none). In v1 mode ``tlc``,
    ``lk``, ``hc`` are NaN and ``epdms`` equals ``pdms``; in v2 mode ``pdms`` is EPDMS without EC (= ``epdms``).
    ``timings_s`` holds the wall time per stage of the call that produced them.
    """

    mode: str
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    c: np.ndarray
    pdms: np.ndarray
    progress_raw_m: np.ndarray
    collision_step: np.ndarray
    ttc_step: np.ndarray
    collision_agent: np.ndarray
    dac_step: np.ndarray
    tlc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    epdms: np.ndarray
    timings_s: dict = field(default_factory=dict, compare=False)

    def matrix(self, dtype=np.float32) -> np.ndarray:
        """(K, len(LabelCol)) in :class:`LabelCol` order."""
        cols = [self.nc, self.dac, self.ddc, self.ep, self.ttc, self.c, self.pdms, self.tlc, self.lk, self.hc]
        return np.stack(cols, axis=1).astype(dtype)

    def __len__(self) -> int:
        return int(self.nc.shape[0])


# ------------------------------------------------------------------------------------------------------ ego areas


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


def _aggregate(ctx: SceneContext, ev: dict, masked_ref: float) -> dict:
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


def candidate_times_s(num_poses: int, dt_s: float) -> np.ndarray:
    return dt_s * np.arange(1, num_poses + 1)


def score(ctx: SceneContext, candidates: np.ndarray, *, dt_s: float = FUTURE_DT_S) -> Labels:
    """Label K candidates (K, T, 3) of rear-axle poses ``x, y, heading`` in the t0 rear-axle frame at ``dt_s``
    spacing (t = dt_s .. T*dt_s; default 8 poses at 0.5 s; e.g. 40 poses at 0.1 s also work).

    Each candidate is resampled to 41 states at 0.1 s (holding its last pose past its end), simulated from the logged
    t0 state with the LQR tracker + bicycle model, scored, and its EP normalised pairwise against the scene reference.
    """
    cand = np.asarray(candidates, np.float64)
    if cand.ndim == 2 and cand.shape[1] == 3:
        cand = cand[None]  # a single trajectory
    if cand.ndim != 3 or cand.shape[2] != 3 or cand.shape[1] < 1:
        raise ValueError(f"candidates must be (K, T, 3) poses, got shape {cand.shape}")
    if not np.all(np.isfinite(cand)):
        raise ValueError("candidates contain non-finite values")
    if ctx.reference is None:
        raise ValueError("SceneContext has no reference; build it with build_context()")
    timings: dict = {}
    t0 = time.perf_counter()
    kk, tt, _ = cand.shape
    if kk == 0:
        e = np.zeros(0)
        return Labels(mode=ctx.mode, nc=e, dac=e, ddc=e, ep=e, ttc=e, c=e, pdms=e, progress_raw_m=e,
                      collision_step=e, ttc_step=e, collision_agent=np.zeros(0, np.int64), dac_step=e, tlc=e, lk=e,
                      hc=e, epdms=e)
    poses = np.concatenate([np.zeros((kk, 1, 3)), cand], axis=1)
    times = np.concatenate([[0.0], candidate_times_s(tt, dt_s)])
    ref_xyh = resample_poses(poses, times, SIM_TIMES_S)
    states = simulate(ref_xyh, ctx.init_state, ctx.ego)
    timings["simulation"] = time.perf_counter() - t0
    ev = evaluate_states(ctx, states, timings)
    agg = _aggregate(ctx, ev, ctx.reference.masked_progress_m)
    timings["total"] = time.perf_counter() - t0
    return Labels(mode=ctx.mode, nc=ev["nc"], dac=ev["dac"], ddc=ev["ddc"], ep=agg["ep"], ttc=ev["ttc"], c=ev["c"],
                  pdms=agg["pdms"], progress_raw_m=ev["progress_raw_m"], collision_step=ev["collision_step"],
                  ttc_step=ev["ttc_step"], collision_agent=ev["collision_agent"], dac_step=ev["dac_step"],
                  tlc=ev["tlc"], lk=ev["lk"], hc=ev["hc"], epdms=agg["epdms"], timings_s=timings)


SCORE_FILE_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "c", "pdms", "progress_raw_m", "collision_step", "ttc_step")


def score_scene_file(scene_npz: Path, candidates: np.ndarray | None = None, mode: str = "v1",
                     out_npz: Path | None = None) -> Labels:
    """Score a plain-array scene file (the golden ``straight_scene.npz`` format, docs/labels.md).

    ``candidates`` None: the file's ``candidates`` key. The reference is the file's ``ref_poses``/``ref_times`` when
    present, else the built-in PDM-Closed-style planner. Writes one array per label (``SCORE_FILE_KEYS``, plus
    ``collision_agent``/``dac_step`` and, in v2, ``tlc``/``lk``/``hc``/``epdms``) to ``out_npz`` when given.
    """
    scene_npz = Path(scene_npz)
    with np.load(scene_npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    scene = PlainScene.from_arrays(arrays, source=str(scene_npz))
    if candidates is None:
        if "candidates" not in arrays:
            raise ValueError(f"{scene_npz}: no 'candidates' key and no candidates given")
        candidates = arrays["candidates"]
    ref_p = arrays.get("ref_poses")
    ref_t = arrays.get("ref_times")
    ctx = build_context(scene, mode=mode, reference_poses=ref_p, reference_times_s=ref_t, source=str(scene_npz))
    labels = score(ctx, candidates)
    if out_npz is not None:
        _write_npz(Path(out_npz), labels)
    return labels


def _write_npz(path: Path, labels: Labels) -> None:
    import io

    from pipeline.common import atomic_write_bytes

    data = {k: getattr(labels, k) for k in SCORE_FILE_KEYS}
    data["collision_agent"] = labels.collision_agent
    data["dac_step"] = labels.dac_step
    if labels.mode == "v2":
        for k in ("tlc", "lk", "hc", "epdms"):
            data[k] = getattr(labels, k)
    data["mode"] = np.array(labels.mode)
    buf = io.BytesIO()
    np.savez(buf, **data)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
