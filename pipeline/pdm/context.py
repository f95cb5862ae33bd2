"""Per-scene context for the PDM labeler, built once and reused for any number of candidate sets.

Everything is moved into the scene's t0 rear-axle frame (ego at the origin, heading 0); scenes from our shards already
are in that frame, the NAVSIM golden scene is global. The map selection (NAVSIM: every polygon intersecting an
axis-aligned +-100 m square around the t0 ego box centre) is done in the *input* frame, so a global-frame scene is
filtered exactly as NAVSIM does it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

from dawam_core.se2 import rotate_vectors, to_local_xy
from pipeline.pdm.collision import STOPPED_SPEED_MPS, AgentTracks, FclNarrowphase, boxes_intersect
from pipeline.pdm.geometry import PolygonGrid, PolygonSet, polygon_intersects_aabb
from pipeline.pdm.metrics import Polyline
from pipeline.pdm.simulate import initial_state
from pipeline.types import (
    AGENT_FRAMES,
    AGENT_TYPES,
    DRIVABLE_LAYERS,
    LANE_LAYERS,
    MAP_LAYERS,
    OBJECT_TYPES,
    PACIFICA,
    EgoSpec,
    PlainScene,
    SceneAgentCol,
)

Mode = Literal["v1", "v2"]
MAP_RADIUS_M = 100.0
GRID_REACH_M = 80.0  # the point-in-polygon grid covers at least +-80 m around the ego (4 s at 20 m/s)
V1_FRAMES = AGENT_FRAMES  # 0 .. 5.0 s
V2_FRAMES = 41  # 0 .. 4.0 s
SIM_TIMES_S = np.round(np.arange(41) * 0.1, 10)


@dataclass(frozen=True)
class ReferenceInfo:
    """The scene's EP reference, simulated and scored once (spec §2.5: pairwise normalisation)."""

    states: np.ndarray  # (1, 41, 11) simulated states
    source: str  # "given" or "pdm_closed"
    raw_progress_m: float
    masked_progress_m: float
    labels: dict  # the reference's own factor values (nc, dac, ddc, ttc, c, ...)


@dataclass
class PendingReference:
    """The scene's EP reference before it is simulated and scored: ``poses`` (R, 41, 3) are its rear-axle poses at
    0..4 s (the given reference resampled, or PDM-Closed's chosen proposal; R = 1). The first
    :func:`pipeline.pdm.score.score` call simulates and scores them in one batch with its candidates (same values as
    alone: see there); reading :attr:`SceneContext.reference` first does it alone with ``solve``."""

    source: str  # "given" or "pdm_closed"
    poses: np.ndarray
    solve: Callable[[SceneContext], ReferenceInfo]
    info: ReferenceInfo | None = None


@dataclass(frozen=True)
class SceneContext:
    """Scene data in the t0 rear-axle frame plus precomputed map structures.

    Attributes:
        mode: "v1" (PDMS, default) or "v2" (EPDMS without EC).
        ego: ego dimensions.
        init_state: (11,) t0 simulation state (:class:`pipeline.pdm.simulate.StateCol`).
        tracks: agents per 0.1 s frame (v1: up to 51 frames, v2: 41).
        agent_tokens: (N,) str track ids (column order of the input scene).
        polys: map polygons within the selection square; ``poly_layer``/``poly_id`` (M,) str.
        grid: point-in-polygon acceleration structure over ``polys``.
        drivable, lanes, route_lanes, intersections: (M,) bool polygon groups.
        centerline: the route centerline (progress, LK).
        world_from_local: (3,) pose x, y, yaw of the local frame in the input scene frame.
        reference: the EP reference (a property: None only while the context is being built); it is computed
            on first use, from ``pending_reference``.
        ego_history: optional (H, 11) history states for v2 HC (None: HC = 1, as NAVSIM without history).
        red_light_rings: local-frame rings of the scene's red on-route lane connectors (v2 TLC).
        red_light_on: (41, L) bool, connector l is red at step t.
    """

    mode: Mode
    ego: EgoSpec
    init_state: np.ndarray
    tracks: AgentTracks
    agent_tokens: np.ndarray
    polys: PolygonSet
    poly_layer: np.ndarray
    poly_id: np.ndarray
    grid: PolygonGrid
    drivable: np.ndarray
    lanes: np.ndarray
    route_lanes: np.ndarray
    intersections: np.ndarray
    centerline: Polyline
    world_from_local: np.ndarray
    pending_reference: PendingReference | None = None
    ego_history: np.ndarray | None = None
    red_light_rings: tuple[np.ndarray, ...] = ()
    red_light_on: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((V2_FRAMES, 0), bool))

    @property
    def reference(self) -> ReferenceInfo | None:
        """The EP reference, simulated and scored (on first use when no :func:`score` call did it yet)."""
        p = self.pending_reference
        if p is None:
            return None
        if p.info is None:
            p.info = p.solve(self)
        return p.info

    @property
    def ttc_steps(self) -> int:
        """Ego steps evaluated by TTC: v1 all 41, v2 0..31 (its observation has 41 frames)."""
        return 41 if self.mode == "v1" else 41 - 9


def _tracks_from_scene(scene: PlainScene, origin: np.ndarray, n_frames: int, source: str) -> AgentTracks:
    st = scene.agent_states[:n_frames]
    valid = scene.agent_valid[:n_frames].copy()
    tokens = scene.agent_tokens
    types = scene.agent_types
    pad = (tokens == "") | (types == "")
    valid[:, pad] = False
    bad = sorted({t for t, p in zip(types, pad) if not p and t not in OBJECT_TYPES})
    if bad:
        raise ValueError(f"{source}: agent_types has unknown object types {bad}; expected one of {OBJECT_TYPES}")
    center = to_local_xy(st[..., [SceneAgentCol.CX, SceneAgentCol.CY]], origin)
    yaw = st[..., SceneAgentCol.YAW] - origin[2]
    vel = rotate_vectors(st[..., [SceneAgentCol.VX, SceneAgentCol.VY]], -origin[2])
    hl = 0.5 * st[..., SceneAgentCol.LENGTH]
    hw = 0.5 * st[..., SceneAgentCol.WIDTH]
    if np.any((hl[valid] <= 0) | (hw[valid] <= 0)):
        raise ValueError(f"{source}: agent_states has non-positive box sizes for valid agents")
    is_agent = np.isin(types, AGENT_TYPES)
    # NAVSIM's unique_objects keep the object as first seen: its speed decides "stopped" for the whole horizon.
    first = np.argmax(valid, axis=0)
    n = np.arange(valid.shape[1])
    first_speed = np.hypot(vel[first, n, 0], vel[first, n, 1])
    stopped = ~is_agent | (first_speed <= STOPPED_SPEED_MPS)
    center = np.where(valid[..., None], center, 0.0)
    hl = np.where(valid, hl, 0.0)
    hw = np.where(valid, hw, 0.0)
    return AgentTracks(center_xy=center, yaw=np.where(valid, yaw, 0.0), half_length=hl, half_width=hw, valid=valid,
                       is_agent_type=is_agent, stopped=stopped)


def _select_map(scene: PlainScene, origin: np.ndarray, c0: np.ndarray) -> tuple[list[np.ndarray], list[str], list[str]]:
    """Drivable and lane polygons intersecting the +-100 m square around ``c0`` (input frame), as open rings in the
    local frame, with their layers and ids. Vectorised over polygons: the bounding-box rejection and the
    "a vertex lies in the square" acceptance settle almost every polygon; the rest get the full
    :func:`polygon_intersects_aabb` (the same predicates, so the same selection)."""
    layer_all = scene.map_poly_layer.astype(str)
    off = np.asarray(scene.map_poly_offsets, np.int64)
    xy = np.asarray(scene.map_poly_xy, np.float64)
    m_all = len(layer_all)
    if m_all == 0:
        return [], [], []
    closed = np.all(xy[off[:-1]] == xy[off[1:] - 1], axis=1)
    end = off[1:] - closed  # tolerate closed rings
    x0, y0, x1, y1 = c0[0] - MAP_RADIUS_M, c0[1] - MAP_RADIUS_M, c0[0] + MAP_RADIUS_M, c0[1] + MAP_RADIUS_M
    st = off[:-1]
    bx0, by0 = np.minimum.reduceat(xy[:, 0], st), np.minimum.reduceat(xy[:, 1], st)
    bx1, by1 = np.maximum.reduceat(xy[:, 0], st), np.maximum.reduceat(xy[:, 1], st)
    apart = (bx1 < x0) | (bx0 > x1) | (by1 < y0) | (by0 > y1)
    vin = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    any_in = np.logical_or.reduceat(vin, st)
    use = np.isin(layer_all, DRIVABLE_LAYERS + LANE_LAYERS)  # CROSSWALK: not used by any label
    keep = use & ~apart & any_in
    for m in np.nonzero(use & ~apart & ~any_in)[0].tolist():
        keep[m] = polygon_intersects_aabb(xy[off[m]:end[m]], x0, y0, x1, y1)
    local = to_local_xy(xy, origin)
    kept = np.nonzero(keep)[0].tolist()
    ids = scene.map_poly_id
    return ([local[off[m]:end[m]] for m in kept], [layer_all[m] for m in kept], [str(ids[m]) for m in kept])


def prepare_context(scene: PlainScene, *, ego: EgoSpec = PACIFICA, mode: Mode = "v1",
                    ego_history: np.ndarray | None = None, source: str = "<scene>") -> SceneContext:
    """The per-scene context without its EP reference (:func:`pipeline.pdm.score.build_context` adds it).

    Args:
        scene: plain-array scene (any metric frame; shards use the t0 rear-axle frame).
        ego: ego dimensions (default: Pacifica, NAVSIM's ego).
        mode: "v1" (NAVSIM v1.1 PDMS) or "v2" (EPDMS without EC).
        ego_history: optional (H, 11) v2 history states in the local frame for HC.
        source: name used in error messages.
    """
    if mode not in ("v1", "v2"):
        raise ValueError(f"{source}: mode must be 'v1' or 'v2', got {mode!r}")
    origin = scene.ego[:3].astype(np.float64)
    n_frames = min(scene.agent_states.shape[0], V1_FRAMES if mode == "v1" else V2_FRAMES)
    if n_frames < V2_FRAMES:
        raise ValueError(f"{source}: agent_states has {scene.agent_states.shape[0]} frames; need >= 41 (0..4 s)")
    tracks = _tracks_from_scene(scene, origin, n_frames, source)

    # Map selection in the input frame: polygons intersecting the +-100 m square around the t0 ego box centre.
    c0 = origin[:2] + ego.rear_axle_to_center_m * np.array([np.cos(origin[2]), np.sin(origin[2])])
    unknown = sorted(set(scene.map_poly_layer.tolist()) - set(MAP_LAYERS))
    if unknown:
        raise ValueError(f"{source}: map_poly_layer has unknown layers {unknown}; expected {MAP_LAYERS}")
    rings, layers, ids = _select_map(scene, origin, c0)
    layers_a = np.array(layers, dtype=str)
    ids_a = np.array(ids, dtype=str)
    polys = PolygonSet.from_rings(rings)
    # The grid also covers the ego's neighbourhood (where simulated boxes go), so that their lookups stay on it.
    grid = PolygonGrid(polys, cell_m=1.0, bounds=(-GRID_REACH_M, -GRID_REACH_M, GRID_REACH_M, GRID_REACH_M))
    lanes = np.isin(layers_a, LANE_LAYERS)
    route = lanes & np.isin(ids_a, scene.route_lane_ids.astype(str))
    cl = to_local_xy(scene.centerline[:, :2], origin)
    try:
        centerline = Polyline(cl)
    except ValueError as e:
        raise ValueError(f"{source}: 'centerline': {e}") from None
    ego_vel = scene.ego[3:7].astype(np.float64)
    init = initial_state(ego_vel)

    if mode == "v2":
        # v2 log replay deletes every agent whose box overlaps the ego at t0.
        a0 = np.nonzero(tracks.valid[0])[0]
        if a0.size:
            ec = np.array([[ego.rear_axle_to_center_m, 0.0]])
            hit = boxes_intersect(np.repeat(ec, a0.size, 0), np.zeros(a0.size), ego.length_m / 2, ego.width_m / 2,
                                  tracks.center_xy[0, a0], tracks.yaw[0, a0], tracks.half_length[0, a0],
                                  tracks.half_width[0, a0], FclNarrowphase())
            if hit.any():
                valid = tracks.valid.copy()
                valid[:, a0[hit]] = False
                tracks = dataclasses.replace(tracks, valid=valid)

    red_rings, red_on = _red_lights(scene, origin, source)
    ctx = SceneContext(mode=mode, ego=ego, init_state=init, tracks=tracks, agent_tokens=scene.agent_tokens,
                       polys=polys, poly_layer=layers_a, poly_id=ids_a, grid=grid,
                       drivable=np.isin(layers_a, DRIVABLE_LAYERS), lanes=lanes, route_lanes=route,
                       intersections=layers_a == "INTERSECTION", centerline=centerline, world_from_local=origin,
                       ego_history=ego_history, red_light_rings=red_rings, red_light_on=red_on)
    return ctx


def _red_lights(scene: PlainScene, origin: np.ndarray, source: str) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The rings (local frame) of the scene's red-light lane connectors and their (41, L) red flags; each id must
    name a LANE_CONNECTOR polygon of the scene."""
    ids = scene.red_light_ids.astype(str)
    on = scene.red_light_on
    if not ids.size:
        return (), np.zeros((V2_FRAMES, 0), bool)
    if on.shape[0] < V2_FRAMES:
        raise ValueError(f"{source}: 'red_light_on' has {on.shape[0]} frames; need >= 41 (0..4 s)")
    conn = {str(i): m for m, (i, layer) in enumerate(zip(scene.map_poly_id, scene.map_poly_layer))
            if layer == "LANE_CONNECTOR"}
    missing = [str(i) for i in ids if i not in conn]
    if missing:
        raise ValueError(f"{source}: 'red_light_ids' {missing[:5]} name no LANE_CONNECTOR polygon of the scene")
    rings = tuple(to_local_xy(scene.polygon(conn[i]), origin) for i in ids)
    return rings, on[:V2_FRAMES].astype(bool)


__all__ = ["SceneContext", "ReferenceInfo", "PendingReference", "prepare_context", "Mode"]
