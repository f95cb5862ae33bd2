"""Read and write driving logs in **dawam log layout v1** (MCAP, Foxglove well-known schemas).

One MCAP file holds one :class:`~pipeline.types.LogSegment`. The layout is specified in ``docs/log_format.md``;
in short:

* ``/tf`` (foxglove.FrameTransform): ``map → base_link`` ego pose at every pose time; ``/tf_static`` carries the
  camera extrinsic ``base_link → cam_front`` once (the reader accepts it on either topic).
* ``/markers/annotations`` (foxglove.SceneUpdate): complete-state agent snapshots, one cube per entity.
* ``/map/drivable_area``, ``/map/lanes``, ``/map/crosswalks`` (foxglove.SceneUpdate): the vector map, once at t0.
* ``/cam_front/image_rect_compressed`` (foxglove.CompressedImage, JPEG) and ``/cam_front/camera_info``
  (foxglove.CameraCalibration).
* ``/planning/driving_command``: custom JSON-schema ``dawam.DrivingCommand``.
* ``/odom`` (foxglove.Odometry): written for Foxglove users; the reader ignores its content.
* metadata record ``dawam.log_info``.

:func:`write_log` writes protobuf messages in zstd chunks, atomically and byte-deterministically. :func:`read_log`
accepts protobuf or json message encodings and zstd/lz4/uncompressed chunks, validates the layout and raises
:class:`LogValidationError` listing every problem found (file, topic, log time, what is wrong).

Yaw goes through a yaw-only quaternion ``(0, 0, sin(yaw/2), cos(yaw/2))`` and comes back as
``2·atan2(z, w)``: equal to the input within ~1e-15 rad for yaw in (-2π, 2π], congruent mod 2π otherwise.
Positions, box sizes, polygons and velocities are float64 and round-trip bit-exactly.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from pipeline.common import atomic_path
from pipeline.types import (
    DRIVABLE_LAYERS,
    LAYOUT_VERSION,
    OBJECT_TYPES,
    STATIC_TYPES,
    AgentCol,
    AgentFrames,
    CameraInfo,
    DrivingCommand,
    EgoSpec,
    Lane,
    LogSegment,
    MapData,
    MapPolygon,
)

__all__ = ["LOG_INFO_NAME", "LogProblem", "LogValidationError", "read_log", "write_log"]

LOG_INFO_NAME: Final[str] = "dawam.log_info"
COMMAND_SCHEMA_NAME: Final[str] = "dawam.DrivingCommand"
WRITER_LIBRARY: Final[str] = f"dawam-logio layout-v{LAYOUT_VERSION}"  # fixed: no versions/times → stable bytes
MAX_PROBLEMS: Final[int] = 50  # problems listed in a LogValidationError (the total is always counted)

MAP_FRAME: Final[str] = "map"
EGO_FRAME: Final[str] = "base_link"

TOPIC_TF: Final[str] = "/tf"
TOPIC_TF_STATIC: Final[str] = "/tf_static"
TOPIC_ODOM: Final[str] = "/odom"
TOPIC_ANNOTATIONS: Final[str] = "/markers/annotations"
TOPIC_DRIVABLE: Final[str] = "/map/drivable_area"
TOPIC_LANES: Final[str] = "/map/lanes"
TOPIC_CROSSWALKS: Final[str] = "/map/crosswalks"
TOPIC_IMAGE: Final[str] = "/cam_front/image_rect_compressed"
TOPIC_CAMERA_INFO: Final[str] = "/cam_front/camera_info"
TOPIC_COMMAND: Final[str] = "/planning/driving_command"
COMMAND_SOURCES: Final[tuple[str, ...]] = ("route", "derived")
METADATA_TOPIC: Final[str] = f"metadata {LOG_INFO_NAME}"  # how metadata problems are labelled

# Accepted schema names per known topic (other topics are ignored).
TOPIC_SCHEMAS: Final[dict[str, tuple[str, ...]]] = {
    TOPIC_TF: ("foxglove.FrameTransform", "foxglove.FrameTransforms"),
    TOPIC_TF_STATIC: ("foxglove.FrameTransform", "foxglove.FrameTransforms"),
    TOPIC_ODOM: ("foxglove.Odometry",),
    TOPIC_ANNOTATIONS: ("foxglove.SceneUpdate",),
    TOPIC_DRIVABLE: ("foxglove.SceneUpdate",),
    TOPIC_LANES: ("foxglove.SceneUpdate",),
    TOPIC_CROSSWALKS: ("foxglove.SceneUpdate",),
    TOPIC_IMAGE: ("foxglove.CompressedImage",),
    TOPIC_CAMERA_INFO: ("foxglove.CameraCalibration",),
    TOPIC_COMMAND: (COMMAND_SCHEMA_NAME,),
    "/planning/route": ("foxglove.PosesInFrame",),
    "/gps": ("foxglove.LocationFix",),
    "/drivable_area": ("foxglove.Grid",),
}
REQUIRED_TOPICS: Final[tuple[str, ...]] = (TOPIC_TF, TOPIC_ANNOTATIONS, TOPIC_DRIVABLE, TOPIC_LANES, TOPIC_COMMAND)
# Topics whose content the reader does not decode (only the schema name is checked).
_UNDECODED_TOPICS: Final[frozenset[str]] = frozenset({TOPIC_ODOM, "/planning/route", "/gps", "/drivable_area"})

# Protobuf classes by schema name, for the json decoder (json-encoded logs carry no descriptors).
_PB_CLASSES: Final[dict[str, type]] = {
    c.DESCRIPTOR.full_name: c
    for c in (FrameTransform, FrameTransforms, Odometry, SceneUpdate, CompressedImage, CameraCalibration,
              PosesInFrame, LocationFix, Grid)
}

COMMAND_JSON_SCHEMA: Final[dict[str, Any]] = {
    "title": COMMAND_SCHEMA_NAME,
    "description": "High-level driving command (dawam log layout v1); value order matches NAVSIM's one-hot.",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
        },
        "command": {"type": "string", "enum": [c.name for c in DrivingCommand]},
        "source": {"type": "string", "enum": ["route", "derived"]},
    },
    "required": ["timestamp", "command"],
}

LOG_INFO_KEYS: Final[tuple[str, ...]] = (
    "dataset", "log_id", "map_name", "ego_length_m", "ego_width_m", "ego_height_m", "rear_axle_to_center_m",
    "wheel_base_m", "base_link_origin", "time_epoch", "license", "source", "dawam_layout_version",
)
BASE_LINK_ORIGINS: Final[tuple[str, ...]] = ("rear_axle", "box_center")
_EGO_KEYS: Final[dict[str, str]] = {  # metadata key -> EgoSpec field
    "ego_length_m": "length_m", "ego_width_m": "width_m", "ego_height_m": "height_m",
    "rear_axle_to_center_m": "rear_axle_to_center_m", "wheel_base_m": "wheel_base_m",
}

# Display colours (RGBA 0..1) so the log looks right in Foxglove; the reader ignores them.
_CATEGORY_RGBA: Final[dict[str, tuple[float, float, float, float]]] = {
    "vehicle": (0.2, 0.5, 1.0, 0.6), "pedestrian": (1.0, 0.4, 0.1, 0.8), "bicycle": (0.9, 0.1, 0.8, 0.8),
    "traffic_cone": (1.0, 0.6, 0.0, 0.9), "barrier": (0.7, 0.7, 0.7, 0.9), "czone_sign": (1.0, 0.9, 0.0, 0.9),
    "generic_object": (0.6, 0.6, 0.6, 0.8),
}
_DRIVABLE_RGBA: Final = (0.3, 0.8, 0.3, 1.0)
_LANE_RGBA: Final = ((0.9, 0.9, 0.9, 1.0), (0.9, 0.9, 0.9, 1.0), (1.0, 0.85, 0.2, 0.7))  # left, right, centre
_CROSSWALK_RGBA: Final = (1.0, 1.0, 1.0, 1.0)
_LINE_THICKNESS_M: Final[float] = 0.15


# ----------------------------------------------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class LogProblem:
    """One validation problem: which file, which topic (or metadata record), at which log time, what is wrong."""

    file: str
    topic: str
    log_time_ns: int | None
    message: str

    def __str__(self) -> str:
        t = "n/a" if self.log_time_ns is None else f"{self.log_time_ns} ns"
        return f"{self.file}: topic {self.topic}, log_time {t}: {self.message}"


class LogValidationError(ValueError):
    """A log violates dawam layout v1. ``problems`` lists what was found (at most :data:`MAX_PROBLEMS`)."""

    def __init__(self, path: str | Path, problems: Sequence[LogProblem], total: int | None = None):
        self.path = str(path)
        self.problems = tuple(problems)
        self.total = len(self.problems) if total is None else total
        lines = [f"{self.path}: {self.total} problem(s) with dawam log layout v{LAYOUT_VERSION}:"]
        lines += [f"  - {p}" for p in self.problems]
        if self.total > len(self.problems):
            lines.append(f"  ... and {self.total - len(self.problems)} more")
        super().__init__("\n".join(lines))

    def __reduce__(self) -> tuple[Any, ...]:  # picklable across worker processes
        return (type(self), (self.path, self.problems, self.total))


class _Problems:
    """Collects problems for one file, keeping the first :data:`MAX_PROBLEMS` and counting the rest."""

    def __init__(self, file: str):
        self.file = file
        self.items: list[LogProblem] = []
        self.total = 0

    def add(self, topic: str, log_time_ns: int | None, message: str) -> None:
        self.total += 1
        if len(self.items) < MAX_PROBLEMS:
            self.items.append(LogProblem(self.file, topic, None if log_time_ns is None else int(log_time_ns),
                                         message))

    def raise_if_any(self) -> None:
        if self.total:
            raise LogValidationError(self.file, self.items, self.total)


# ----------------------------------------------------------------------------------------------------------------
# Rotations


def yaw_to_quat_xyzw(yaw_rad: np.ndarray) -> np.ndarray:
    """(...,) yaw about z → (..., 4) unit quaternions ``x, y, z, w``."""
    half = 0.5 * np.asarray(yaw_rad, np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quat_xyzw_to_yaw(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions ``x, y, z, w`` → (...,) yaw about z (rad).

    Yaw-only quaternions (x = y = 0) use ``2·atan2(z, w)``, which inverts :func:`yaw_to_quat_xyzw` to ~1 ulp over
    (-2π, 2π]; general ones drop roll and pitch (ZYX yaw, in (-π, π]).
    """
    q = np.asarray(q_xyzw, np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    yaw_only = 2.0 * np.arctan2(z, w)
    general = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.where((x == 0.0) & (y == 0.0), yaw_only, general)


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix → (4,) unit quaternion ``x, y, z, w`` (Shepperd's method, numerically stable)."""
    R = np.asarray(R, np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q_arr = np.asarray(q, np.float64)
    return q_arr / np.linalg.norm(q_arr)


def quat_xyzw_to_rotmat(q_xyzw: np.ndarray) -> np.ndarray:
    """(4,) quaternion ``x, y, z, w`` (normalised here) → (3, 3) rotation matrix."""
    x, y, z, w = np.asarray(q_xyzw, np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# ----------------------------------------------------------------------------------------------------------------
# JSON encoding (foxglove conventions: times {sec, nsec}, bytes base64, enums as integers)

_TIME_TYPES: Final = frozenset({"google.protobuf.Timestamp", "google.protobuf.Duration"})


def _json_to_pb(obj: dict[str, Any], msg: Any) -> Any:
    """Fill protobuf ``msg`` from a foxglove-convention JSON object; unknown keys are ignored."""
    fields = msg.DESCRIPTOR.fields_by_name
    for key, val in obj.items():
        fd = fields.get(key)
        if fd is None or val is None:
            continue
        if fd.message_type is not None:
            if fd.is_repeated:
                container = getattr(msg, key)
                for item in val:
                    _json_to_pb(item, container.add())
            elif fd.message_type.full_name in _TIME_TYPES:
                sub = getattr(msg, key)
                sub.seconds, sub.nanos = int(val.get("sec", 0)), int(val.get("nsec", 0))
            else:
                _json_to_pb(val, getattr(msg, key))
        elif fd.type == fd.TYPE_BYTES:
            setattr(msg, key, base64.b64decode(val))
        elif fd.enum_type is not None and isinstance(val, str):
            setattr(msg, key, fd.enum_type.values_by_name[val].number)
        elif fd.is_repeated:
            getattr(msg, key).extend(val)
        else:
            setattr(msg, key, val)
    return msg


def _pb_to_json(msg: Any) -> dict[str, Any]:
    """Protobuf message → foxglove-convention JSON object (set fields only)."""
    out: dict[str, Any] = {}
    for fd, val in msg.ListFields():
        if fd.message_type is not None:
            if fd.is_repeated:
                out[fd.name] = [_pb_to_json(v) for v in val]
            elif fd.message_type.full_name in _TIME_TYPES:
                out[fd.name] = {"sec": val.seconds, "nsec": val.nanos}
            else:
                out[fd.name] = _pb_to_json(val)
        elif fd.type == fd.TYPE_BYTES:
            out[fd.name] = base64.b64encode(val).decode("ascii")
        elif fd.is_repeated:
            out[fd.name] = list(val)
        else:
            out[fd.name] = val
    return out


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes ``json`` messages: foxglove schemas into the same protobuf classes, ``dawam.DrivingCommand`` to dict."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json" or schema is None:
            return None
        if schema.name == COMMAND_SCHEMA_NAME:
            return json.loads
        cls = _PB_CLASSES.get(schema.name)
        if cls is None:
            return None
        return lambda data: _json_to_pb(json.loads(data), cls())


# ----------------------------------------------------------------------------------------------------------------
# Writing


def _kv(key: str, value: str) -> KeyValuePair:
    return KeyValuePair(key=key, value=value)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _set_time(stamp: Any, t_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _line(kind: int, xy: np.ndarray, z_m: float, rgba: tuple[float, float, float, float]) -> LinePrimitive:
    line = LinePrimitive(type=kind, thickness=_LINE_THICKNESS_M, color=_color(rgba))
    line.pose.orientation.w = 1.0
    line.points.extend([Point3(x=x, y=y, z=z_m) for x, y in np.asarray(xy, np.float64).tolist()])
    return line


def _map_entity(entity_id: str, t_ns: int, lines: list[LinePrimitive], metadata: dict[str, str]) -> SceneEntity:
    ent = SceneEntity(frame_id=MAP_FRAME, id=entity_id, lines=lines,
                      metadata=[_kv(k, v) for k, v in metadata.items()])
    _set_time(ent.timestamp, t_ns)
    return ent


def _check_log(log: LogSegment) -> list[str]:
    """Problems that would make ``log`` an invalid layout-v1 file (empty when fine)."""
    bad: list[str] = []

    def increasing(name: str, t: np.ndarray) -> None:
        t = np.asarray(t)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            bad.append(f"{name} must be a 1-D integer array")
        elif t.size and (t[0] < 0 or np.any(np.diff(t) <= 0)):
            bad.append(f"{name} must be non-negative and strictly increasing")

    T = len(log.pose_time_ns)
    increasing("pose_time_ns", log.pose_time_ns)
    if T == 0:
        bad.append("pose_time_ns is empty")
    if np.shape(log.ego_xyz_m) != (T, 3) or np.shape(log.ego_yaw_rad) != (T,):
        bad.append(f"ego_xyz_m {np.shape(log.ego_xyz_m)} / ego_yaw_rad {np.shape(log.ego_yaw_rad)} must be "
                   f"({T}, 3) / ({T},)")
    elif not (np.all(np.isfinite(log.ego_xyz_m)) and np.all(np.isfinite(log.ego_yaw_rad))):
        bad.append("non-finite ego pose")
    ag = log.agents
    increasing("agents.time_ns", ag.time_ns)
    if ag.num_frames == 0:
        bad.append("agents has no frames: write one (possibly empty) snapshot per annotation time")
    A = len(ag.track_id)
    fs = np.asarray(ag.frame_start)
    if fs.shape != (ag.num_frames + 1,) or fs[0] != 0 or fs[-1] != A or np.any(np.diff(fs) < 0):
        bad.append("agents.frame_start must be (F+1,) non-decreasing from 0 to len(track_id)")
    elif np.shape(ag.state) != (A, len(AgentCol)) or np.shape(ag.category) != (A,):
        bad.append(f"agents.state {np.shape(ag.state)} / category {np.shape(ag.category)} must be ({A}, 9) / ({A},)")
    else:
        geom = ag.state[:, AgentCol.CX:AgentCol.HEIGHT + 1]
        if not np.all(np.isfinite(geom)):
            bad.append("non-finite agent box (centre, yaw or size)")
        if np.any(geom[:, AgentCol.LENGTH:] <= 0):
            bad.append("agent box sizes must be > 0")
        if np.any(np.isinf(ag.state[:, AgentCol.VX:])):
            bad.append("infinite agent velocity (use NaN for unknown)")
        unknown = sorted(set(np.asarray(ag.category).tolist()) - set(OBJECT_TYPES))
        if unknown:
            bad.append(f"unknown agent categories {unknown} (allowed: {list(OBJECT_TYPES)})")
        if A:
            frame_of_row = np.repeat(np.arange(ag.num_frames), np.diff(fs))
            keys = np.char.add(np.char.add(frame_of_row.astype(str), "\x00"), np.asarray(ag.track_id).astype(str))
            if np.unique(keys).size != A:
                bad.append("duplicate track ids within an agent frame")
            if np.any(np.char.str_len(np.asarray(ag.track_id).astype(str)) == 0):
                bad.append("empty track id")
    for kind, polys in (("drivable", log.map.drivable), ("crosswalk", log.map.crosswalks)):
        for p in polys:
            xy = np.asarray(p.xy)
            if xy.ndim != 2 or xy.shape[0] < 3 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
                bad.append(f"{kind} polygon {p.poly_id!r} needs >= 3 finite (x, y) vertices, got {xy.shape}")
        ids = [p.poly_id for p in polys]
        if len(set(ids)) != len(ids):
            bad.append(f"duplicate {kind} polygon ids")
    for p in log.map.drivable:
        if p.layer not in DRIVABLE_LAYERS:
            bad.append(f"drivable polygon {p.poly_id!r} has layer {p.layer!r}, expected one of {DRIVABLE_LAYERS}")
    lane_ids = [ln.lane_id for ln in log.map.lanes]
    if len(set(lane_ids)) != len(lane_ids):
        bad.append("duplicate lane ids")
    for ln in log.map.lanes:
        if "," in ln.lane_id or not ln.lane_id:
            bad.append(f"lane id {ln.lane_id!r} must be non-empty and contain no comma")
        for name in ("left_xy", "right_xy", "center_xy"):
            xy = np.asarray(getattr(ln, name))
            if xy.ndim != 2 or xy.shape[0] < 2 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
                bad.append(f"lane {ln.lane_id!r} {name} needs >= 2 finite (x, y) points, got {xy.shape}")
    increasing("command_time_ns", log.command_time_ns)
    if log.command_source not in COMMAND_SOURCES:
        bad.append(f"command_source {log.command_source!r} must be one of {list(COMMAND_SOURCES)}")
    if np.shape(log.command) != np.shape(log.command_time_ns):
        bad.append("command and command_time_ns lengths differ")
    elif np.any((np.asarray(log.command) < 0) | (np.asarray(log.command) > max(DrivingCommand))):
        bad.append("command values must be DrivingCommand values 0..3")
    increasing("image_time_ns", log.image_time_ns)
    if len(log.image_jpeg) != len(log.image_time_ns):
        bad.append("image_jpeg and image_time_ns lengths differ")
    if len(log.image_jpeg) and log.camera is None:
        bad.append("images need a camera (LogSegment.camera is None)")
    if log.camera is not None:
        cam = log.camera
        R = np.asarray(cam.ego_from_cam, np.float64)[:3, :3]
        if np.shape(cam.K) != (3, 3) or not np.all(np.isfinite(cam.K)):
            bad.append("camera.K must be a finite (3, 3) matrix")
        if np.shape(cam.ego_from_cam) != (4, 4) or not np.all(np.isfinite(cam.ego_from_cam)) or not np.allclose(
                R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            bad.append("camera.ego_from_cam must be a finite (4, 4) rigid transform")
        if cam.width <= 0 or cam.height <= 0:
            bad.append("camera width/height must be > 0")
    if log.base_link_origin not in BASE_LINK_ORIGINS:
        bad.append(f"base_link_origin {log.base_link_origin!r} must be one of {BASE_LINK_ORIGINS}")
    return bad


def _log_info(log: LogSegment) -> dict[str, str]:
    ego = log.ego
    info = {
        "dataset": log.dataset, "log_id": log.log_id, "map_name": log.map_name,
        "base_link_origin": log.base_link_origin, "time_epoch": log.time_epoch, "license": log.license,
        "source": log.source, "dawam_layout_version": str(LAYOUT_VERSION),
    }
    info.update({k: repr(float(getattr(ego, f))) for k, f in _EGO_KEYS.items()})
    return dict(sorted(info.items()))


def _encode_log(log: LogSegment) -> list[tuple[int, str, Any]]:
    """Every message of ``log`` as ``(log_time_ns, topic, message)`` in a deterministic order."""
    out: list[tuple[int, str, Any]] = []
    pose_t = np.asarray(log.pose_time_ns, np.int64)
    xyz = np.asarray(log.ego_xyz_m, np.float64)
    yaw = np.asarray(log.ego_yaw_rad, np.float64)
    q = yaw_to_quat_xyzw(yaw)
    t0 = int(pose_t[0])

    # Ego pose and odometry (body-frame velocity by finite differences, for display only).
    if len(pose_t) >= 2:
        t_s = (pose_t - pose_t[0]) * 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):  # only an unchecked (invalid) log can have dt = 0
            v_map = np.gradient(xyz, t_s, axis=0)
            yaw_rate = np.gradient(np.unwrap(yaw), t_s)
    else:
        v_map, yaw_rate = np.zeros_like(xyz), np.zeros_like(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    with np.errstate(invalid="ignore"):
        v_body = np.stack([c * v_map[:, 0] + s * v_map[:, 1], -s * v_map[:, 0] + c * v_map[:, 1], v_map[:, 2]], -1)
    for i, t in enumerate(pose_t.tolist()):
        (x, y, z), (qx, qy, qz, qw) = xyz[i].tolist(), q[i].tolist()
        tf = FrameTransform(parent_frame_id=MAP_FRAME, child_frame_id=EGO_FRAME)
        _set_time(tf.timestamp, t)
        tf.translation.x, tf.translation.y, tf.translation.z = x, y, z
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = qx, qy, qz, qw
        out.append((t, TOPIC_TF, tf))
        od = Odometry(frame_id=MAP_FRAME, body_frame_id=EGO_FRAME)
        _set_time(od.timestamp, t)
        od.pose.position.x, od.pose.position.y, od.pose.position.z = x, y, z
        od.pose.orientation.x, od.pose.orientation.y, od.pose.orientation.z, od.pose.orientation.w = qx, qy, qz, qw
        od.linear_velocity.x, od.linear_velocity.y, od.linear_velocity.z = v_body[i].tolist()
        od.angular_velocity.z = float(yaw_rate[i])
        out.append((t, TOPIC_ODOM, od))

    # Agents: complete-state snapshots; a leading delete-all makes Foxglove show exactly this snapshot.
    ag = log.agents
    state = np.asarray(ag.state, np.float64)
    aq = yaw_to_quat_xyzw(state[:, AgentCol.YAW]).tolist()
    rows = state.tolist()
    vel = state[:, AgentCol.VX:AgentCol.VY + 1]
    vel_str = [[("" if math.isnan(v) else repr(v)) for v in r] for r in vel.tolist()]
    track_ids = np.asarray(ag.track_id).astype(str).tolist()
    cats = np.asarray(ag.category).astype(str).tolist()
    colors = {k: _color(v) for k, v in _CATEGORY_RGBA.items()}
    for f, t in enumerate(np.asarray(ag.time_ns, np.int64).tolist()):
        upd = SceneUpdate()
        dele = upd.deletions.add(type=SceneEntityDeletion.ALL)
        _set_time(dele.timestamp, t)
        for r in range(int(ag.frame_start[f]), int(ag.frame_start[f + 1])):
            row, cat = rows[r], cats[r]
            cube = CubePrimitive(color=colors[cat])
            cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = row[0], row[1], row[2]
            cube.pose.orientation.z, cube.pose.orientation.w = aq[r][2], aq[r][3]
            cube.size.x, cube.size.y, cube.size.z = row[AgentCol.LENGTH], row[AgentCol.WIDTH], row[AgentCol.HEIGHT]
            ent = upd.entities.add(frame_id=MAP_FRAME, id=track_ids[r], cubes=[cube], metadata=[
                _kv("category", cat), _kv("vx", vel_str[r][0]), _kv("vy", vel_str[r][1]),
                _kv("static", "1" if cat in STATIC_TYPES else "0"), _kv("source", "gt")])
            _set_time(ent.timestamp, t)
        out.append((t, TOPIC_ANNOTATIONS, upd))

    # Map once at t0; drawn at the ego's median height so it shows under the car in Foxglove (the reader drops z).
    map_z = float(np.median(xyz[:, 2]))
    da = SceneUpdate(entities=[
        _map_entity(f"da/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, map_z, _DRIVABLE_RGBA)],
                    {"kind": "drivable_area", "layer": p.layer}) for p in log.map.drivable])
    out.append((t0, TOPIC_DRIVABLE, da))
    lanes = SceneUpdate(entities=[
        _map_entity(f"lane/{ln.lane_id}", t0,
                    [_line(LinePrimitive.LINE_STRIP, xy, map_z, rgba)
                     for xy, rgba in zip((ln.left_xy, ln.right_xy, ln.center_xy), _LANE_RGBA)],
                    {"lane_type": ln.lane_type, "is_intersection": "1" if ln.is_intersection else "0",
                     "predecessors": ",".join(ln.predecessors), "successors": ",".join(ln.successors),
                     "left_neighbor": ln.left_neighbor, "right_neighbor": ln.right_neighbor,
                     "left_mark": ln.left_mark, "right_mark": ln.right_mark}) for ln in log.map.lanes])
    out.append((t0, TOPIC_LANES, lanes))
    cw = SceneUpdate(entities=[
        _map_entity(f"cw/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, map_z, _CROSSWALK_RGBA)],
                    {"kind": "crosswalk", "layer": "CROSSWALK"}) for p in log.map.crosswalks])
    out.append((t0, TOPIC_CROSSWALKS, cw))

    # Camera: extrinsic once on /tf_static, calibration once, then the frames.
    if log.camera is not None:
        cam = log.camera
        img_t = np.asarray(log.image_time_ns, np.int64)
        t_cam = int(min(t0, int(img_t[0]))) if len(img_t) else t0
        ext = np.asarray(cam.ego_from_cam, np.float64)
        tf = FrameTransform(parent_frame_id=EGO_FRAME, child_frame_id=cam.frame_id)
        _set_time(tf.timestamp, t_cam)
        tf.translation.x, tf.translation.y, tf.translation.z = ext[:3, 3].tolist()
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = rotmat_to_quat_xyzw(ext[:3, :3]).tolist()
        out.append((t_cam, TOPIC_TF_STATIC, tf))
        K = np.asarray(cam.K, np.float64)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        calib = CameraCalibration(frame_id=cam.frame_id, width=int(cam.width), height=int(cam.height),
                                  distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                                  R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
        _set_time(calib.timestamp, t_cam)
        out.append((t_cam, TOPIC_CAMERA_INFO, calib))
        for t, jpeg in zip(img_t.tolist(), log.image_jpeg):
            img = CompressedImage(frame_id=cam.frame_id, data=bytes(jpeg), format="jpeg")
            _set_time(img.timestamp, t)
            out.append((t, TOPIC_IMAGE, img))

    for t, cmd in zip(np.asarray(log.command_time_ns, np.int64).tolist(), np.asarray(log.command).tolist()):
        sec, nsec = divmod(t, 1_000_000_000)
        out.append((t, TOPIC_COMMAND, {"timestamp": {"sec": sec, "nsec": nsec},
                                       "command": DrivingCommand(cmd).name, "source": log.command_source}))
    return out


# Channel registration order (fixed, so channel ids and bytes are stable).
_WRITE_TOPICS: Final[tuple[str, ...]] = (
    TOPIC_TF_STATIC, TOPIC_TF, TOPIC_ODOM, TOPIC_DRIVABLE, TOPIC_LANES, TOPIC_CROSSWALKS, TOPIC_CAMERA_INFO,
    TOPIC_IMAGE, TOPIC_ANNOTATIONS, TOPIC_COMMAND,
)


def write_log(log: LogSegment, path: str | Path) -> None:
    """Write ``log`` to ``path`` in dawam log layout v1 (protobuf, zstd chunks).

    Atomic (temporary file, then rename) and deterministic: the same ``LogSegment`` gives byte-identical files.

    The ``source`` field of every driving command is ``log.command_source``.

    Raises:
        ValueError: the log has inconsistent shapes or values that layout v1 forbids (all listed).
    """
    _write_log(log, Path(path))


def _write_log(log: LogSegment, path: Path, *, compression: str = "zstd",
               message_encoding: str = "protobuf", check: bool = True,
               skip_topics: Iterable[str] = (), skip_metadata: bool = False) -> None:
    """:func:`write_log` with knobs for tests: ``check=False`` writes invalid logs, ``message_encoding="json"`` and
    ``compression="lz4"|"none"`` exercise the reader's other paths, ``skip_*`` drop parts of the layout."""
    if check:
        bad = _check_log(log)
        if bad:
            raise ValueError(f"write_log {path} (log {log.log_id!r}): " + "; ".join(bad))
    skip = set(skip_topics)
    records = [r for r in _encode_log(log) if r[1] not in skip]
    rank = {t: i for i, t in enumerate(_WRITE_TOPICS)}
    records.sort(key=lambda r: (r[0], rank[r[1]]))  # stable: keeps per-topic order of equal times
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    present = {r[1] for r in records}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = McapWriter(f, compression=comp)
        writer.start(profile="", library=WRITER_LIBRARY)
        channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        samples = {r[1]: r[2] for r in reversed(records)}
        for topic in _WRITE_TOPICS:
            if topic not in present:
                continue
            sample = samples[topic]
            if topic == TOPIC_COMMAND:
                name, s_enc, m_enc = COMMAND_SCHEMA_NAME, "jsonschema", "json"
                data = json.dumps(COMMAND_JSON_SCHEMA, sort_keys=True).encode()
            else:
                name = type(sample).DESCRIPTOR.full_name
                if message_encoding == "json":
                    s_enc, m_enc = "jsonschema", "json"
                    data = json.dumps({"title": name, "type": "object"}).encode()
                else:
                    s_enc, m_enc = "protobuf", "protobuf"
                    data = build_file_descriptor_set(type(sample)).SerializeToString(deterministic=True)
            key = f"{name}|{m_enc}"
            if key not in schema_ids:
                schema_ids[key] = writer.register_schema(name=name, encoding=s_enc, data=data)
            channels[topic] = writer.register_channel(topic=topic, message_encoding=m_enc,
                                                      schema_id=schema_ids[key])
        seq = dict.fromkeys(channels, 0)
        for t, topic, msg in records:
            if isinstance(msg, dict):
                data = json.dumps(msg, sort_keys=True, separators=(",", ":")).encode()
            elif message_encoding == "json":
                data = json.dumps(_pb_to_json(msg), separators=(",", ":")).encode()
            else:
                data = msg.SerializeToString(deterministic=True)
            writer.add_message(channel_id=channels[topic], log_time=t, data=data, publish_time=t,
                               sequence=seq[topic])
            seq[topic] += 1
        if not skip_metadata:
            writer.add_metadata(LOG_INFO_NAME, _log_info(log))
        writer.finish()
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a log is data to share


# ----------------------------------------------------------------------------------------------------------------
# Reading


@dataclass
class _Msg:
    log_time_ns: int
    decoded: Any


def _finite_rows(values: np.ndarray) -> np.ndarray:
    """(N, C) → (N,) bool, True where every value of the row is finite."""
    return np.all(np.isfinite(values), axis=1) if values.size else np.ones(len(values), bool)


def _check_order(problems: _Problems, topic: str, times_ns: np.ndarray, what: str = "") -> None:
    """Report duplicate and decreasing log times (``times_ns`` in file order)."""
    if len(times_ns) < 2:
        return
    d = np.diff(times_ns)
    for i in np.flatnonzero(d <= 0).tolist():
        kind = "duplicate" if d[i] == 0 else "non-monotonic"
        problems.add(topic, times_ns[i + 1], f"{kind} timestamp{what}: follows {times_ns[i]} ns")


def _meta(entity: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in entity.metadata}


def _float_or_nan(s: str) -> float:
    return math.nan if s == "" else float(s)


def _points_xy(line: Any) -> np.ndarray:
    pts = line.points
    return np.array([(p.x, p.y) for p in pts], np.float64).reshape(len(pts), 2)


def _check_line_pose(problems: _Problems, topic: str, t: int, ent_id: str, line: Any) -> None:
    if line.HasField("pose"):
        p, o = line.pose.position, line.pose.orientation
        if (p.x, p.y, p.z, o.x, o.y, o.z) != (0.0,) * 6 or o.w not in (0.0, 1.0):
            problems.add(topic, t, f"entity {ent_id!r}: line primitives must have an identity pose (points are in "
                                   "the map frame)")


def _read_polygons(problems: _Problems, topic: str, msg: _Msg, prefix: str, default_layer: str,
                   allowed_layers: Sequence[str]) -> tuple[MapPolygon, ...]:
    t = msg.log_time_ns
    out = []
    seen: set[str] = set()
    for ent in msg.decoded.entities:
        if ent.id in seen:
            problems.add(topic, t, f"duplicate entity id {ent.id!r}")
        seen.add(ent.id)
        if not ent.lines:
            problems.add(topic, t, f"entity {ent.id!r} has no line primitive")
            continue
        _check_line_pose(problems, topic, t, ent.id, ent.lines[0])
        xy = _points_xy(ent.lines[0])
        if xy.shape[0] < 3:
            problems.add(topic, t, f"polygon {ent.id!r} has {xy.shape[0]} vertices (needs >= 3)")
        if not np.all(np.isfinite(xy)):
            problems.add(topic, t, f"polygon {ent.id!r} has NaN/inf vertices")
        layer = _meta(ent).get("layer", default_layer)
        if layer not in allowed_layers:
            problems.add(topic, t, f"polygon {ent.id!r} has layer {layer!r}, expected one of {list(allowed_layers)}")
        pid = ent.id[len(prefix):] if ent.id.startswith(prefix) else ent.id
        out.append(MapPolygon(poly_id=pid, xy=xy, layer=layer))
    return tuple(out)


def _read_lanes(problems: _Problems, msg: _Msg) -> tuple[Lane, ...]:
    topic, t = TOPIC_LANES, msg.log_time_ns
    out = []
    seen: set[str] = set()
    for ent in msg.decoded.entities:
        if ent.id in seen:
            problems.add(topic, t, f"duplicate entity id {ent.id!r}")
        seen.add(ent.id)
        if len(ent.lines) < 3:
            problems.add(topic, t, f"lane {ent.id!r} has {len(ent.lines)} lines (needs [left, right, centerline])")
            continue
        lines = []
        for name, line in zip(("left", "right", "centerline"), ent.lines[:3]):
            _check_line_pose(problems, topic, t, ent.id, line)
            xy = _points_xy(line)
            if xy.shape[0] < 2:
                problems.add(topic, t, f"lane {ent.id!r} {name} has {xy.shape[0]} points (needs >= 2)")
            if not np.all(np.isfinite(xy)):
                problems.add(topic, t, f"lane {ent.id!r} {name} has NaN/inf points")
            lines.append(xy)
        md = _meta(ent)

        def ids(key: str) -> tuple[str, ...]:
            return tuple(s for s in md.get(key, "").split(",") if s)

        out.append(Lane(
            lane_id=ent.id[len("lane/"):] if ent.id.startswith("lane/") else ent.id,
            left_xy=lines[0], right_xy=lines[1], center_xy=lines[2],
            is_intersection=md.get("is_intersection", "0").strip().lower() in ("1", "true"),
            predecessors=ids("predecessors"), successors=ids("successors"),
            left_neighbor=md.get("left_neighbor", ""), right_neighbor=md.get("right_neighbor", ""),
            lane_type=md.get("lane_type", "VEHICLE"), left_mark=md.get("left_mark", ""),
            right_mark=md.get("right_mark", ""),
        ))
    return tuple(out)


def _read_agents(problems: _Problems, msgs: list[_Msg]) -> AgentFrames:
    topic = TOPIC_ANNOTATIONS
    times = np.array([m.log_time_ns for m in msgs], np.int64)
    counts, ids, cats, rows, vel_txt = [], [], [], [], []
    for m in msgs:
        n = 0
        seen: set[str] = set()
        for ent in m.decoded.entities:
            if ent.id in seen:
                problems.add(topic, m.log_time_ns, f"duplicate entity id {ent.id!r}")
            seen.add(ent.id)
            if not ent.cubes:
                problems.add(topic, m.log_time_ns, f"entity {ent.id!r} has no cube primitive")
                continue
            c = ent.cubes[0]
            p, o, s = c.pose.position, c.pose.orientation, c.size
            md = _meta(ent)
            rows.append((p.x, p.y, p.z, o.x, o.y, o.z, o.w, s.x, s.y, s.z))
            vel_txt.append((md.get("vx", ""), md.get("vy", "")))
            ids.append(ent.id)
            cats.append(md.get("category", ""))
            n += 1
        counts.append(n)
    raw = np.array(rows, np.float64).reshape(len(rows), 10)
    row_t = np.repeat(times, counts)
    vel = np.full((len(rows), 2), np.nan)
    for r, (vx, vy) in enumerate(vel_txt):
        try:
            vel[r] = _float_or_nan(vx), _float_or_nan(vy)
        except ValueError:
            problems.add(topic, row_t[r], f"agent {ids[r]!r}: velocity metadata vx={vx!r} vy={vy!r} is not a number")
    given = np.array([(a != "", b != "") for a, b in vel_txt], bool).reshape(len(rows), 2)
    for r in np.flatnonzero(~_finite_rows(raw)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: NaN/inf in box pose or size")
    for r in np.flatnonzero(np.any(raw[:, 7:10] <= 0, axis=1)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: box size {raw[r, 7:10].tolist()} must be > 0")
    for r in np.flatnonzero(np.any(given & ~np.isfinite(vel), axis=1)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: NaN/inf velocity {vel[r].tolist()} (leave vx/vy empty "
                                      "when unknown)")
    for r in [i for i, c in enumerate(cats) if c not in OBJECT_TYPES]:
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: unknown category {cats[r]!r} (allowed: "
                                      f"{list(OBJECT_TYPES)})")
    state = np.empty((len(rows), len(AgentCol)), np.float64)
    state[:, AgentCol.CX:AgentCol.CZ + 1] = raw[:, 0:3]
    state[:, AgentCol.YAW] = quat_xyzw_to_yaw(raw[:, 3:7])
    state[:, AgentCol.LENGTH:AgentCol.HEIGHT + 1] = raw[:, 7:10]
    state[:, AgentCol.VX:AgentCol.VY + 1] = vel
    return AgentFrames(
        time_ns=times,
        frame_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        track_id=np.array(ids, dtype=str) if ids else np.zeros(0, "<U1"),
        category=np.array(cats, dtype=str) if cats else np.zeros(0, "<U1"),
        state=state,
    )


def _transforms(msg: Any) -> list[Any]:
    return list(msg.transforms) if hasattr(msg, "transforms") else [msg]


def _read_log_info(problems: _Problems, infos: list[dict[str, str]]) -> dict[str, Any]:
    topic = METADATA_TOPIC
    if not infos:
        problems.add(topic, None, f"missing metadata record {LOG_INFO_NAME!r}")
        return {}
    info = infos[0]
    missing = [k for k in LOG_INFO_KEYS if k not in info]
    if missing:
        problems.add(topic, None, f"missing keys {missing}")
    ver = info.get("dawam_layout_version")
    if ver is not None and ver.strip() != str(LAYOUT_VERSION):
        problems.add(topic, None, f"dawam_layout_version is {ver!r}, this reader supports {LAYOUT_VERSION}")
    ego = {}
    for key, fld in _EGO_KEYS.items():
        if key not in info:
            continue
        try:
            val = float(info[key])
        except ValueError:
            problems.add(topic, None, f"{key}={info[key]!r} is not a number")
            continue
        if not math.isfinite(val) or (val <= 0 and key != "rear_axle_to_center_m"):
            problems.add(topic, None, f"{key}={info[key]!r} must be finite" + ("" if key == "rear_axle_to_center_m"
                                                                                else " and > 0"))
        ego[fld] = val
    origin = info.get("base_link_origin", "rear_axle")
    if origin not in BASE_LINK_ORIGINS:
        problems.add(topic, None, f"base_link_origin={origin!r} must be one of {list(BASE_LINK_ORIGINS)}")
    return {
        "dataset": info.get("dataset", ""), "log_id": info.get("log_id", ""), "map_name": info.get("map_name", ""),
        "base_link_origin": origin, "time_epoch": info.get("time_epoch", "unix"),
        "license": info.get("license", ""), "source": info.get("source", ""),
        "ego": EgoSpec(**{**EgoSpec().__dict__, **ego}),
    }


def _jpeg_decodes(data: bytes) -> bool:
    """True when OpenCV can decode the JPEG; decoding at 1/8 scale in grayscale keeps this ~10x cheaper."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return False
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    return img is not None and img.size > 0


def read_log(path: str | Path, *, check_images: bool = True) -> LogSegment:
    """Read and validate one dawam layout-v1 MCAP log.

    Args:
        check_images: decode every JPEG (at 1/8 scale) to check that it is a valid image.

    Raises:
        LogValidationError: listing every problem found (file, topic, log time and what is wrong), including a
            truncated or corrupt file.
        FileNotFoundError: ``path`` does not exist.
    """
    path = Path(path)
    problems = _Problems(str(path))
    raw = path.read_bytes()
    by_topic: dict[str, list[_Msg]] = {}
    infos: list[dict[str, str]] = []
    unusable: set[str] = set()
    corrupt = False
    last: tuple[str, int] | None = None
    factories = [ProtobufDecoderFactory(), JsonDecoderFactory()]
    try:
        _check_summary_crc(raw)
        reader = make_reader(io.BytesIO(raw), validate_crcs=True, decoder_factories=factories)
        decoders: dict[int, Callable[[bytes], Any] | None] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic, t = channel.topic, message.log_time
            last = (topic, t)
            accepted = TOPIC_SCHEMAS.get(topic)
            if accepted is None:
                continue  # not part of the layout: ignored
            if channel.id not in decoders:
                decoders[channel.id] = None
                schema_name = schema.name if schema is not None else "<none>"
                if schema_name not in accepted:
                    problems.add(topic, t, f"unknown schema {schema_name!r} (expected {' or '.join(accepted)})")
                elif topic in _UNDECODED_TOPICS:
                    pass
                elif topic == TOPIC_COMMAND and channel.message_encoding != "json":
                    problems.add(topic, t, f"{COMMAND_SCHEMA_NAME} must be json-encoded, got "
                                           f"{channel.message_encoding!r}")
                else:
                    dec = next((d for fac in factories
                                if (d := fac.decoder_for(channel.message_encoding, schema)) is not None), None)
                    if dec is None:
                        problems.add(topic, t, f"no decoder for message encoding {channel.message_encoding!r} "
                                               f"with schema {schema_name!r} (use protobuf or json)")
                    decoders[channel.id] = dec
            dec = decoders[channel.id]
            if dec is None:
                unusable.add(topic)  # present, but a problem was reported (or it is not decoded by design)
                continue
            try:
                decoded = dec(message.data)
            except Exception as exc:  # noqa: BLE001 - any decoder failure is a bad message, reported with its time
                problems.add(topic, t, f"message does not decode: {type(exc).__name__}: {exc}")
                continue
            by_topic.setdefault(topic, []).append(_Msg(t, decoded))
        infos = [dict(m.metadata) for m in reader.iter_metadata() if m.name == LOG_INFO_NAME]
    except Exception as exc:  # noqa: BLE001 - mcap raises McapError, struct.error, zstd/lz4 errors on bad bytes
        corrupt = True
        last = _last_readable_message(raw) or last
        where = f"; readable up to the message on {last[0]} at {last[1]} ns" if last else "; no message readable"
        problems.add(last[0] if last else "(file structure)", last[1] if last else None,
                     f"truncated or corrupt MCAP file ({len(raw)} bytes){where}: {type(exc).__name__}: {exc}")
    if corrupt:
        problems.raise_if_any()  # what follows would only repeat the damage as missing topics

    try:
        return _assemble(problems, by_topic, infos, unusable, check_images)
    except LogValidationError:
        raise
    except Exception as exc:  # noqa: BLE001 - a message whose fields do not match the schema name it claims
        problems.add("(layout)", None, f"cannot interpret messages: {type(exc).__name__}: {exc}")
        problems.raise_if_any()
        raise


_MCAP_MAGIC: Final[bytes] = b"\x89MCAP0\r\n"
_FOOTER_LEN: Final[int] = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, summary_offset_start, crc


def _check_summary_crc(raw: bytes) -> None:
    """Verify the footer's summary CRC (the mcap reader trusts the summary without checking it)."""
    if len(raw) < 2 * len(_MCAP_MAGIC) + _FOOTER_LEN or raw[-len(_MCAP_MAGIC):] != _MCAP_MAGIC:
        raise ValueError("missing MCAP footer magic (file truncated?)")
    footer = len(raw) - len(_MCAP_MAGIC) - _FOOTER_LEN
    summary_start, crc = struct.unpack_from("<Q", raw, footer + 9)[0], struct.unpack_from("<I", raw, footer + 25)[0]
    if crc and summary_start:
        if summary_start > footer or zlib.crc32(raw[summary_start:footer + 25]) != crc:
            raise ValueError("summary section CRC mismatch")


def _last_readable_message(raw: bytes) -> tuple[str, int] | None:
    """(topic, log_time) of the last message a linear scan of a damaged file can read, for the error message."""
    last = None
    try:
        for _, channel, message in make_reader(_Unseekable(raw), validate_crcs=True).iter_messages(
                log_time_order=False):
            last = (channel.topic, message.log_time)
    except Exception:  # noqa: BLE001 - the damage itself; we only want how far the file reads
        pass
    return last


class _Unseekable(io.BytesIO):
    """Makes :func:`make_reader` pick the linear reader (which needs no footer or summary)."""

    def seekable(self) -> bool:
        return False


def _assemble(problems: _Problems, by_topic: dict[str, list[_Msg]], infos: list[dict[str, str]],
              unusable: set[str], check_images: bool) -> LogSegment:
    for topic in REQUIRED_TOPICS:
        if not by_topic.get(topic) and topic not in unusable:
            problems.add(topic, None, "required topic is missing or has no messages")
    meta = _read_log_info(problems, infos)

    # Ego poses and sensor extrinsics from every FrameTransform topic.
    pose_t: list[int] = []
    pose_raw: list[tuple[float, ...]] = []
    extrinsic: dict[str, tuple[int, tuple[float, ...]]] = {}
    for topic in (TOPIC_TF, TOPIC_TF_STATIC):
        per_child: dict[str, list[int]] = {}
        for m in by_topic.get(topic, []):
            for tf in _transforms(m.decoded):
                tr, ro = tf.translation, tf.rotation
                vals = (tr.x, tr.y, tr.z, ro.x, ro.y, ro.z, ro.w)
                per_child.setdefault(f"{tf.parent_frame_id}->{tf.child_frame_id}", []).append(m.log_time_ns)
                if tf.parent_frame_id == MAP_FRAME and tf.child_frame_id == EGO_FRAME:
                    pose_t.append(m.log_time_ns)
                    pose_raw.append(vals)
                elif tf.parent_frame_id == EGO_FRAME and tf.child_frame_id not in extrinsic:
                    extrinsic[tf.child_frame_id] = (m.log_time_ns, vals)
        for pair, times in per_child.items():
            _check_order(problems, topic, np.array(times, np.int64), f" for {pair}")
    pose_time = np.array(pose_t, np.int64)
    pose = np.array(pose_raw, np.float64).reshape(len(pose_raw), 7)
    for i in np.flatnonzero(~_finite_rows(pose)).tolist():
        problems.add(TOPIC_TF, pose_time[i], f"NaN/inf in the {MAP_FRAME}->{EGO_FRAME} pose {pose[i].tolist()}")
    if by_topic.get(TOPIC_TF) and not len(pose_time):
        problems.add(TOPIC_TF, by_topic[TOPIC_TF][0].log_time_ns, f"no {MAP_FRAME}->{EGO_FRAME} transform")

    # Agents.
    ann = by_topic.get(TOPIC_ANNOTATIONS, [])
    _check_order(problems, TOPIC_ANNOTATIONS, np.array([m.log_time_ns for m in ann], np.int64))
    agents = _read_agents(problems, ann) if ann else AgentFrames.empty()
    if len(agents.time_ns) and len(pose_time):
        if pose_time.min() > agents.time_ns[0]:
            problems.add(TOPIC_TF, int(agents.time_ns[0]), f"/tf does not cover the annotations: first annotation "
                                                           f"precedes the first pose at {pose_time.min()} ns")
        if pose_time.max() < agents.time_ns[-1]:
            problems.add(TOPIC_TF, int(agents.time_ns[-1]), f"/tf does not cover the annotations: last annotation "
                                                            f"follows the last pose at {pose_time.max()} ns")

    # Map (the first message of each map topic: "once at t0").
    drivable = lanes = crosswalks = ()
    if by_topic.get(TOPIC_DRIVABLE):
        drivable = _read_polygons(problems, TOPIC_DRIVABLE, by_topic[TOPIC_DRIVABLE][0], "da/", "ROADBLOCK",
                                  DRIVABLE_LAYERS)
    if by_topic.get(TOPIC_LANES):
        lanes = _read_lanes(problems, by_topic[TOPIC_LANES][0])
    if by_topic.get(TOPIC_CROSSWALKS):
        crosswalks = _read_polygons(problems, TOPIC_CROSSWALKS, by_topic[TOPIC_CROSSWALKS][0], "cw/", "CROSSWALK",
                                    ("CROSSWALK",))

    # Commands.
    cmds = by_topic.get(TOPIC_COMMAND, [])
    cmd_time = np.array([m.log_time_ns for m in cmds], np.int64)
    _check_order(problems, TOPIC_COMMAND, cmd_time)
    cmd_val = np.full(len(cmds), DrivingCommand.UNKNOWN, np.int8)
    sources = sorted({str(m.decoded.get("source", "route")) for m in cmds if isinstance(m.decoded, dict)})
    command_source = sources[0] if len(sources) == 1 else "route"
    if len(sources) > 1 or command_source not in COMMAND_SOURCES:
        problems.add(TOPIC_COMMAND, cmds[0].log_time_ns, f"command source must be one of {list(COMMAND_SOURCES)} "
                                                         f"and the same in every message, got {sources}")
    for i, m in enumerate(cmds):
        c = m.decoded.get("command") if isinstance(m.decoded, dict) else None
        if isinstance(c, str) and c in DrivingCommand.__members__:
            cmd_val[i] = DrivingCommand[c]
        elif isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= max(DrivingCommand):
            cmd_val[i] = c
        else:
            problems.add(TOPIC_COMMAND, m.log_time_ns, f"command {c!r} is not one of "
                                                       f"{[d.name for d in DrivingCommand]}")

    # Camera.
    camera, img_time, jpegs = _read_camera(problems, by_topic, extrinsic, pose_time, check_images)

    problems.raise_if_any()
    return LogSegment(
        log_id=meta["log_id"], dataset=meta["dataset"], pose_time_ns=pose_time,
        ego_xyz_m=pose[:, 0:3].copy(), ego_yaw_rad=quat_xyzw_to_yaw(pose[:, 3:7]),
        agents=agents, map=MapData(drivable=drivable, lanes=lanes, crosswalks=crosswalks),
        command_time_ns=cmd_time, command=cmd_val, command_source=command_source, camera=camera,
        image_time_ns=img_time, image_jpeg=jpegs, ego=meta["ego"], map_name=meta["map_name"], base_link_origin=meta["base_link_origin"],
        time_epoch=meta["time_epoch"], license=meta["license"], source=meta["source"],
    )


def _read_camera(problems: _Problems, by_topic: dict[str, list[_Msg]],
                 extrinsic: dict[str, tuple[int, tuple[float, ...]]], pose_time: np.ndarray,
                 check_images: bool) -> tuple[CameraInfo | None, np.ndarray, tuple[bytes, ...]]:
    images = by_topic.get(TOPIC_IMAGE, [])
    infos = by_topic.get(TOPIC_CAMERA_INFO, [])
    img_time = np.array([m.log_time_ns for m in images], np.int64)
    if images and not infos:
        problems.add(TOPIC_CAMERA_INFO, int(img_time[0]), f"{TOPIC_IMAGE} needs {TOPIC_CAMERA_INFO}, which is "
                                                          "missing")
    _check_order(problems, TOPIC_IMAGE, img_time)
    _check_order(problems, TOPIC_CAMERA_INFO, np.array([m.log_time_ns for m in infos], np.int64))
    jpegs = tuple(bytes(m.decoded.data) for m in images)
    for m in images:
        fmt = m.decoded.format.strip().lower()
        if fmt not in ("jpeg", "jpg"):
            problems.add(TOPIC_IMAGE, m.log_time_ns, f"image format {m.decoded.format!r}, expected 'jpeg'")
        elif check_images and not _jpeg_decodes(m.decoded.data):
            problems.add(TOPIC_IMAGE, m.log_time_ns, f"image does not decode as JPEG ({len(m.decoded.data)} bytes)")
    if len(img_time) and len(pose_time) >= 2:
        # Each frame within half a pose period of some pose.
        half_dt = 0.5 * float(np.median(np.diff(np.sort(pose_time))))
        sorted_pose = np.sort(pose_time)
        j = np.clip(np.searchsorted(sorted_pose, img_time), 1, len(sorted_pose) - 1)
        gap = np.minimum(np.abs(img_time - sorted_pose[j - 1]), np.abs(sorted_pose[j] - img_time))
        for i in np.flatnonzero(gap > half_dt).tolist():
            problems.add(TOPIC_IMAGE, int(img_time[i]), f"no ego pose within half a pose period ({half_dt:.0f} ns)")
    if not infos:
        return None, img_time if images else np.zeros(0, np.int64), jpegs
    first = infos[0]
    c, t = first.decoded, first.log_time_ns
    K = np.array(list(c.K), np.float64)
    if K.shape != (9,) or not np.all(np.isfinite(K)):
        problems.add(TOPIC_CAMERA_INFO, t, f"K must be 9 finite values, got {K.tolist()}")
        K = np.eye(3).ravel()
    if c.width <= 0 or c.height <= 0:
        problems.add(TOPIC_CAMERA_INFO, t, f"image size {c.width}x{c.height} must be > 0")
    if any(d != 0.0 for d in c.D):
        problems.add(TOPIC_CAMERA_INFO, t, f"distortion D={list(c.D)} must be zero (rectified images)")
    for m in infos[1:]:
        if (m.decoded.width, m.decoded.height) != (c.width, c.height) or list(m.decoded.K) != list(c.K):
            problems.add(TOPIC_CAMERA_INFO, m.log_time_ns, "calibration changes within the log (one camera model "
                                                           "per log)")
            break
    for m in images:
        if m.decoded.frame_id and m.decoded.frame_id != c.frame_id:
            problems.add(TOPIC_IMAGE, m.log_time_ns, f"image frame_id {m.decoded.frame_id!r} differs from the "
                                                     f"calibration's {c.frame_id!r}")
            break
    ext = extrinsic.get(c.frame_id)
    ego_from_cam = np.eye(4)
    if ext is None:
        problems.add(TOPIC_TF_STATIC, t, f"missing transform {EGO_FRAME}->{c.frame_id} (camera extrinsic) on "
                                         f"{TOPIC_TF_STATIC} or {TOPIC_TF}")
    else:
        vals = np.array(ext[1], np.float64)
        if not np.all(np.isfinite(vals)) or not np.linalg.norm(vals[3:]) > 0:
            problems.add(TOPIC_TF_STATIC, ext[0], f"invalid {EGO_FRAME}->{c.frame_id} transform {vals.tolist()}")
        else:
            ego_from_cam[:3, :3] = quat_xyzw_to_rotmat(vals[3:])
            ego_from_cam[:3, 3] = vals[:3]
    cam = CameraInfo(width=int(c.width), height=int(c.height), K=K.reshape(3, 3), ego_from_cam=ego_from_cam,
                     frame_id=c.frame_id or "cam_front")
    return cam, img_time, jpegs
