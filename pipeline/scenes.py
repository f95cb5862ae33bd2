"""Cut a :class:`LogSegment` into :class:`Scene` samples at regular t0s.

Per-log work (ego kinematics, the dense agent-track table, lane polygons) is done once; each scene then only slices
and transforms into its t0 rear-axle frame.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass

import numpy as np

from dawam_core.config import field_help
from dawam_core.se2 import rotate_vectors, to_local_poses, to_local_xy, wrap_angle
from pipeline.geometry import (
    interp_poses,
    points_in_polygon,
    polyline_arclength,
    polyline_headings,
    project_to_polyline,
    resample_polyline,
)
from pipeline.types import (
    AGENT_FRAMES,
    AGENT_TYPES,
    CAMERA_OFFSETS_S,
    FUTURE_CAMERA_OFFSET_S,
    FUTURE_DT_S,
    FUTURE_POSES,
    FUTURE_STEPS_10HZ,
    HISTORY_STEPS,
    LOG_DT_S,
    AgentCol,
    DrivingCommand,
    LogSegment,
    Observation,
    PlainScene,
    Scene,
)

NS = 1_000_000_000


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """How scenes are cut from a log."""

    stride_s: float = field_help("time between consecutive scene t0s", default=0.5)
    map_radius_m: float = field_help("map elements within this distance of the ego at t0 are kept", default=100.0)
    agent_radius_m: float = field_help("agents within this distance of the ego at t0 are kept", default=100.0)
    max_agents: int = field_help("agent slots per scene (nearest kept; arrays padded to this size)", default=128)
    camera_tolerance_s: float = field_help("max |image time - wanted time| for a camera frame", default=0.05)
    route_lookahead_m: float = field_help("how far the route centerline extends ahead of the ego", default=120.0)

    def __post_init__(self) -> None:
        if self.stride_s <= 0:
            raise ValueError("stride_s must be > 0")
        if self.max_agents < 1:
            raise ValueError("max_agents must be >= 1")
        if self.map_radius_m <= 0 or self.agent_radius_m <= 0:
            raise ValueError("radii must be > 0")


def scene_key(log_id: str, t0_ns: int) -> str:
    """WebDataset-safe sample key (no dots: the first dot starts the member extension)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in log_id)
    return f"{safe}__{t0_ns}"


@dataclass(frozen=True)
class _LogTables:
    t_s: np.ndarray  # (T,) pose times relative to the first pose
    poses: np.ndarray  # (T, 3) world rear-axle poses
    vel_ego: np.ndarray  # (T, 2) ego-frame velocity
    acc_ego: np.ndarray  # (T, 2) ego-frame acceleration
    yaw_rate: np.ndarray  # (T,)
    track_ids: np.ndarray  # (N,)
    track_types: np.ndarray  # (N,)
    ann_t_s: np.ndarray  # (F,)
    track_state: np.ndarray  # (F, N, 9) map frame
    track_valid: np.ndarray  # (F, N)
    lane_polys: list[np.ndarray]
    lane_bbox: np.ndarray  # (L, 4) xmin, ymin, xmax, ymax
    lane_heading_at: list[np.ndarray]
    lane_of_pose: np.ndarray  # (T,) lane index containing each ego pose (-1 none), computed once per log
    map_bbox: np.ndarray  # (M, 4) bounding boxes of the label-layer polygons
    lane_center_bbox: np.ndarray  # (L, 4) bounding boxes of lane centerlines


def _causal_diff(t_s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Backward difference along axis 0 (the first sample copies the second), so step i sees only steps <= i."""
    d = np.zeros_like(v)
    dt = np.diff(t_s).reshape((-1,) + (1,) * (v.ndim - 1))
    d[1:] = np.diff(v, axis=0) / np.maximum(dt, 1e-9)
    if len(v) > 1:
        d[0] = d[1]
    return d


def _kinematics(t_s: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego-frame velocity, acceleration and yaw rate from poses by backward differences.

    Backward (causal) differences keep the t0 ego status free of any post-t0 pose: a planner's odometry only knows
    the past.
    """
    if len(t_s) < 2:
        z = np.zeros((len(t_s), 2))
        return z, z.copy(), np.zeros(len(t_s))
    v_world = _causal_diff(t_s, poses[:, :2])
    a_world = _causal_diff(t_s, v_world)
    yaw_rate = _causal_diff(t_s, np.unwrap(poses[:, 2]))
    return rotate_vectors(v_world, -poses[:, 2]), rotate_vectors(a_world, -poses[:, 2]), yaw_rate


def _log_tables(log: LogSegment) -> _LogTables:
    t_ref = int(log.pose_time_ns[0])
    t_s = (log.pose_time_ns - t_ref) / NS
    poses = np.column_stack([log.ego_xyz_m[:, :2], log.ego_yaw_rad]).astype(np.float64)
    vel, acc, yaw_rate = _kinematics(t_s, poses)
    ag = log.agents
    ids, inv = np.unique(ag.track_id, return_inverse=True) if len(ag.track_id) else (np.zeros(0, "<U1"), None)
    F, N = ag.num_frames, len(ids)
    state = np.zeros((F, N, len(AgentCol)))
    valid = np.zeros((F, N), bool)
    types = np.full(N, "", dtype=object)
    if N:
        frame_of_row = np.repeat(np.arange(F), np.diff(ag.frame_start))
        state[frame_of_row, inv] = ag.state
        valid[frame_of_row, inv] = True
        types[inv] = ag.category
    lane_polys = [lane.polygon_xy() for lane in log.map.lanes]
    lane_bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in lane_polys]) \
        if lane_polys else np.zeros((0, 4))
    tab = _LogTables(
        t_s=t_s, poses=poses, vel_ego=vel, acc_ego=acc, yaw_rate=yaw_rate, track_ids=ids.astype(str),
        track_types=types.astype(str), ann_t_s=(ag.time_ns - t_ref) / NS, track_state=state, track_valid=valid,
        lane_polys=lane_polys, lane_bbox=lane_bbox,
        lane_heading_at=[polyline_headings(lane.center_xy) for lane in log.map.lanes],
        lane_of_pose=np.zeros(0, np.int64), map_bbox=_bboxes([xy for _, _, xy in _map_polygons(log)]),
        lane_center_bbox=_bboxes([lane.center_xy for lane in log.map.lanes]),
    )
    return dataclasses.replace(tab, lane_of_pose=np.array(_lane_of_points(log, tab, poses), np.int64))


def _bboxes(rings: list[np.ndarray]) -> np.ndarray:
    if not rings:
        return np.zeros((0, 4))
    return np.array([[r[:, 0].min(), r[:, 1].min(), r[:, 0].max(), r[:, 1].max()] for r in rings])


def _near(bbox: np.ndarray, center: np.ndarray, radius_m: float) -> np.ndarray:
    """(M,) bool: bounding boxes within ``radius_m`` of ``center``."""
    dx = np.maximum(0.0, np.maximum(bbox[:, 0] - center[0], center[0] - bbox[:, 2]))
    dy = np.maximum(0.0, np.maximum(bbox[:, 1] - center[1], center[1] - bbox[:, 3]))
    return np.hypot(dx, dy) <= radius_m


def _interp_rows(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_dst, t_src, values[:, j]) for j in range(values.shape[1])], -1)


def _agents_at(tab: _LogTables, t_dst: np.ndarray, tol_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate every track at times ``t_dst`` (K,) → state (K, N, 9), valid (K, N).

    A track is present at t when it is annotated at both bracketing snapshots (then linear interpolation, yaw
    unwrapped) or at a snapshot within ``tol_s`` of t.
    """
    ta = tab.ann_t_s
    K, N = len(t_dst), tab.track_state.shape[1]
    if len(ta) == 0 or N == 0:
        return np.zeros((K, N, len(AgentCol))), np.zeros((K, N), bool)
    hi = np.clip(np.searchsorted(ta, t_dst, side="left"), 0, len(ta) - 1)
    lo = np.clip(hi - 1, 0, len(ta) - 1)
    exact_hi = np.abs(ta[hi] - t_dst) <= tol_s
    exact_lo = np.abs(ta[lo] - t_dst) <= tol_s
    denom = np.where(ta[hi] > ta[lo], ta[hi] - ta[lo], 1.0)
    w = np.clip((t_dst - ta[lo]) / denom, 0.0, 1.0)
    s_lo, s_hi = tab.track_state[lo], tab.track_state[hi]
    v_lo, v_hi = tab.track_valid[lo], tab.track_valid[hi]
    out = s_lo + w[:, None, None] * (s_hi - s_lo)
    dyaw = wrap_angle(s_hi[..., AgentCol.YAW] - s_lo[..., AgentCol.YAW])
    out[..., AgentCol.YAW] = wrap_angle(s_lo[..., AgentCol.YAW] + w[:, None] * dyaw)
    valid = v_lo & v_hi & (t_dst >= ta[0] - tol_s)[:, None] & (t_dst <= ta[-1] + tol_s)[:, None]
    use_hi = exact_hi[:, None] & v_hi
    use_lo = exact_lo[:, None] & v_lo & ~use_hi
    out = np.where(use_hi[..., None], s_hi, out)
    out = np.where(use_lo[..., None], s_lo, out)
    return out, valid | use_hi | use_lo


def _lane_of_points(log: LogSegment, tab: _LogTables, poses: np.ndarray) -> list[int]:
    """Index of the lane containing each pose (heading within 90° of the lane's), -1 when none."""
    out = [-1] * len(poses)
    if not len(tab.lane_polys):
        return out
    xy = poses[:, :2]
    for j, (poly, bb) in enumerate(zip(tab.lane_polys, tab.lane_bbox)):
        cand = np.where((xy[:, 0] >= bb[0]) & (xy[:, 0] <= bb[2]) & (xy[:, 1] >= bb[1]) & (xy[:, 1] <= bb[3]))[0]
        if not len(cand):
            continue
        inside = cand[points_in_polygon(xy[cand], poly)]
        if not len(inside):
            continue
        center = log.map.lanes[j].center_xy
        s = project_to_polyline(xy[inside], center)
        idx = np.clip(np.searchsorted(polyline_arclength(center), s) - 1, 0, len(center) - 1)
        lane_h = tab.lane_heading_at[j][idx]
        ok = np.abs(wrap_angle(lane_h - poses[inside, 2])) < np.pi / 2
        for i in inside[ok]:
            if out[i] == -1:
                out[i] = j
    return out


def _route(log: LogSegment, tab: _LogTables, path_poses: np.ndarray, cfg: SceneConfig,
           lane_idx: list[int] | None = None) -> tuple[list[str], np.ndarray]:
    """Route lane ids and a route centerline (world frame, (C, 3)) from where the expert drives.

    The centerline follows the centerlines of the lanes the expert occupies (in order), switching lanes where the
    expert changes lane, and is extended along successors up to ``route_lookahead_m``. Adjacent lanes with the same
    direction are added to the route ids (NAVSIM's route roadblocks hold them too).
    """
    lanes = log.map.lanes
    if lane_idx is None:
        lane_idx = _lane_of_points(log, tab, path_poses)
    seq: list[tuple[int, int, int]] = []  # (lane, first point, last point)
    for i, j in enumerate(lane_idx):
        if j < 0:
            continue
        if seq and seq[-1][0] == j:
            seq[-1] = (j, seq[-1][1], i)
        elif any(s[0] == j for s in seq):
            continue  # already visited (e.g. jitter at a boundary)
        else:
            seq.append((j, i, i))
    if not seq:
        return [], _fallback_centerline(path_poses, cfg)
    by_id = {lane.lane_id: k for k, lane in enumerate(lanes)}
    pieces: list[np.ndarray] = []
    for n, (j, a, b) in enumerate(seq):
        c = lanes[j].center_xy
        s = polyline_arclength(c)
        s_a = float(project_to_polyline(path_poses[a:a + 1, :2], c)[0])
        if n == 0:
            s_a = max(0.0, s_a - 30.0)  # the first lane also covers a stretch behind the ego
        nxt = seq[n + 1][0] if n + 1 < len(seq) else None
        is_successor = nxt is not None and lanes[nxt].lane_id in lanes[j].successors
        s_b = s[-1] if (nxt is None or is_successor) else float(project_to_polyline(path_poses[b:b + 1, :2], c)[0])
        keep = (s >= s_a) & (s <= s_b)
        piece = c[keep]
        if len(piece) < 2:
            piece = np.stack([np.interp([s_a, s_b], s, c[:, 0]), np.interp([s_a, s_b], s, c[:, 1])], -1)
        pieces.append(piece)
    # extend along successors (smallest heading change) until the lookahead is covered
    route_ids = [lanes[j].lane_id for j, _, _ in seq]
    last = seq[-1][0]
    ahead = 0.0
    for _ in range(20):
        succ = [by_id[s] for s in lanes[last].successors if s in by_id and lanes[by_id[s]].lane_id not in route_ids]
        if not succ or ahead > cfg.route_lookahead_m:
            break
        h_end = polyline_headings(lanes[last].center_xy)[-1]
        last = min(succ, key=lambda k: abs(float(wrap_angle(polyline_headings(lanes[k].center_xy)[0] - h_end))))
        route_ids.append(lanes[last].lane_id)
        pieces.append(lanes[last].center_xy)
        ahead += float(polyline_arclength(lanes[last].center_xy)[-1])
    xy = np.concatenate(pieces, 0)
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-3])
    xy = resample_polyline(xy[keep], 0.5)
    centerline = np.column_stack([xy, polyline_headings(xy)])
    # same-direction neighbours
    extra: list[str] = []
    for lid in list(route_ids):
        lane = lanes[by_id[lid]]
        h = polyline_headings(lane.center_xy)[len(lane.center_xy) // 2]
        for nb in (lane.left_neighbor, lane.right_neighbor):
            if nb and nb in by_id and nb not in route_ids and nb not in extra:
                other = lanes[by_id[nb]]
                h2 = polyline_headings(other.center_xy)[len(other.center_xy) // 2]
                if abs(float(wrap_angle(h2 - h))) < np.pi / 2:
                    extra.append(nb)
    return route_ids + extra, centerline


def _fallback_centerline(path_poses: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """Without lanes: the expert's own path, extended straight ahead."""
    xy = path_poses[:, :2]
    h = path_poses[-1, 2]
    ext = xy[-1] + np.outer(np.linspace(1.0, cfg.route_lookahead_m, 40), [np.cos(h), np.sin(h)])
    xy = np.concatenate([xy, ext], 0)
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-3])
    xy = resample_polyline(xy[keep], 0.5)
    return np.column_stack([xy, polyline_headings(xy)])


def _nearest_image(log: LogSegment, t_ns: int, tol_s: float) -> int:
    if len(log.image_time_ns) == 0:
        return -1
    i = int(np.argmin(np.abs(log.image_time_ns - t_ns)))
    return i if abs(int(log.image_time_ns[i]) - t_ns) <= tol_s * NS else -1


def cut_scenes(log: LogSegment, cfg: SceneConfig | None = None, split: str = "train"
               ) -> tuple[list[Scene], Counter[str]]:
    """All scenes of a log, plus a counter of skipped t0s by reason."""
    cfg = cfg or SceneConfig()
    skipped: Counter[str] = Counter()
    if len(log.pose_time_ns) < 2:
        skipped["log_too_short"] += 1
        return [], skipped
    tab = _log_tables(log)
    t_first, t_last = tab.t_s[0], tab.t_s[-1]
    hist_s = (HISTORY_STEPS - 1) * LOG_DT_S
    fut_s = (AGENT_FRAMES - 1) * LOG_DT_S
    t0s = np.arange(t_first, t_last + 1e-9, cfg.stride_s)
    scenes: list[Scene] = []
    lane_ids_all = [lane.lane_id for lane in log.map.lanes]
    map_polys = _map_polygons(log)
    for t0 in t0s:
        if t0 - hist_s < t_first - 1e-6:
            skipped["no_full_history"] += 1
            continue
        ann_ok = len(tab.ann_t_s) and tab.ann_t_s[0] <= t0 + 1e-6 and tab.ann_t_s[-1] >= t0 + fut_s - 1e-6
        if t0 + fut_s > t_last + 1e-6 or not ann_ok:
            skipped["no_full_future"] += 1
            continue
        t0_ns = int(log.pose_time_ns[0]) + int(round(t0 * NS))
        cams = [_nearest_image(log, t0_ns + int(round(o * NS)), cfg.camera_tolerance_s) for o in CAMERA_OFFSETS_S]
        fut_cam = _nearest_image(log, t0_ns + int(round(FUTURE_CAMERA_OFFSET_S * NS)), cfg.camera_tolerance_s)
        if min(cams) < 0 or fut_cam < 0:
            skipped["no_camera_frame"] += 1
            continue
        scenes.append(_make_scene(log, tab, float(t0), t0_ns, cfg, split, cams, fut_cam, map_polys, lane_ids_all))
    return scenes, skipped


@dataclass(frozen=True)
class NavsimSceneSpec:
    """One NAVSIM scene to cut exactly as NAVSIM defines it (from ``import-navsim``'s sidecar): its token (the scene
    id), t0, NAVSIM's ego dynamic state, the metric cache's on-route lanes and centerline, and the traffic lights of
    its 2 Hz keyframes."""

    token: str
    t0_ns: int
    ego_dynamic_state: np.ndarray  # (4,) vx, vy, ax, ay (ego frame, rear axle; float32 values, as NAVSIM's EgoStatus)
    route_lane_ids: tuple[str, ...]
    centerline: np.ndarray  # (C, 3) map frame
    keyframe_red_ids: tuple[tuple[str, ...], ...]  # per keyframe t0, t0 + 0.5 s, ...: red on-route lane connectors
    speed_limit_mps: float | None = None  # of the starting lane (PDM-Closed's IDM target speeds)

    def red_lights(self, map_ids: set[str]) -> dict[str, np.ndarray]:
        """PlainScene's red-light arrays: every connector red at some keyframe (and in the scene's map), on at 0.1 s
        frame f when red at keyframe f // 5 (zero-order hold, as NAVSIM v2 holds a status for 0.5 s)."""
        ids = sorted({i for ks in self.keyframe_red_ids for i in ks if i in map_ids}, key=lambda k: (len(k), k))
        on = np.zeros((AGENT_FRAMES, len(ids)), bool)
        for f in range(AGENT_FRAMES):
            k = min(f // 5, len(self.keyframe_red_ids) - 1)
            if k >= 0:
                red = set(self.keyframe_red_ids[k])
                on[f] = [i in red for i in ids]
        return {"red_light_ids": np.array(ids, dtype=str) if ids else np.zeros(0, "<U1"), "red_light_on": on}


def poly_ids_of(kept: list[tuple[str, str, np.ndarray]]) -> list[str]:
    """Ids of the LANE_CONNECTOR polygons among ``(layer, id, ring)`` map polygons."""
    return [pid for layer, pid, _ in kept if layer == "LANE_CONNECTOR"]


NAVSIM_KEYFRAMES = 11  # t0 .. t0 + 5 s at 2 Hz: what NAVSIM's metric cache interpolates


def _agents_navsim(tab: _LogTables, t0: float, tol_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Agents at 0 .. 5 s (51 frames) as NAVSIM's metric cache builds its observation (``StateInterpolator``):

    - only the 11 keyframes t0 .. t0 + 5 s count, at the nominal times 0, 0.5, ... s;
    - per track, centre, heading (unwrapped, then wrapped back) and velocity are interpolated linearly between its
      first and last keyframe (inclusive); outside them the track is absent;
    - a track seen at one keyframe only is copied unchanged into every frame [NAVSIM quirk];
    - box size is the first-seen one; static objects have zero velocity.
    """
    N = tab.track_state.shape[1]
    out = np.zeros((AGENT_FRAMES, N, len(AgentCol)))
    valid = np.zeros((AGENT_FRAMES, N), bool)
    ta = tab.ann_t_s
    i0 = int(np.argmin(np.abs(ta - t0))) if len(ta) else 0
    if not len(ta) or abs(ta[i0] - t0) > tol_s or N == 0:
        return out, valid
    idx = np.arange(i0, min(i0 + NAVSIM_KEYFRAMES, len(ta)))
    key_t = np.arange(len(idx), dtype=float) * 0.5
    frame_t = np.arange(AGENT_FRAMES, dtype=float) * LOG_DT_S
    st, va = tab.track_state[idx], tab.track_valid[idx]
    static = ~np.isin(tab.track_types, AGENT_TYPES)
    for n in np.flatnonzero(va.any(axis=0)):
        ks = np.flatnonzero(va[:, n])
        first = st[ks[0], n]
        if len(ks) == 1:
            out[:, n] = first
            valid[:, n] = True
        else:
            t = key_t[ks]
            x = st[ks, n]
            yaw = np.unwrap(x[:, AgentCol.YAW])
            live = (frame_t >= t[0]) & (frame_t <= t[-1])
            ft = frame_t[live]
            for c in (AgentCol.CX, AgentCol.CY, AgentCol.CZ, AgentCol.VX, AgentCol.VY):
                out[live, n, c] = np.interp(ft, t, x[:, c])
            y = np.interp(ft, t, yaw)
            out[live, n, AgentCol.YAW] = np.arctan2(np.sin(y), np.cos(y))
            out[live, n, AgentCol.LENGTH] = first[AgentCol.LENGTH]
            out[live, n, AgentCol.WIDTH] = first[AgentCol.WIDTH]
            out[live, n, AgentCol.HEIGHT] = first[AgentCol.HEIGHT]
            valid[live, n] = True
        if static[n]:
            out[:, n, AgentCol.VX] = 0.0
            out[:, n, AgentCol.VY] = 0.0
    return out, valid


def cut_navsim_scenes(log: LogSegment, specs: list[NavsimSceneSpec], cfg: SceneConfig | None = None,
                      split: str = "train") -> tuple[list[Scene], Counter[str]]:
    """Exactly NAVSIM's scenes of a log (one per spec, t0 at its initial frame, scene id = its token), plus a counter
    of skipped scenes by reason. Agents, ego status, on-route lanes and centerline follow NAVSIM's metric cache
    (:class:`NavsimSceneSpec`, :func:`_agents_navsim`); everything else is cut as :func:`cut_scenes` does."""
    cfg = cfg or SceneConfig()
    skipped: Counter[str] = Counter()
    if len(log.pose_time_ns) < 2:
        skipped["log_too_short"] += len(specs)
        return [], skipped
    tab = _log_tables(log)
    hist_s = (HISTORY_STEPS - 1) * LOG_DT_S
    fut_s = (AGENT_FRAMES - 1) * LOG_DT_S
    map_polys = _map_polygons(log)
    lane_ids_all = [lane.lane_id for lane in log.map.lanes]
    scenes: list[Scene] = []
    for spec in specs:
        t0 = (spec.t0_ns - int(log.pose_time_ns[0])) / NS
        if t0 - hist_s < tab.t_s[0] - 1e-6:
            skipped["no_full_history"] += 1
            continue
        if t0 + fut_s > tab.t_s[-1] + 1e-6 or not len(tab.ann_t_s) or tab.ann_t_s[-1] < t0 + fut_s - 1e-6:
            skipped["no_full_future"] += 1
            continue
        cams = [_nearest_image(log, spec.t0_ns + int(round(o * NS)), cfg.camera_tolerance_s) for o in CAMERA_OFFSETS_S]
        fut_cam = _nearest_image(log, spec.t0_ns + int(round(FUTURE_CAMERA_OFFSET_S * NS)), cfg.camera_tolerance_s)
        if min(cams) < 0 or fut_cam < 0:
            skipped["no_camera_frame"] += 1
            continue
        scenes.append(_make_scene(log, tab, float(t0), spec.t0_ns, cfg, split, cams, fut_cam, map_polys,
                                  lane_ids_all, navsim=spec))
    return scenes, skipped


def _map_polygons(log: LogSegment) -> list[tuple[str, str, np.ndarray]]:
    """(layer, id, ring) of every map polygon in label layers; lanes become LANE or LANE_CONNECTOR."""
    out = [(p.layer, p.poly_id, p.xy) for p in log.map.drivable]
    out += [("LANE_CONNECTOR" if lane.is_intersection else "LANE", lane.lane_id, lane.polygon_xy())
            for lane in log.map.lanes]
    out += [("CROSSWALK", p.poly_id, p.xy) for p in log.map.crosswalks]
    return [(layer, pid, np.asarray(xy, np.float64)) for layer, pid, xy in out if len(xy) >= 3]


def _make_scene(log: LogSegment, tab: _LogTables, t0: float, t0_ns: int, cfg: SceneConfig, split: str,
                cams: list[int], fut_cam: int, map_polys: list[tuple[str, str, np.ndarray]],
                lane_ids_all: list[str], navsim: NavsimSceneSpec | None = None) -> Scene:
    origin = interp_poses(tab.t_s, tab.poses, np.array([t0]))[0]
    # ego history and future on the 10 Hz grid
    t_hist = t0 + LOG_DT_S * np.arange(-(HISTORY_STEPS - 1), 1)
    t_fut = t0 + LOG_DT_S * np.arange(1, FUTURE_STEPS_10HZ + 1)
    hist_world = interp_poses(tab.t_s, tab.poses, t_hist)
    hist = np.zeros((HISTORY_STEPS, 7))
    hist[:, :3] = to_local_poses(hist_world, origin)
    hist[:, 3:5] = _interp_rows(tab.t_s, tab.vel_ego, t_hist)
    hist[:, 5:7] = _interp_rows(tab.t_s, tab.acc_ego, t_hist)
    yaw_rate0 = float(np.interp(t0, tab.t_s, tab.yaw_rate))
    if navsim is not None:  # NAVSIM's ego status: the logged dynamic state, not differentiated poses
        hist[-1, 3:7] = navsim.ego_dynamic_state
    status = np.array([hist[-1, 3], hist[-1, 4], hist[-1, 5], hist[-1, 6], yaw_rate0], np.float32)
    fut10 = to_local_poses(interp_poses(tab.t_s, tab.poses, t_fut), origin)
    step = int(round(FUTURE_DT_S / LOG_DT_S))
    fut8 = fut10[step - 1 :: step][:FUTURE_POSES]
    # driving command: the latest at or before t0
    cmd = int(DrivingCommand.UNKNOWN)
    if len(log.command_time_ns):
        k = int(np.searchsorted(log.command_time_ns, t0_ns, side="right")) - 1
        cmd = int(log.command[max(k, 0)])
    # agents 0..5 s
    t_ag = t0 + LOG_DT_S * np.arange(AGENT_FRAMES)
    st, va = _agents_at(tab, t_ag) if navsim is None else _agents_navsim(tab, t0)
    first = np.argmax(va, axis=0)
    any_valid = va.any(axis=0)
    pos_first = st[first, np.arange(st.shape[1]), :2]
    dist = np.hypot(*(pos_first - origin[:2]).T) if len(pos_first) else np.zeros(0)
    cand = np.where(any_valid & (dist <= cfg.agent_radius_m))[0]
    cand = cand[np.lexsort((tab.track_ids[cand], dist[cand]))][: cfg.max_agents]
    n_max = cfg.max_agents
    agent_states = np.zeros((AGENT_FRAMES, n_max, 7))
    agent_valid = np.zeros((AGENT_FRAMES, n_max), bool)
    tokens = np.full(n_max, "", dtype=f"<U{max(1, max((len(s) for s in tab.track_ids), default=1))}")
    types = np.full(n_max, "", dtype="<U16")
    if len(cand):
        sel = st[:, cand]
        n = len(cand)
        agent_states[:, :n, 0:2] = to_local_xy(sel[..., [AgentCol.CX, AgentCol.CY]], origin)
        agent_states[:, :n, 2] = wrap_angle(sel[..., AgentCol.YAW] - origin[2])
        agent_states[:, :n, 3] = sel[..., AgentCol.LENGTH]
        agent_states[:, :n, 4] = sel[..., AgentCol.WIDTH]
        agent_states[:, :n, 5:7] = rotate_vectors(sel[..., [AgentCol.VX, AgentCol.VY]], -origin[2])
        agent_valid[:, :n] = va[:, cand]
        agent_states[:, :n][~agent_valid[:, :n]] = 0.0
        tokens[:n] = tab.track_ids[cand]
        types[:n] = tab.track_types[cand]
    # map around the ego
    r = cfg.map_radius_m
    near = _near(tab.map_bbox, origin[:2], r)
    kept = [mp for mp, ok in zip(map_polys, near) if ok]
    offsets = np.concatenate([[0], np.cumsum([len(k[2]) for k in kept])]).astype(np.int64)
    poly_xy = to_local_xy(np.concatenate([k[2] for k in kept], 0), origin) if kept else np.zeros((0, 2))
    # route from the expert's path over the rest of the log (but at least the 4 s future)
    if navsim is None:
        sel = (tab.t_s >= t0 - 1.0) & (tab.t_s <= t0 + 10.0)
        route_ids, centerline_w = _route(log, tab, tab.poses[sel], cfg, tab.lane_of_pose[sel].tolist())
    else:
        route_ids, centerline_w = list(navsim.route_lane_ids), navsim.centerline
    centerline = to_local_poses(centerline_w, origin)
    lanes_near = [lane for lane, ok in zip(log.map.lanes, _near(tab.lane_center_bbox, origin[:2], r)) if ok]
    lc_off = np.concatenate([[0], np.cumsum([len(lane.center_xy) for lane in lanes_near])]).astype(np.int64)
    lc_xy = to_local_xy(np.concatenate([lane.center_xy for lane in lanes_near], 0), origin) if lanes_near \
        else np.zeros((0, 2))
    world = PlainScene(
        ego=np.array([0.0, 0.0, 0.0, hist[-1, 3], hist[-1, 4], hist[-1, 5], hist[-1, 6]]),
        agent_tokens=tokens,
        agent_types=types,
        agent_states=agent_states,
        agent_valid=agent_valid,
        map_poly_xy=poly_xy,
        map_poly_offsets=offsets,
        map_poly_layer=np.array([k[0] for k in kept], dtype="<U16"),
        map_poly_id=np.array([k[1] for k in kept], dtype=str) if kept else np.zeros(0, "<U1"),
        route_lane_ids=np.array(route_ids, dtype=str) if route_ids else np.zeros(0, "<U1"),
        centerline=centerline,
        **(navsim.red_lights(set(map(str, poly_ids_of(kept)))) if navsim is not None else {}),
        **({"speed_limit_mps": np.array(float(navsim.speed_limit_mps))}
           if navsim is not None and navsim.speed_limit_mps is not None else {}),
    )
    obs = Observation(
        scene_id=scene_key(log.log_id, t0_ns) if navsim is None else navsim.token,
        log_id=log.log_id,
        t0_ns=t0_ns,
        camera_jpegs=tuple(log.image_jpeg[i] for i in cams),
        ego_history=hist.astype(np.float32),
        ego_status=status,
        driving_command=cmd,
    )
    return Scene(
        obs=obs,
        expert_future=fut8.astype(np.float32),
        expert_future_10hz=fut10.astype(np.float32),
        future_jpeg=log.image_jpeg[fut_cam],
        world=world,
        world_from_scene=origin,
        lane_center_xy=lc_xy,
        lane_center_offsets=lc_off,
        lane_center_id=np.array([lane.lane_id for lane in lanes_near], dtype=str) if lanes_near
        else np.zeros(0, "<U1"),
        ego_spec=log.ego,
        split=split,
    )
