"""Write a :class:`~pipeline.types.LogSegment` as a layout-v1 MCAP file: protobuf messages in zstd chunks, atomically
and byte-deterministically.
"""

from __future__ import annotations

import inspect
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from dawam_core.io import atomic_path
from dawam_core.rotation import rotmat_to_quat_xyzw, yaw_to_quat_xyzw
from pipeline.log.layout import (
    CATEGORY_RGBA,
    COMMAND_JSON_SCHEMA,
    COMMAND_SCHEMA_NAME,
    CROSSWALK_RGBA,
    DRIVABLE_RGBA,
    EGO_FRAME,
    EGO_KEYS,
    LANE_RGBA,
    LINE_THICKNESS_M,
    LOG_INFO_NAME,
    MAP_FRAME,
    TOPIC_ANNOTATIONS,
    TOPIC_CAMERA_INFO,
    TOPIC_COMMAND,
    TOPIC_CROSSWALKS,
    TOPIC_DRIVABLE,
    TOPIC_IMAGE,
    TOPIC_LANES,
    TOPIC_ODOM,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    WRITER_LIBRARY,
    pb_to_json,
)
from pipeline.log.validate import check_log
from pipeline.types import (
    LAYOUT_VERSION,
    STATIC_TYPES,
    AgentCol,
    DrivingCommand,
    LogSegment,
)

# ----------------------------------------------------------------------------------------------------------------
# Writing


def _kv(key: str, value: str) -> KeyValuePair:
    return KeyValuePair(key=key, value=value)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _set_time(stamp: Any, t_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _line(kind: int, xy: np.ndarray, z_m: float, rgba: tuple[float, float, float, float]) -> LinePrimitive:
    line = LinePrimitive(type=kind, thickness=LINE_THICKNESS_M, color=_color(rgba))
    line.pose.orientation.w = 1.0
    line.points.extend([Point3(x=x, y=y, z=z_m) for x, y in np.asarray(xy, np.float64).tolist()])
    return line


def _map_entity(entity_id: str, t_ns: int, lines: list[LinePrimitive], metadata: dict[str, str]) -> SceneEntity:
    ent = SceneEntity(frame_id=MAP_FRAME, id=entity_id, lines=lines,
                      metadata=[_kv(k, v) for k, v in metadata.items()])
    _set_time(ent.timestamp, t_ns)
    return ent



def _log_info(log: LogSegment) -> dict[str, str]:
    ego = log.ego
    info = {
        "dataset": log.dataset, "log_id": log.log_id, "map_name": log.map_name,
        "base_link_origin": log.base_link_origin, "time_epoch": log.time_epoch, "license": log.license,
        "source": log.source, "dawam_layout_version": str(LAYOUT_VERSION),
    }
    info.update({k: repr(float(getattr(ego, f))) for k, f in EGO_KEYS.items()})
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
    colors = {k: _color(v) for k, v in CATEGORY_RGBA.items()}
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
        _map_entity(f"da/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, map_z, DRIVABLE_RGBA)],
                    {"kind": "drivable_area", "layer": p.layer}) for p in log.map.drivable])
    out.append((t0, TOPIC_DRIVABLE, da))
    lanes = SceneUpdate(entities=[
        _map_entity(f"lane/{ln.lane_id}", t0,
                    [_line(LinePrimitive.LINE_STRIP, xy, map_z, rgba)
                     for xy, rgba in zip((ln.left_xy, ln.right_xy, ln.center_xy), LANE_RGBA)],
                    {"lane_type": ln.lane_type, "is_intersection": "1" if ln.is_intersection else "0",
                     "predecessors": ",".join(ln.predecessors), "successors": ",".join(ln.successors),
                     "left_neighbor": ln.left_neighbor, "right_neighbor": ln.right_neighbor,
                     "left_mark": ln.left_mark, "right_mark": ln.right_mark}) for ln in log.map.lanes])
    out.append((t0, TOPIC_LANES, lanes))
    cw = SceneUpdate(entities=[
        _map_entity(f"cw/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, map_z, CROSSWALK_RGBA)],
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


_DATA_CRC: Final[dict[str, bool]] = (
    {"enable_data_crcs": True} if "enable_data_crcs" in inspect.signature(McapWriter).parameters else {})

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
        bad = check_log(log)
        if bad:
            raise ValueError(f"write_log {path} (log {log.log_id!r}): " + "; ".join(bad))
    skip = set(skip_topics)
    records = [r for r in _encode_log(log) if r[1] not in skip]
    rank = {t: i for i, t in enumerate(_WRITE_TOPICS)}
    records.sort(key=lambda r: (r[0], rank[r[1]]))  # stable: keeps per-topic order of equal times
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    present = {r[1] for r in records}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        # Data-section CRC on: it is the only checksum over the metadata record (and the chunk record headers).
        writer = McapWriter(f, compression=comp, **_DATA_CRC)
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
                data = json.dumps(pb_to_json(msg), separators=(",", ":")).encode()
            else:
                data = msg.SerializeToString(deterministic=True)
            writer.add_message(channel_id=channels[topic], log_time=t, data=data, publish_time=t,
                               sequence=seq[topic])
            seq[topic] += 1
        if not skip_metadata:
            writer.add_metadata(LOG_INFO_NAME, _log_info(log))
        writer.finish()
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a log is data to share


