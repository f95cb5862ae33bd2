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
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from dawam_core.io import atomic_path
from dawam_core.rotation import rotmat_to_quat_xyzw, yaw_to_quat_xyzw
from pipeline.geometry_triangulate import triangulate_ring
from pipeline.log.layout import (
    CATEGORY_RGBA,
    COMMAND_JSON_SCHEMA,
    COMMAND_SCHEMA_NAME,
    CROSSWALK_RGBA,
    DRIVABLE_FILL_RGBA,
    DRIVABLE_RGBA,
    EGO_FRAME,
    EGO_KEYS,
    EGO_RGBA,
    FILL_BELOW_M,
    LANE_RGBA,
    LINE_THICKNESS_M,
    LOG_INFO_NAME,
    MAP_FRAME,
    TOPIC_ANNOTATIONS,
    TOPIC_CAMERA_INFO,
    TOPIC_COMMAND,
    TOPIC_CROSSWALKS,
    TOPIC_DRIVABLE,
    TOPIC_EGO_MARKER,
    TOPIC_IMAGE,
    TOPIC_LANES,
    TOPIC_ODOM,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    WRITER_LIBRARY,
    Z_FROM_EGO,
    Z_FROM_MAP,
    Z_KEY,
    pb_to_json,
)
from pipeline.log.validate import check_log
from pipeline.types import (
    LAYOUT_VERSION,
    STATIC_TYPES,
    AgentCol,
    DrivingCommand,
    EgoSpec,
    LogSegment,
    MapData,
)

# ----------------------------------------------------------------------------------------------------------------
# Writing


def _kv(key: str, value: str) -> KeyValuePair:
    return KeyValuePair(key=key, value=value)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _set_time(stamp: Any, t_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _points(xy: np.ndarray, z_m: np.ndarray) -> list[Point3]:
    return [Point3(x=x, y=y, z=z) for (x, y), z in zip(np.asarray(xy, np.float64).tolist(),
                                                       np.asarray(z_m, np.float64).tolist())]


def _line(kind: int, xy: np.ndarray, z_m: np.ndarray, rgba: tuple[float, float, float, float]) -> LinePrimitive:
    line = LinePrimitive(type=kind, thickness=LINE_THICKNESS_M, color=_color(rgba))
    line.pose.orientation.w = 1.0
    line.points.extend(_points(xy, z_m))
    return line


def filled_ring(xy: np.ndarray, z_m: np.ndarray, rgba: tuple[float, float, float, float]) -> TriangleListPrimitive:
    """A polygon ring as a filled triangle list (our ear clipping; indices into the ring's vertices)."""
    fill = TriangleListPrimitive(color=_color(rgba))
    fill.pose.orientation.w = 1.0
    fill.points.extend(_points(xy, z_m))
    fill.indices.extend(triangulate_ring(xy).ravel().tolist())
    return fill


def ego_box_entity(ego: EgoSpec, base_link_origin: str, t_ns: int, ground_below_m: float = 0.0) -> SceneEntity:
    """The ego's box, frame-locked to ``base_link``: centred ``rear_axle_to_center_m`` ahead of a rear-axle origin
    (at the origin for ``box_center``), bottom ``ground_below_m`` under the origin (the ground under the car)."""
    cube = CubePrimitive(color=_color(EGO_RGBA))
    cube.pose.position.x = float(ego.rear_axle_to_center_m) if base_link_origin == "rear_axle" else 0.0
    cube.pose.position.z = 0.5 * float(ego.height_m) - float(ground_below_m)
    cube.pose.orientation.w = 1.0
    cube.size.x, cube.size.y, cube.size.z = float(ego.length_m), float(ego.width_m), float(ego.height_m)
    ent = SceneEntity(frame_id=EGO_FRAME, id="ego", frame_locked=True, cubes=[cube],
                      metadata=[_kv("kind", "ego"), _kv("base_link_origin", base_link_origin)])
    _set_time(ent.timestamp, t_ns)
    return ent


def _map_entity(entity_id: str, t_ns: int, lines: list[LinePrimitive], metadata: dict[str, str],
                triangles: Iterable[TriangleListPrimitive] = ()) -> SceneEntity:
    ent = SceneEntity(frame_id=MAP_FRAME, id=entity_id, lines=lines, triangles=list(triangles),
                      metadata=[_kv(k, v) for k, v in metadata.items()])
    _set_time(ent.timestamp, t_ns)
    return ent


_NEAREST_CHUNK: Final[int] = 1 << 22  # query x reference distances per block (32 MiB of float64)


def nearest_z_m(query_xy: np.ndarray, ref_xy: np.ndarray, ref_z_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query point (n, 2): the height of the nearest reference point in x, y and its distance (m)."""
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    ref = np.asarray(ref_xy, np.float64).reshape(-1, 2)
    z_out, d_out = np.empty(len(q)), np.empty(len(q))
    step = max(1, _NEAREST_CHUNK // max(1, len(ref)))
    for a in range(0, len(q), step):
        with np.errstate(over="ignore", invalid="ignore"):  # only an unchecked (invalid) log has such values
            d2 = np.sum((q[a:a + step, None, :] - ref[None, :, :]) ** 2, axis=-1)
        j = np.argmin(d2, axis=1)
        z_out[a:a + step] = np.asarray(ref_z_m, np.float64)[j]
        d_out[a:a + step] = np.sqrt(d2[np.arange(len(j)), j])
    return z_out, d_out


_GROUND_NEAR_M: Final[float] = 5.0  # map geometry this close (in x, y) to a pose tells the ground height there


def _segments(xy: np.ndarray, z_m: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """(k, 2, 2) x, y and (k, 2) z of the segments of a polyline (a ring when ``closed``)."""
    nxt = np.roll(np.arange(len(xy)), -1) if closed else np.arange(1, len(xy))
    cur = np.arange(len(nxt))
    return np.stack([xy[cur], xy[nxt]], axis=1), np.stack([z_m[cur], z_m[nxt]], axis=1)


def _height_on_segments(query_xy: np.ndarray, seg_xy: np.ndarray, seg_z: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """For each query point: the height of the nearest point on the segments (z linear along each) and its
    distance in x, y (m). Segments, not vertices: a straight lane has its points tens of metres apart."""
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    a, d = seg_xy[:, 0], seg_xy[:, 1] - seg_xy[:, 0]
    len2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    z_out, dist_out = np.empty(len(q)), np.empty(len(q))
    step = max(1, _NEAREST_CHUNK // max(1, len(a)))
    for i in range(0, len(q), step):
        rel = q[i:i + step, None, :] - a[None]
        t = np.clip(np.sum(rel * d[None], axis=-1) / len2, 0.0, 1.0)
        dist2 = np.sum((rel - t[..., None] * d[None]) ** 2, axis=-1)
        j = np.argmin(dist2, axis=1)
        tj = t[np.arange(len(j)), j]
        z_out[i:i + step] = seg_z[j, 0] + tj * (seg_z[j, 1] - seg_z[j, 0])
        dist_out[i:i + step] = np.sqrt(dist2[np.arange(len(j)), j])
    return z_out, dist_out


def ground_below_base_link_m(ego_xyz_m: np.ndarray, map_data: MapData, ego: EgoSpec) -> float:
    """How far ``base_link`` is above the ground: the median over the ego poses of the pose's height above the
    nearest map geometry with heights (lane lines, polygon edges), where that is within 5 m. 0 when the map has no
    heights near the path or they disagree with the ego's (outside [0, ego height]: another vertical datum)."""
    parts = [_segments(p.xy, p.z_m, True) for p in (*map_data.drivable, *map_data.crosswalks) if len(p.z_m)]
    for ln in map_data.lanes:
        if ln.has_z:
            parts += [_segments(xy, z, False) for xy, z in ((ln.left_xy, ln.left_z_m), (ln.right_xy, ln.right_z_m),
                                                            (ln.center_xy, ln.center_z_m))]
    parts = [pz for pz in parts if len(pz[0])]
    if not parts:
        return 0.0
    pose = np.asarray(ego_xyz_m, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # only an unchecked (invalid) log has non-finite poses
        ground_z, dist = _height_on_segments(pose[:, :2], np.concatenate([p[0] for p in parts]),
                                             np.concatenate([p[1] for p in parts]))
    near = dist <= _GROUND_NEAR_M
    if not near.any():
        return 0.0
    h = float(np.median(pose[near, 2] - ground_z[near]))
    return h if 0.0 <= h <= float(ego.height_m) else 0.0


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

    # Map once at t0, at the source's heights where it has them, else at the nearest ego pose's height (so a hilly
    # log shows boxes and map together); metadata "z" says which, so the reader keeps only real heights.
    def heights(xy: np.ndarray, z_m: np.ndarray) -> tuple[np.ndarray, str]:
        if len(z_m):
            return np.asarray(z_m, np.float64), Z_FROM_MAP
        return nearest_z_m(xy, xyz[:, :2], xyz[:, 2])[0], Z_FROM_EGO

    da = SceneUpdate()
    for p in log.map.drivable:
        z, src = heights(p.xy, p.z_m)
        da.entities.append(_map_entity(
            f"da/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, z, DRIVABLE_RGBA)],
            {"kind": "drivable_area", "layer": p.layer, Z_KEY: src},
            [filled_ring(p.xy, z - FILL_BELOW_M, DRIVABLE_FILL_RGBA)]))
    out.append((t0, TOPIC_DRIVABLE, da))
    lanes = SceneUpdate()
    for ln in log.map.lanes:
        if ln.has_z:
            zs, src = (ln.left_z_m, ln.right_z_m, ln.center_z_m), Z_FROM_MAP
        else:
            zs, src = tuple(heights(xy, np.zeros(0))[0] for xy in (ln.left_xy, ln.right_xy, ln.center_xy)), Z_FROM_EGO
        lanes.entities.append(_map_entity(
            f"lane/{ln.lane_id}", t0,
            [_line(LinePrimitive.LINE_STRIP, xy, z, rgba)
             for xy, z, rgba in zip((ln.left_xy, ln.right_xy, ln.center_xy), zs, LANE_RGBA)],
            {"lane_type": ln.lane_type, "is_intersection": "1" if ln.is_intersection else "0",
             "predecessors": ",".join(ln.predecessors), "successors": ",".join(ln.successors),
             "left_neighbor": ln.left_neighbor, "right_neighbor": ln.right_neighbor,
             "left_mark": ln.left_mark, "right_mark": ln.right_mark, Z_KEY: src}))
    out.append((t0, TOPIC_LANES, lanes))
    cw = SceneUpdate()
    for p in log.map.crosswalks:
        z, src = heights(p.xy, p.z_m)
        cw.entities.append(_map_entity(f"cw/{p.poly_id}", t0, [_line(LinePrimitive.LINE_LOOP, p.xy, z, CROSSWALK_RGBA)],
                                       {"kind": "crosswalk", "layer": "CROSSWALK", Z_KEY: src}))
    out.append((t0, TOPIC_CROSSWALKS, cw))

    # The ego's box, frame-locked to base_link (the /tf axes alone do not show the car's extent).
    out.append((t0, TOPIC_EGO_MARKER, SceneUpdate(entities=[ego_box_entity(
        log.ego, log.base_link_origin, t0, ground_below_base_link_m(xyz, log.map, log.ego))])))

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


# Older mcap releases (the project allows >= 1.1) lack the data-section CRC option; tests/test_fuzz.py uses this too.
_DATA_CRC: Final[dict[str, bool]] = (
    {"enable_data_crcs": True} if "enable_data_crcs" in inspect.signature(McapWriter).parameters else {})


def mcap_writer(f: Any, *, compression: CompressionType = CompressionType.ZSTD,
                with_metadata: bool = False) -> McapWriter:
    """The core mcap writer as dawam uses it: data-section CRC on (its default is off, leaving metadata and chunk
    record headers unprotected), and only the summary index groups that will hold something (the default
    ``IndexType.ALL`` writes empty attachment and metadata groups)."""
    index = IndexType.CHUNK | IndexType.MESSAGE
    if with_metadata:
        index |= IndexType.METADATA
    return McapWriter(f, compression=compression, index_types=index, enable_crcs=True, **_DATA_CRC)


class ProtobufMcap:
    """Writes protobuf messages to an MCAP stream, registering each topic's schema and channel on first use (so
    the bytes depend only on the order of the calls). For exports that are not layout-v1 logs (``inspect``)."""

    def __init__(self, f: Any, *, with_metadata: bool = False):
        self._w = mcap_writer(f, with_metadata=with_metadata)
        self._w.start(profile="", library=WRITER_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}

    def write(self, topic: str, msg: Any, t_ns: int) -> None:
        name = type(msg).DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                data = build_file_descriptor_set(type(msg)).SerializeToString(deterministic=True)
                self._schemas[name] = self._w.register_schema(name=name, encoding="protobuf", data=data)
            self._channels[topic] = (self._w.register_channel(topic=topic, message_encoding="protobuf",
                                                              schema_id=self._schemas[name]), name)
            self._seq[topic] = 0
        channel, expected = self._channels[topic]
        if name != expected:
            raise TypeError(f"topic {topic}: message {name} on a {expected} channel")
        self._w.add_message(channel_id=channel, log_time=int(t_ns), data=msg.SerializeToString(deterministic=True),
                            publish_time=int(t_ns), sequence=self._seq[topic])
        self._seq[topic] += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def finish(self) -> None:
        self._w.finish()


# Channel registration order (fixed, so channel ids and bytes are stable).
_WRITE_TOPICS: Final[tuple[str, ...]] = (
    TOPIC_TF_STATIC, TOPIC_TF, TOPIC_ODOM, TOPIC_DRIVABLE, TOPIC_LANES, TOPIC_CROSSWALKS, TOPIC_CAMERA_INFO,
    TOPIC_IMAGE, TOPIC_ANNOTATIONS, TOPIC_EGO_MARKER, TOPIC_COMMAND,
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
        writer = mcap_writer(f, compression=comp, with_metadata=not skip_metadata)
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


