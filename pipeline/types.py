"""Core data types shared by every pipeline stage.

Frames and units (see docs/architecture.md):

* ``map``: the log's world frame, metres, z up.
* ``ego`` / ``base_link``: origin at the ego **rear axle**, x forward, y left.
* ``scene`` frame: the ego rear-axle frame at the scene's t0. Every array of a :class:`Scene` is in this frame.
* Times: ``*_time_ns`` are log times in nanoseconds; ``t_s`` arrays are seconds relative to t0.

Model inputs and future information are kept apart by type: :class:`Observation` holds only what a planner may
see at t0; :class:`Scene` adds the future (expert trajectory, future agents, the future camera frame) for labelling,
mining and training targets. Model feature code is typed to accept only an ``Observation``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Final

import numpy as np

LAYOUT_VERSION: Final[int] = 1
LOG_HZ: Final[int] = 10
LOG_DT_S: Final[float] = 0.1

# Object types used by labels (NAVSIM's tracked-object types). Static types give NC = 0.5 on collision.
AGENT_TYPES: Final[tuple[str, ...]] = ("vehicle", "pedestrian", "bicycle")
STATIC_TYPES: Final[tuple[str, ...]] = ("traffic_cone", "barrier", "czone_sign", "generic_object")
OBJECT_TYPES: Final[tuple[str, ...]] = AGENT_TYPES + STATIC_TYPES

# Scene geometry constants (the model's and NAVSIM's defaults).
HISTORY_STEPS: Final[int] = 16  # t0-1.5 s .. t0 at 10 Hz, inclusive
FUTURE_POSES: Final[int] = 8  # 0.5 .. 4.0 s at 2 Hz
FUTURE_DT_S: Final[float] = 0.5
FUTURE_STEPS_10HZ: Final[int] = 40  # 0.1 .. 4.0 s
AGENT_FRAMES: Final[int] = 51  # 0 .. 5.0 s at 10 Hz (v1 needs the extra second for TTC)
CAMERA_OFFSETS_S: Final[tuple[float, float]] = (-0.5, 0.0)  # model input frames
FUTURE_CAMERA_OFFSET_S: Final[float] = 0.5  # JEPA target frame

# Map polygon layers (NAVSIM semantic layers). DAC uses ROADBLOCK/INTERSECTION/CARPARK_AREA; lanes are LANE or
# LANE_CONNECTOR (intersection lanes). CROSSWALK is carried for rendering and ignored by the labels.
DRIVABLE_LAYERS: Final[tuple[str, ...]] = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA")
LANE_LAYERS: Final[tuple[str, ...]] = ("LANE", "LANE_CONNECTOR")
MAP_LAYERS: Final[tuple[str, ...]] = DRIVABLE_LAYERS + LANE_LAYERS + ("CROSSWALK",)


class DrivingCommand(IntEnum):
    """High-level command; the order matches NAVSIM's one-hot (left, forward, right, unknown)."""

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UNKNOWN = 3


class AgentCol(IntEnum):
    """Columns of :attr:`AgentFrames.state` (map frame, box centre, m, rad, m/s)."""

    CX = 0
    CY = 1
    CZ = 2
    YAW = 3
    LENGTH = 4
    WIDTH = 5
    HEIGHT = 6
    VX = 7
    VY = 8


class SceneAgentCol(IntEnum):
    """Columns of :attr:`PlainScene.agent_states` (NAVSIM golden layout; box centre, velocity in the same frame)."""

    CX = 0
    CY = 1
    YAW = 2
    LENGTH = 3
    WIDTH = 4
    VX = 5
    VY = 6


class EgoCol(IntEnum):
    """Columns of :attr:`Observation.ego_history` and :attr:`PlainScene.ego`.

    Pose of the rear axle (x, y, yaw) in the scene frame; velocity and acceleration in the ego frame of that step.
    """

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6


class EgoStatusCol(IntEnum):
    """Columns of :attr:`Observation.ego_status` (ego frame at t0)."""

    VX = 0
    VY = 1
    AX = 2
    AY = 3
    YAW_RATE = 4


class PoseCol(IntEnum):
    """Columns of trajectory poses ``(..., T, 3)``: rear-axle x, y (m) and heading (rad) in the scene frame."""

    X = 0
    Y = 1
    YAW = 2


@dataclass(frozen=True)
class EgoSpec:
    """Ego vehicle dimensions (default: nuPlan's Chrysler Pacifica, NAVSIM's ego)."""

    length_m: float = 5.176
    width_m: float = 2.297
    height_m: float = 1.777
    rear_axle_to_center_m: float = 1.461
    wheel_base_m: float = 3.089


PACIFICA: Final[EgoSpec] = EgoSpec()


@dataclass(frozen=True)
class AgentFrames:
    """Complete-state agent snapshots, flattened: frame ``f`` owns rows ``frame_start[f]:frame_start[f+1]``.

    Attributes:
        time_ns: (F,) int64 annotation times.
        frame_start: (F+1,) int64 row offsets.
        track_id: (A,) str, full stable track ids.
        category: (A,) str, one of :data:`OBJECT_TYPES`.
        state: (A, 9) float64, columns :class:`AgentCol` (map frame).
    """

    time_ns: np.ndarray
    frame_start: np.ndarray
    track_id: np.ndarray
    category: np.ndarray
    state: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.time_ns.shape[0])

    def frame(self, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (track_id, category, state) of frame ``f``."""
        a, b = int(self.frame_start[f]), int(self.frame_start[f + 1])
        return self.track_id[a:b], self.category[a:b], self.state[a:b]

    @staticmethod
    def empty() -> AgentFrames:
        return AgentFrames(
            time_ns=np.zeros(0, np.int64),
            frame_start=np.zeros(1, np.int64),
            track_id=np.zeros(0, "<U1"),
            category=np.zeros(0, "<U1"),
            state=np.zeros((0, len(AgentCol)), np.float64),
        )


@dataclass(frozen=True)
class Lane:
    """One lane segment; polylines are (n, 2) float64 in the map frame, ordered along the driving direction.

    ``left_z_m``, ``right_z_m``, ``center_z_m``: heights (map frame, m) of the points of each polyline, (n,) like its
    xy; empty = unknown (then viewers draw the map at the ego's height). Either all three are given or none.
    """

    lane_id: str
    left_xy: np.ndarray
    right_xy: np.ndarray
    center_xy: np.ndarray
    is_intersection: bool = False
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()
    left_neighbor: str = ""
    right_neighbor: str = ""
    lane_type: str = "VEHICLE"
    left_mark: str = ""
    right_mark: str = ""
    left_z_m: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    right_z_m: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    center_z_m: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))

    @property
    def has_z(self) -> bool:
        return bool(len(self.left_z_m) or len(self.right_z_m) or len(self.center_z_m))

    def polygon_xy(self) -> np.ndarray:
        """Lane polygon ring (open): left boundary forward, right boundary backward."""
        return np.concatenate([self.left_xy, self.right_xy[::-1]], axis=0)


@dataclass(frozen=True)
class MapPolygon:
    """A polygon ring (open: the closing vertex is implied), (n, 2) float64 in the map frame; ``z_m`` the (n,) vertex
    heights (map frame, m), empty = unknown."""

    poly_id: str
    xy: np.ndarray
    layer: str = "ROADBLOCK"  # ROADBLOCK | INTERSECTION | CARPARK_AREA | CROSSWALK
    z_m: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))


@dataclass(frozen=True)
class MapData:
    """Vector map of a log. ``drivable`` holds ROADBLOCK/INTERSECTION/CARPARK_AREA polygons. Heights are optional per
    element (:attr:`Lane.left_z_m`, :attr:`MapPolygon.z_m`); planning and labels use x, y only."""

    drivable: tuple[MapPolygon, ...] = ()
    lanes: tuple[Lane, ...] = ()
    crosswalks: tuple[MapPolygon, ...] = ()


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole camera (rectified, no distortion).

    Attributes:
        width, height: image size in pixels.
        K: (3, 3) intrinsics.
        ego_from_cam: (4, 4) pose of the camera optical frame (z forward, x right, y down) in ``base_link``.
        frame_id: the camera's TF frame.
    """

    width: int
    height: int
    K: np.ndarray
    ego_from_cam: np.ndarray
    frame_id: str = "cam_front"


@dataclass(frozen=True)
class LogSegment:
    """A whole driving log in memory (what importers produce and ``convert`` consumes).

    Ego poses are of ``base_link`` (the rear axle unless ``base_link_origin == "box_center"``) in the map frame.
    Planning is 2-D: roll and pitch are dropped at import, z is kept for rendering.

    Attributes:
        pose_time_ns: (T,) int64, strictly increasing.
        ego_xyz_m: (T, 3) float64.
        ego_yaw_rad: (T,) float64.
        agents: annotation snapshots.
        map: the vector map.
        camera: front-camera calibration, or None for a log without camera.
        image_time_ns: (I,) int64; ``image_jpeg`` the encoded frames.
        command_time_ns: (C,) int64; ``command`` (C,) int8 :class:`DrivingCommand` values.
        command_source: where the commands come from: ``"route"`` (a planned route) or ``"derived"`` (from the
            ego's own driven path, e.g. Argoverse 2, which has no route).
    """

    log_id: str
    dataset: str
    pose_time_ns: np.ndarray
    ego_xyz_m: np.ndarray
    ego_yaw_rad: np.ndarray
    agents: AgentFrames
    map: MapData
    command_time_ns: np.ndarray
    command: np.ndarray
    camera: CameraInfo | None = None
    image_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    image_jpeg: tuple[bytes, ...] = ()
    command_source: str = "route"
    ego: EgoSpec = PACIFICA
    map_name: str = ""
    base_link_origin: str = "rear_axle"
    time_epoch: str = "unix"
    license: str = ""
    source: str = ""

    def replace(self, **changes: object) -> LogSegment:
        return dataclasses.replace(self, **changes)

    @property
    def duration_s(self) -> float:
        return float(self.pose_time_ns[-1] - self.pose_time_ns[0]) * 1e-9 if len(self.pose_time_ns) else 0.0


REFERENCE_POSES: Final[int] = 41  # PDM-Closed's trajectory in a PlainScene: 0 .. 4 s at 0.1 s


@dataclass(frozen=True)
class PlainScene:
    """The world state of one scene as plain arrays: the label stage's input and a supported interchange format.

    Key names and layouts are those of ``navsim_golden/straight_scene.npz`` (docs/formats.md). Inside shards the
    frame is the t0 rear-axle (scene) frame; the labeler accepts any metric frame.

    Attributes:
        ego: (7,) t0 rear-axle pose ``[x, y, heading]`` plus ego-frame ``[vx, vy, ax, ay]`` (:class:`EgoCol`).
        agent_tokens: (N,) str track ids ("" for padding).
        agent_types: (N,) str object types (:data:`OBJECT_TYPES`, "" for padding).
        agent_states: (51, N, 7) float64 per 0.1 s frame, columns :class:`SceneAgentCol`.
        agent_valid: (51, N) bool.
        map_poly_xy: (P, 2) concatenated open rings; ``map_poly_offsets`` (M+1,) int64.
        map_poly_layer: (M,) str (:data:`MAP_LAYERS`); ``map_poly_id`` (M,) str.
        route_lane_ids: (R,) str on-route lane ids.
        centerline: (C, 3) route centerline ``x, y, heading``.
        red_light_ids: (L,) str ids of on-route lane connectors (``map_poly_id`` of LANE_CONNECTOR polygons) that
            have a traffic light; empty when the source has no traffic-light states (optional key).
        red_light_on: (F, L) bool, the light is red at 0.1 s frame f (zero-order hold of the source's states).
        speed_limit_mps: () float, the speed limit of the ego's starting lane (NaN = unknown: PDM-Closed's reference
            then uses its fallback speed; optional key).
        reference_poses: (41, 3) float64 PDM-Closed's trajectory for this scene (rear-axle poses at 0 .. 4 s in the
            labeler's local frame, the t0 rear-axle frame), planned once by ``convert`` and reused by every labeler
            call whose ``reference_key`` matches (:func:`pipeline.pdm.score.reference_key`); (0, 3) = none
            (optional key).
        reference_key: () str, what ``reference_poses`` was planned for (labeler version, mode, ego footprint, a
            digest of the scene's arrays).
    """

    ego: np.ndarray
    agent_tokens: np.ndarray
    agent_types: np.ndarray
    agent_states: np.ndarray
    agent_valid: np.ndarray
    map_poly_xy: np.ndarray
    map_poly_offsets: np.ndarray
    map_poly_layer: np.ndarray
    map_poly_id: np.ndarray
    route_lane_ids: np.ndarray
    centerline: np.ndarray
    red_light_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, "<U1"))
    red_light_on: np.ndarray = field(default_factory=lambda: np.zeros((AGENT_FRAMES, 0), bool))
    speed_limit_mps: np.ndarray = field(default_factory=lambda: np.array(np.nan))
    reference_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    reference_key: np.ndarray = field(default_factory=lambda: np.array(""))

    KEYS: tuple[str, ...] = (
        "ego",
        "agent_tokens",
        "agent_types",
        "agent_states",
        "agent_valid",
        "map_poly_xy",
        "map_poly_offsets",
        "map_poly_layer",
        "map_poly_id",
        "route_lane_ids",
        "centerline",
    )
    OPTIONAL_KEYS: tuple[str, ...] = ("red_light_ids", "red_light_on", "speed_limit_mps", "reference_poses",
                                      "reference_key")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The required keys, plus the optional ones when they hold anything."""
        out = {k: getattr(self, k) for k in self.KEYS}
        if len(self.red_light_ids):
            out.update(red_light_ids=self.red_light_ids, red_light_on=self.red_light_on)
        if np.isfinite(self.speed_limit_mps):
            out["speed_limit_mps"] = np.asarray(self.speed_limit_mps, np.float64)
        if len(self.reference_poses):
            out.update(reference_poses=np.asarray(self.reference_poses, np.float64),
                       reference_key=np.asarray(self.reference_key, str))
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray] | np.lib.npyio.NpzFile, source: str = "<arrays>") -> PlainScene:
        """Build from a mapping (e.g. ``np.load(path, allow_pickle=False)``), validating keys and shapes."""
        missing = [k for k in cls.KEYS if k not in arrays]
        if missing:
            raise ValueError(f"{source}: missing scene keys {missing}")
        vals = {k: np.asarray(arrays[k]) for k in cls.KEYS}
        has_lights = "red_light_ids" in arrays or "red_light_on" in arrays
        red_ids = np.asarray(arrays["red_light_ids"]) if "red_light_ids" in arrays else np.zeros(0, "<U1")
        red_on = np.asarray(arrays["red_light_on"]) if "red_light_on" in arrays else \
            np.zeros((vals["agent_states"].shape[0] if vals["agent_states"].ndim == 3 else AGENT_FRAMES, 0), bool)
        limit = np.asarray(arrays["speed_limit_mps"], np.float64) if "speed_limit_mps" in arrays else np.array(np.nan)
        ref = np.asarray(arrays["reference_poses"]) if "reference_poses" in arrays else np.zeros((0, 3))
        ref_key = np.asarray(arrays["reference_key"]) if "reference_key" in arrays else np.array("")
        n = vals["agent_tokens"].shape[0]
        checks = [
            ("ego", vals["ego"].shape == (7,)),
            ("agent_types", vals["agent_types"].shape == (n,)),
            ("agent_states", vals["agent_states"].ndim == 3 and vals["agent_states"].shape[1:] == (n, 7)),
            ("agent_valid", vals["agent_valid"].shape == vals["agent_states"].shape[:2]),
            ("map_poly_xy", vals["map_poly_xy"].ndim == 2 and vals["map_poly_xy"].shape[1] == 2),
            ("map_poly_offsets", vals["map_poly_offsets"].ndim == 1 and vals["map_poly_offsets"].shape[0] >= 1),
            ("map_poly_layer", vals["map_poly_layer"].shape == (vals["map_poly_offsets"].shape[0] - 1,)),
            ("map_poly_id", vals["map_poly_id"].shape == vals["map_poly_layer"].shape),
            ("centerline", vals["centerline"].ndim == 2 and vals["centerline"].shape[1] == 3),
            ("red_light_ids", red_ids.ndim == 1 and (red_ids.dtype.kind == "U" or red_ids.size == 0)),
            ("red_light_on", red_on.ndim == 2 and red_on.shape[1] == red_ids.shape[0]
             and red_on.dtype.kind in "bui" and (not has_lights or red_on.shape[0] >= 1)),
            ("speed_limit_mps", limit.shape == () and (np.isnan(limit) or 0 < limit < 100)),
            ("reference_poses", ref.shape in ((0, 3), (REFERENCE_POSES, 3)) and ref.dtype.kind == "f"),
            ("reference_key", ref_key.shape == () and ref_key.dtype.kind == "U"
             and (ref.size == 0) == (str(ref_key) == "")),
        ]
        bad = [k for k, ok in checks if not ok]
        if bad:
            vals_all = {**vals, "red_light_ids": red_ids, "red_light_on": red_on, "speed_limit_mps": limit,
                        "reference_poses": ref, "reference_key": ref_key}
            shapes = {k: vals_all[k].shape for k in bad}
            raise ValueError(f"{source}: bad shapes for {shapes}")
        for k in ("ego", "agent_states", "map_poly_xy", "centerline", "reference_poses"):
            arr = vals[k] if k != "reference_poses" else ref
            if k == "agent_states":
                arr = arr[vals["agent_valid"]]
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{source}: non-finite values in '{k}'")
        off = vals["map_poly_offsets"]
        if off[0] != 0 or off[-1] != vals["map_poly_xy"].shape[0] or np.any(np.diff(off) < 3):
            raise ValueError(f"{source}: 'map_poly_offsets' must start at 0, end at len(map_poly_xy) and give >= 3 "
                             "vertices per polygon")
        return cls(
            ego=vals["ego"].astype(np.float64),
            agent_tokens=vals["agent_tokens"].astype(str),
            agent_types=vals["agent_types"].astype(str),
            agent_states=vals["agent_states"].astype(np.float64),
            agent_valid=vals["agent_valid"].astype(bool),
            map_poly_xy=vals["map_poly_xy"].astype(np.float64),
            map_poly_offsets=vals["map_poly_offsets"].astype(np.int64),
            map_poly_layer=vals["map_poly_layer"].astype(str),
            map_poly_id=vals["map_poly_id"].astype(str),
            route_lane_ids=vals["route_lane_ids"].astype(str),
            centerline=vals["centerline"].astype(np.float64),
            red_light_ids=red_ids.astype(str),
            red_light_on=red_on.astype(bool),
            speed_limit_mps=limit,
            reference_poses=ref.astype(np.float64),
            reference_key=np.array(str(ref_key)),
        )

    def polygon(self, m: int) -> np.ndarray:
        return self.map_poly_xy[self.map_poly_offsets[m] : self.map_poly_offsets[m + 1]]


@dataclass(frozen=True)
class Observation:
    """What a planner may see at t0. Nothing here depends on anything after t0.

    Attributes:
        scene_id: ``<log_id>__<t0_ns>``.
        camera_jpegs: encoded front frames at t0-0.5 s and t0 (:data:`CAMERA_OFFSETS_S`).
        ego_history: (16, 7) float32, t0-1.5 s .. t0, columns :class:`EgoCol`, in the scene frame.
        ego_status: (5,) float32 at t0, columns :class:`EgoStatusCol`.
        driving_command: a :class:`DrivingCommand` value.
    """

    scene_id: str
    log_id: str
    t0_ns: int
    camera_jpegs: tuple[bytes, ...]
    ego_history: np.ndarray
    ego_status: np.ndarray
    driving_command: int


@dataclass(frozen=True)
class Scene:
    """One training/labelling sample at t0: the observation plus the future and the world state.

    Attributes:
        obs: the model's inputs.
        expert_future: (8, 3) float32 expert rear-axle poses at 0.5 .. 4.0 s, scene frame (:class:`PoseCol`).
        expert_future_10hz: (40, 3) float32, the same at 0.1 .. 4.0 s.
        future_jpeg: the front frame at t0 + 0.5 s (JEPA target; training only).
        world: agents 0..5 s, map and route in the scene frame (label/mining input).
        world_from_scene: (3,) float64 pose ``x, y, yaw`` of the scene frame in the log's map frame.
        lane_center_xy, lane_center_offsets, lane_center_id: lane centerlines (ragged) for rendering.
        ego_spec: the ego's dimensions.
        split: the dataset split the scene was assigned to.
    """

    obs: Observation
    expert_future: np.ndarray
    expert_future_10hz: np.ndarray
    future_jpeg: bytes
    world: PlainScene
    world_from_scene: np.ndarray
    lane_center_xy: np.ndarray
    lane_center_offsets: np.ndarray
    lane_center_id: np.ndarray
    ego_spec: EgoSpec = PACIFICA
    split: str = "train"

    @property
    def scene_id(self) -> str:
        return self.obs.scene_id
