"""Layout v1 in one place: topics, schema names, metadata keys, display colours, and the foxglove JSON
encoding convention (times ``{sec, nsec}``, bytes base64, enums as integers) shared by the writer and the reader.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from typing import Any, Final

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.records import Schema

from pipeline.types import (
    LAYOUT_VERSION,
    DrivingCommand,
)

LOG_INFO_NAME: Final[str] = "dawam.log_info"
COMMAND_SCHEMA_NAME: Final[str] = "dawam.DrivingCommand"
WRITER_LIBRARY: Final[str] = f"dawam-logio layout-v{LAYOUT_VERSION}"  # fixed: no versions/times → stable bytes
MAX_PROBLEMS: Final[int] = 50  # problems listed in a LogValidationError (the total is always counted)

# Sanity bounds: values beyond them are damage or a producer bug, never data (reader and writer both refuse them).
MAX_COORD_M: Final[float] = 1e7  # |x|, |y|, |z| of map-frame positions: ego, box centres, map points (covers UTM)
MAX_BOX_SIZE_M: Final[float] = 100.0  # each box axis, and each ego dimension (|rear_axle_to_center_m| too)
MAX_SPEED_MPS: Final[float] = 200.0  # |vx|, |vy| of an agent (720 km/h: no road user, but room for noisy tracks)
MAX_EXTRINSIC_M: Final[float] = 100.0  # |x|, |y|, |z| of a camera's translation from base_link
MAX_INTRINSIC: Final[float] = 1e7  # |K| entries (pixels)
MAX_IMAGE_SIDE_PX: Final[int] = 65535  # image width and height (the JPEG limit)
QUAT_NORM_TOL: Final[float] = 1e-3  # | |q| - 1 | of every orientation quaternion (foxglove quaternions are unit)
MAX_LOG_TIME_NS: Final[int] = 2**63 - 1  # log times are int64 in a LogSegment

MAP_FRAME: Final[str] = "map"
EGO_FRAME: Final[str] = "base_link"

TOPIC_TF: Final[str] = "/tf"
TOPIC_TF_STATIC: Final[str] = "/tf_static"
TOPIC_ODOM: Final[str] = "/odom"
TOPIC_ANNOTATIONS: Final[str] = "/markers/annotations"
TOPIC_EGO_MARKER: Final[str] = "/markers/ego"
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
    TOPIC_EGO_MARKER: ("foxglove.SceneUpdate",),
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
UNDECODED_TOPICS: Final[frozenset[str]] = frozenset({TOPIC_ODOM, TOPIC_EGO_MARKER, "/planning/route", "/gps",
                                                      "/drivable_area"})

# Map entity metadata ``z``: where the heights of its points come from. ``map`` = the source's heights (read back
# into the map types); ``ego`` = the nearest ego pose's height, for display only (read back as unknown).
Z_KEY: Final[str] = "z"
Z_FROM_MAP: Final[str] = "map"
Z_FROM_EGO: Final[str] = "ego"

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
EGO_KEYS: Final[dict[str, str]] = {  # metadata key -> EgoSpec field
    "ego_length_m": "length_m", "ego_width_m": "width_m", "ego_height_m": "height_m",
    "rear_axle_to_center_m": "rear_axle_to_center_m", "wheel_base_m": "wheel_base_m",
}

# Display colours (RGBA 0..1) so the log looks right in Foxglove; the reader ignores them.
CATEGORY_RGBA: Final[dict[str, tuple[float, float, float, float]]] = {
    "vehicle": (0.2, 0.5, 1.0, 0.6), "pedestrian": (1.0, 0.4, 0.1, 0.8), "bicycle": (0.9, 0.1, 0.8, 0.8),
    "traffic_cone": (1.0, 0.6, 0.0, 0.9), "barrier": (0.7, 0.7, 0.7, 0.9), "czone_sign": (1.0, 0.9, 0.0, 0.9),
    "generic_object": (0.6, 0.6, 0.6, 0.8),
}
DRIVABLE_RGBA: Final = (0.3, 0.8, 0.3, 1.0)
LANE_RGBA: Final = ((0.9, 0.9, 0.9, 1.0), (0.9, 0.9, 0.9, 1.0), (1.0, 0.85, 0.2, 0.7))  # left, right, centre
CROSSWALK_RGBA: Final = (1.0, 1.0, 1.0, 1.0)
DRIVABLE_FILL_RGBA: Final = (0.3, 0.8, 0.3, 0.25)
EGO_RGBA: Final = (0.1, 0.9, 0.9, 0.6)
LINE_THICKNESS_M: Final[float] = 0.15
FILL_BELOW_M: Final[float] = 0.03  # the drivable fill sits this far under its outline so lines draw on top of it



# ----------------------------------------------------------------------------------------------------------------
# JSON encoding (foxglove conventions: times {sec, nsec}, bytes base64, enums as integers)

_TIME_TYPES: Final = frozenset({"google.protobuf.Timestamp", "google.protobuf.Duration"})


def json_to_pb(obj: dict[str, Any], msg: Any) -> Any:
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
                    json_to_pb(item, container.add())
            elif fd.message_type.full_name in _TIME_TYPES:
                sub = getattr(msg, key)
                sub.seconds, sub.nanos = int(val.get("sec", 0)), int(val.get("nsec", 0))
            else:
                json_to_pb(val, getattr(msg, key))
        elif fd.type == fd.TYPE_BYTES:
            setattr(msg, key, base64.b64decode(val))
        elif fd.enum_type is not None and isinstance(val, str):
            setattr(msg, key, fd.enum_type.values_by_name[val].number)
        elif fd.is_repeated:
            getattr(msg, key).extend(val)
        else:
            setattr(msg, key, val)
    return msg


def pb_to_json(msg: Any) -> dict[str, Any]:
    """Protobuf message → foxglove-convention JSON object (set fields only)."""
    out: dict[str, Any] = {}
    for fd, val in msg.ListFields():
        if fd.message_type is not None:
            if fd.is_repeated:
                out[fd.name] = [pb_to_json(v) for v in val]
            elif fd.message_type.full_name in _TIME_TYPES:
                out[fd.name] = {"sec": val.seconds, "nsec": val.nanos}
            else:
                out[fd.name] = pb_to_json(val)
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
        return lambda data: json_to_pb(json.loads(data), cls())


