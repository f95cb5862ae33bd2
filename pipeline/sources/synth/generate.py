"""Synthetic driving logs: a procedural map, simulated traffic, an expert ego and (optionally) a rendered camera.

:func:`generate_log` is deterministic from ``(seed, index)``: every random choice comes from
``np.random.default_rng([seed, index])``. The scenario type cycles through :attr:`SynthConfig.scenarios` with a
seed-dependent offset so that any ``len(scenarios)`` consecutive indices cover every type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dawam_core.config import field_help
from dawam_core.se2 import wrap_angle
from pipeline.geometry import polyline_arclength
from pipeline.sources.synth.expert import Expert, ExpertPlan, initial_path
from pipeline.sources.synth.maps import (
    SynthMap,
    build_curve_map,
    build_intersection_map,
    build_straight_map,
    to_map_data,
    transform_xy,
)
from pipeline.sources.synth.traffic import Entity, Kind, Path, PedState, Traffic, lane_path, path_from_xy, route_from
from pipeline.types import PACIFICA, AgentCol, AgentFrames, DrivingCommand, LogSegment

SCENARIOS: tuple[str, ...] = ("straight", "lane_change", "curve", "turn_left", "turn_right", "junction_straight",
                              "stop_behind", "ped_crossing")
T_START_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True, kw_only=True)
class SynthConfig:
    """Synthetic log generation (``dawam-pipeline synth``)."""

    duration_s: float = field_help("log length in seconds", default=20.0)
    hz: int = field_help("pose, annotation, command and camera rate", default=10)
    image_width: int = field_help("front camera width, pixels", default=512)
    image_height: int = field_help("front camera height, pixels", default=256)
    jpeg_quality: int = field_help("JPEG quality of the camera frames (1-100)", default=90)
    camera: bool = field_help("render the front camera", default=True)
    scenarios: tuple[str, ...] = field_help(f"scenario types to cycle through, from {list(SCENARIOS)}",
                                            default=SCENARIOS)
    vehicle_spacing_m: float = field_help("mean extra gap between spawned vehicles in a lane (larger = less "
                                          "traffic)", default=35.0)
    parked_fraction: float = field_help("fraction of parking slots holding a parked car", default=0.6)
    pedestrians_per_crosswalk: float = field_help("mean number of pedestrians waiting at each crosswalk",
                                                  default=1.5)
    cyclist_prob: float = field_help("probability of a cyclist in each outer lane", default=0.4)
    cone_prob: float = field_help("probability of a group of traffic cones on each parking strip", default=0.5)
    ego_speed_min_mps: float = field_help("lowest expert cruise speed", default=5.0)
    ego_speed_max_mps: float = field_help("highest expert cruise speed", default=15.0)
    spawn_radius_m: float = field_help("agents are spawned within this distance of the ego start", default=170.0)
    command_lookahead_m: float = field_help("a turn or lane change within this distance gives LEFT/RIGHT",
                                            default=25.0)

    def __post_init__(self) -> None:
        if not self.duration_s > 0.5:
            raise ValueError(f"duration_s must be > 0.5, got {self.duration_s}")
        if not 1 <= self.hz <= 50:
            raise ValueError(f"hz must be in 1..50, got {self.hz}")
        if self.image_width < 16 or self.image_height < 16:
            raise ValueError(f"image size must be at least 16x16, got {self.image_width}x{self.image_height}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        bad = [s for s in self.scenarios if s not in SCENARIOS]
        if bad or not self.scenarios:
            raise ValueError(f"scenarios: unknown {bad} (choose from {list(SCENARIOS)})")
        if not 0 < self.ego_speed_min_mps <= self.ego_speed_max_mps:
            raise ValueError("need 0 < ego_speed_min_mps <= ego_speed_max_mps")
        if self.vehicle_spacing_m <= 0:
            raise ValueError("vehicle_spacing_m must be > 0")


def scenario_for(seed: int, index: int, cfg: SynthConfig) -> str:
    offset = int(np.random.default_rng(seed).integers(len(cfg.scenarios)))
    return cfg.scenarios[(index + offset) % len(cfg.scenarios)]


# --------------------------------------------------------------------------------------------------- population


class _Occupancy:
    """Occupied station intervals per lane or strip, so spawned objects do not overlap."""

    def __init__(self) -> None:
        self.iv: dict[str, list[tuple[float, float]]] = {}

    def free(self, key: str, lo: float, hi: float) -> bool:
        return all(hi <= a or lo >= b for a, b in self.iv.get(key, []))

    def take(self, key: str, lo: float, hi: float) -> None:
        self.iv.setdefault(key, []).append((lo, hi))


def _vehicle_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    if rng.random() < 0.8:
        return float(rng.uniform(4.2, 5.1)), float(rng.uniform(1.75, 2.0)), float(rng.uniform(1.4, 1.8))
    return float(rng.uniform(6.0, 9.0)), float(rng.uniform(2.3, 2.5)), float(rng.uniform(2.6, 3.3))


def _lane_xy_at(sm: SynthMap, lane_id: str, s_m: float) -> np.ndarray:
    c = sm.lanes[lane_id].center
    s = polyline_arclength(c)
    return np.array([np.interp(s_m, s, c[:, 0]), np.interp(s_m, s, c[:, 1])])


def _spawn_vehicles(rng: np.random.Generator, sm: SynthMap, cfg: SynthConfig, occ: _Occupancy, ego_xy: np.ndarray,
                    speed_limit: float, out: list[Entity]) -> None:
    for lid, lp in sm.lanes.items():
        if lp.is_intersection:
            continue
        length = float(polyline_arclength(lp.center)[-1])
        s = float(rng.uniform(2.0, cfg.vehicle_spacing_m))
        while s < length - 10.0:
            dims = _vehicle_dims(rng)
            lo, hi = s - dims[0] / 2 - 1.0, s + dims[0] / 2 + 1.0
            if np.linalg.norm(_lane_xy_at(sm, lid, s) - ego_xy) < cfg.spawn_radius_m and occ.free(lid, lo, hi):
                occ.take(lid, lo, hi)
                route = route_from(sm, lid, rng)
                path = lane_path(sm, route, start_s_m=s)
                v_des = float(speed_limit * rng.uniform(0.75, 1.1))
                out.append(Entity(track_id="", category="vehicle", kind=Kind.VEHICLE, length_m=dims[0],
                                  width_m=dims[1], height_m=dims[2], path=path, v_des_mps=v_des,
                                  v_mps=v_des * float(rng.uniform(0.5, 0.9)), headway_s=float(rng.uniform(1.1, 1.7)),
                                  a_max_mps2=float(rng.uniform(1.2, 2.0))))
            s = hi + 6.0 + float(rng.exponential(cfg.vehicle_spacing_m))


def _spawn_cyclists(rng: np.random.Generator, sm: SynthMap, cfg: SynthConfig, occ: _Occupancy, ego_xy: np.ndarray,
                    out: list[Entity]) -> None:
    for lid, lp in sm.lanes.items():
        if lp.is_intersection or lp.right_neighbor or rng.random() >= cfg.cyclist_prob:
            continue
        length = float(polyline_arclength(lp.center)[-1])
        for _ in range(4):  # a few tries for a free, nearby spot
            s = float(rng.uniform(5.0, length - 30.0))
            if np.linalg.norm(_lane_xy_at(sm, lid, s) - ego_xy) < 0.6 * cfg.spawn_radius_m and occ.free(
                    lid, s - 4.0, s + 4.0):
                occ.take(lid, s - 4.0, s + 4.0)
                route = route_from(sm, lid, rng, movement="straight")
                path = lane_path(sm, route, start_s_m=s, lateral_offset_m=-(sm.lane_w_m / 2 - 0.75))
                v = float(rng.uniform(3.5, 6.0))
                out.append(Entity(track_id="", category="bicycle", kind=Kind.VEHICLE, length_m=1.8, width_m=0.65,
                                  height_m=1.7, path=path, v_des_mps=v, v_mps=v, headway_s=1.0, min_gap_m=1.5,
                                  a_max_mps2=1.0))
                break


def _strip_pose(center: np.ndarray, s_m: float) -> tuple[np.ndarray, float]:
    s = polyline_arclength(center)
    xy = np.array([np.interp(s_m, s, center[:, 0]), np.interp(s_m, s, center[:, 1])])
    k = int(np.clip(np.searchsorted(s, s_m) - 1, 0, len(center) - 2))
    d = center[k + 1] - center[k]
    return xy, float(np.arctan2(d[1], d[0]))


def _spawn_parked_and_cones(rng: np.random.Generator, sm: SynthMap, cfg: SynthConfig, ego_xy: np.ndarray,
                            out: list[Entity]) -> None:
    for k, strip in enumerate(sm.parking):
        length = float(polyline_arclength(strip.center)[-1])
        occ = _Occupancy()
        for a, b in strip.barred_s:
            occ.take("p", a, b)
        if rng.random() < cfg.cone_prob:  # a short row of cones closing part of the strip
            s0 = float(rng.uniform(10.0, length - 20.0))
            xy0, _ = _strip_pose(strip.center, s0)
            if np.linalg.norm(xy0 - ego_xy) < cfg.spawn_radius_m and occ.free("p", s0 - 1, s0 + 10):
                occ.take("p", s0 - 1.0, s0 + 10.0)
                for c in range(int(rng.integers(3, 6))):
                    xy, yaw = _strip_pose(strip.center, s0 + 2.0 * c)
                    out.append(Entity(track_id="", category="traffic_cone", kind=Kind.STATIC, length_m=0.4,
                                      width_m=0.4, height_m=0.7, xy=xy, yaw_rad=yaw))
        s = float(rng.uniform(2.0, 8.0))
        while s < length - 6.0:
            dims = _vehicle_dims(rng) if rng.random() < 0.9 else (4.6, 1.9, 1.6)
            dims = (min(dims[0], 5.2), min(dims[1], 2.0), min(dims[2], 1.9))
            lo, hi = s, s + dims[0]
            xy, yaw = _strip_pose(strip.center, s + dims[0] / 2)
            if rng.random() < cfg.parked_fraction and occ.free("p", lo, hi) and np.linalg.norm(
                    xy - ego_xy) < cfg.spawn_radius_m:
                out.append(Entity(track_id="", category="vehicle", kind=Kind.STATIC, length_m=dims[0],
                                  width_m=dims[1], height_m=dims[2], xy=xy, yaw_rad=yaw))
            s = hi + float(rng.uniform(1.0, 2.5))


def _ped_entity(rng: np.random.Generator, sm: SynthMap, cw_index: int, side: float, patience_s: float,
                slot: int, trigger_ego_m: float = 0.0) -> Entity:
    """A pedestrian waiting at one kerb of a crosswalk; ``slot`` picks one of 4 walking lines so that pedestrians
    of the same crosswalk do not overlap."""
    cw = sm.crosswalks[cw_index]
    along = np.array([-cw.across[1], cw.across[0]])
    u = (-0.75 + 0.5 * (slot % 4) + float(rng.uniform(-0.05, 0.05))) * cw.half_width_m * along
    start = cw.center - side * (cw.half_across_m + 1.2) * cw.across + u
    end = cw.center + side * (cw.half_across_m + 3.5) * cw.across + u
    xy = np.stack([start, end])
    path = path_from_xy(xy, np.ones(2), -np.ones(2))
    return Entity(track_id="", category="pedestrian", kind=Kind.PEDESTRIAN, length_m=float(rng.uniform(0.5, 0.7)),
                  width_m=float(rng.uniform(0.5, 0.7)), height_m=float(rng.uniform(1.55, 1.9)), path=path,
                  v_des_mps=float(rng.uniform(1.1, 1.6)), ped_state=PedState.WAITING, crosswalk=cw_index,
                  cross_len_m=2 * cw.half_across_m + 1.2, patience_s=patience_s, trigger_ego_m=trigger_ego_m)


# --------------------------------------------------------------------------------------------------- scenarios


def _setup(rng: np.random.Generator, scenario: str, cfg: SynthConfig) -> tuple[SynthMap, ExpertPlan, float, float,
                                                                              dict]:
    """Map, ego plan, ego start station (rear axle, on the plan's lane) and cruise speed, scenario extras."""
    v_des = float(rng.uniform(cfg.ego_speed_min_mps, cfg.ego_speed_max_mps))
    extras: dict = {}
    dur = cfg.duration_s
    if scenario in ("straight", "lane_change", "stop_behind", "ped_crossing"):
        cw_ahead = None
        if scenario == "ped_crossing":
            cw_ahead = v_des**2 / (2 * 2.0) + float(rng.uniform(25.0, 50.0))
        sm = build_straight_map(rng, midblock_crosswalk_s=cw_ahead)
        fwd = sm.road_lanes["r0_f"]
        lane = fwd[int(rng.integers(len(fwd)))]
        plan = ExpertPlan(lane_id=lane, command_lookahead_m=cfg.command_lookahead_m)
        start_s = 150.0  # x = 0 on the reference
        if scenario == "lane_change":
            lp = sm.lanes[lane]
            plan.planned_change = "left" if lp.left_neighbor and (not lp.right_neighbor or rng.random() < 0.6) \
                else "right"
            plan.change_after_s = float(rng.uniform(0.5, max(1.0, 0.35 * dur)))
        elif scenario == "straight":
            plan.planned_change = "" if rng.random() < 0.6 else ("left" if rng.random() < 0.5 else "right")
            plan.change_after_s = float(rng.uniform(1.0, max(1.5, 0.6 * dur)))
        else:
            plan.allow_overtake = False
        if scenario == "stop_behind":
            extras["stopped_ahead_m"] = v_des**2 / (2 * 1.5) + float(rng.uniform(15.0, 40.0))
            extras["hazard_cone"] = bool(rng.random() < 0.5)
        if scenario == "ped_crossing":
            extras["ped_trigger_m"] = v_des**2 / (2 * 2.0) + float(rng.uniform(10.0, 20.0))
        return sm, plan, start_s, v_des, extras
    if scenario == "curve":
        sm = build_curve_map(rng)
        fwd = sm.road_lanes["r0_f"]
        lane = fwd[int(rng.integers(len(fwd)))]
        plan = ExpertPlan(lane_id=lane, allow_overtake=False, command_lookahead_m=cfg.command_lookahead_m)
        start_s = max(5.0, 120.0 - v_des * float(rng.uniform(0.5, 4.0)))
        return sm, plan, start_s, v_des, extras
    # junction scenarios
    sm = build_intersection_map(rng)
    movement = {"turn_left": "left", "turn_right": "right", "junction_straight": "straight"}[scenario]
    arm = int(rng.integers(4))
    incoming = sm.road_lanes[f"a{arm}_b"]
    ok = [lid for lid in incoming if any(sm.lanes[s].movement == movement for s in sm.lanes[lid].successors)]
    lane = ok[int(rng.integers(len(ok)))]
    v_des = min(v_des, 12.0)
    plan = ExpertPlan(lane_id=lane, movement=movement, command_lookahead_m=cfg.command_lookahead_m)
    length = float(polyline_arclength(sm.lanes[lane].center)[-1])
    dist = float(np.clip(v_des * rng.uniform(0.2, 0.5) * dur + 15.0, 25.0, length - 20.0))
    if len(incoming) > 1 and rng.random() < 0.35 and dist > 70.0:  # start one lane off: change lanes, then turn
        i = incoming.index(lane)
        other = incoming[i + 1] if i + 1 < len(incoming) else incoming[i - 1]
        plan.required_lane, plan.lane_id = lane, other
    return sm, plan, length - dist, v_des, extras


# --------------------------------------------------------------------------------------------------- main


def _prefix(category: str) -> str:
    return {"vehicle": "veh", "pedestrian": "ped", "bicycle": "cyc", "traffic_cone": "cone"}.get(category, "obj")


def simulate(seed: int, index: int, cfg: SynthConfig) -> tuple[LogSegment, dict]:
    """Run one synthetic log (without camera). Returns the log and a small info dict (scenario, counts)."""
    rng = np.random.default_rng([int(seed), int(index)])
    scenario = scenario_for(seed, index, cfg)
    sm, plan, start_s, v_des, extras = _setup(rng, scenario, cfg)
    ego_path: Path = initial_path(sm, plan, start_s)
    ego = Entity(track_id="ego", category="vehicle", kind=Kind.VEHICLE, length_m=PACIFICA.length_m,
                 width_m=PACIFICA.width_m, height_m=PACIFICA.height_m, path=ego_path, v_des_mps=v_des,
                 v_mps=0.0 if rng.random() < 0.15 else v_des * float(rng.uniform(0.6, 1.0)),
                 ref_to_center_m=PACIFICA.rear_axle_to_center_m, headway_s=1.5, min_gap_m=2.5, a_max_mps2=1.5,
                 b_comf_mps2=2.0)
    ego_xy = ego_path.xy[0]
    ents: list[Entity] = [ego]
    occ = _Occupancy()
    ego_center_s = start_s + PACIFICA.rear_axle_to_center_m
    occ.take(plan.lane_id, ego_center_s - 25.0, ego_center_s + max(30.0, 2.0 * v_des))
    if plan.required_lane:
        occ.take(plan.required_lane, ego_center_s - 25.0, ego_center_s + 30.0)
    if plan.planned_change:  # leave a gap in the target lane (parallel lanes share stations)
        lp = sm.lanes[plan.lane_id]
        target = lp.left_neighbor if plan.planned_change == "left" else lp.right_neighbor
        if target:
            occ.take(target, ego_center_s - 40.0, ego_center_s + 60.0)
    if "stopped_ahead_m" in extras:
        s_stop = ego_center_s + extras["stopped_ahead_m"]
        occ.take(plan.lane_id, ego_center_s - 25.0, s_stop + 8.0)
        dims = _vehicle_dims(rng)
        xy, yaw = _strip_pose(sm.lanes[plan.lane_id].center, s_stop)
        ents.append(Entity(track_id="", category="vehicle", kind=Kind.STATIC, length_m=dims[0], width_m=dims[1],
                           height_m=dims[2], xy=xy, yaw_rad=yaw))
        if extras["hazard_cone"]:
            xy, yaw = _strip_pose(sm.lanes[plan.lane_id].center, s_stop - dims[0] / 2 - 4.0)
            ents.append(Entity(track_id="", category="traffic_cone", kind=Kind.STATIC, length_m=0.4, width_m=0.4,
                               height_m=0.7, xy=xy, yaw_rad=yaw))
    speed_limit = float(rng.uniform(8.0, 14.0))
    _spawn_cyclists(rng, sm, cfg, occ, ego_xy, ents)
    _spawn_vehicles(rng, sm, cfg, occ, ego_xy, speed_limit, ents)
    _spawn_parked_and_cones(rng, sm, cfg, ego_xy, ents)
    for ci, cw in enumerate(sm.crosswalks):
        if np.linalg.norm(cw.center - ego_xy) > cfg.spawn_radius_m:
            continue
        slot = 0
        if cw.poly_id == "cw_mid":  # the scenario's pedestrians cross in front of the ego
            for _ in range(int(rng.integers(1, 3))):
                ents.append(_ped_entity(rng, sm, ci, 1.0 if rng.random() < 0.5 else -1.0, 0.0, slot,
                                        trigger_ego_m=extras["ped_trigger_m"]))
                slot += 1
        for _ in range(min(4 - slot, int(rng.poisson(cfg.pedestrians_per_crosswalk)))):
            ents.append(_ped_entity(rng, sm, ci, 1.0 if rng.random() < 0.5 else -1.0,
                                    float(rng.uniform(0.0, 0.8 * cfg.duration_s)), slot))
            slot += 1
    counters: dict[str, int] = {}
    for e in ents[1:]:
        p = _prefix(e.category)
        e.track_id = f"{p}_{counters.get(p, 0):03d}"
        counters[p] = counters.get(p, 0) + 1

    dt = 1.0 / cfg.hz
    n_frames = int(round(cfg.duration_s * cfg.hz)) + 1
    tr = Traffic(sm, ents, dt, ego_index=0)
    expert = Expert(tr, plan)
    ego_xyyaw = np.zeros((n_frames, 3))
    cmds = np.zeros(n_frames, np.int8)
    ids, rows, starts = [], [], [0]
    track_ids = np.array([e.track_id for e in ents])
    cats = np.array([e.category for e in ents])
    for k in range(n_frames):
        idx, st = tr.snapshot()
        ids.append(idx)
        rows.append(st)
        starts.append(starts[-1] + len(idx))
        ego_xyyaw[k, :2] = tr.ref_xy[0]
        ego_xyyaw[k, 2] = tr.yaw[0]
        cmds[k] = expert.command()
        if k + 1 < n_frames:
            expert.update()
            tr.step()

    world_from_local = np.array([rng.uniform(-2000.0, 2000.0), rng.uniform(-2000.0, 2000.0),
                                 rng.uniform(-np.pi, np.pi)])
    state = np.concatenate(rows) if rows else np.zeros((0, len(AgentCol)))
    state = state.copy()
    cw, sw = np.cos(world_from_local[2]), np.sin(world_from_local[2])
    state[:, AgentCol.CX:AgentCol.CY + 1] = transform_xy(state[:, AgentCol.CX:AgentCol.CY + 1], world_from_local)
    state[:, AgentCol.YAW] = wrap_angle(state[:, AgentCol.YAW] + world_from_local[2])
    vx, vy = state[:, AgentCol.VX].copy(), state[:, AgentCol.VY].copy()
    state[:, AgentCol.VX], state[:, AgentCol.VY] = cw * vx - sw * vy, sw * vx + cw * vy
    all_idx = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    t_ns = T_START_NS + int(index) * 1_000_000_000_000 + np.arange(n_frames, dtype=np.int64) * int(round(1e9 / cfg.hz))
    agents = AgentFrames(time_ns=t_ns.copy(), frame_start=np.asarray(starts, np.int64), track_id=track_ids[all_idx],
                         category=cats[all_idx], state=state)
    ego_xy_w = transform_xy(ego_xyyaw[:, :2], world_from_local)
    log = LogSegment(
        log_id=f"synth_{seed}_{index:04d}", dataset="synthetic", pose_time_ns=t_ns.copy(),
        ego_xyz_m=np.column_stack([ego_xy_w, np.zeros(n_frames)]),
        ego_yaw_rad=wrap_angle(ego_xyyaw[:, 2] + world_from_local[2]), agents=agents,
        map=to_map_data(sm, world_from_local), command_time_ns=t_ns.copy(), command=cmds,
        map_name=f"synth_{scenario}", time_epoch="synthetic", license="CC0-1.0",
        source=f"dawam synth seed={seed} index={index} scenario={scenario}")
    info = {"scenario": scenario, "agents": int(len(ents) - 1), "lane_changes": expert.lane_changes,
            "commands": {c.name: int(np.sum(cmds == c)) for c in DrivingCommand}}
    return log, info



def generate_log(seed: int, index: int, cfg: SynthConfig) -> LogSegment:
    """One synthetic log, deterministic from ``(seed, index)``; with the rendered front camera if ``cfg.camera``."""
    log, _ = simulate(seed, index, cfg)
    if cfg.camera:
        from pipeline.render.camera import default_camera, render_log_camera

        log = render_log_camera(log, default_camera(cfg.image_width, cfg.image_height), cfg.jpeg_quality)
    return log


__all__ = ["SCENARIOS", "SynthConfig", "generate_log", "scenario_for", "simulate"]
