"""Read and validate a layout-v1 MCAP file into a :class:`~pipeline.types.LogSegment`.

Accepts protobuf or json message encodings and zstd/lz4/uncompressed chunks; raises
:class:`~pipeline.log.validate.LogValidationError` listing every problem found (file, topic, log time, what).
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from dawam_core.rotation import quat_xyzw_to_rotmat, quat_xyzw_to_yaw
from pipeline.log.layout import (
    BASE_LINK_ORIGINS,
    COMMAND_SCHEMA_NAME,
    COMMAND_SOURCES,
    EGO_FRAME,
    EGO_KEYS,
    LOG_INFO_KEYS,
    LOG_INFO_NAME,
    MAP_FRAME,
    METADATA_TOPIC,
    REQUIRED_TOPICS,
    TOPIC_ANNOTATIONS,
    TOPIC_CAMERA_INFO,
    TOPIC_COMMAND,
    TOPIC_CROSSWALKS,
    TOPIC_DRIVABLE,
    TOPIC_IMAGE,
    TOPIC_LANES,
    TOPIC_SCHEMAS,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    UNDECODED_TOPICS,
    JsonDecoderFactory,
)
from pipeline.log.validate import LogValidationError, Problems
from pipeline.types import (
    DRIVABLE_LAYERS,
    LAYOUT_VERSION,
    OBJECT_TYPES,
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

# ----------------------------------------------------------------------------------------------------------------
# Reading


@dataclass
class _Msg:
    log_time_ns: int
    decoded: Any


def _finite_rows(values: np.ndarray) -> np.ndarray:
    """(N, C) → (N,) bool, True where every value of the row is finite."""
    return np.all(np.isfinite(values), axis=1) if values.size else np.ones(len(values), bool)


def _check_order(problems: Problems, topic: str, times_ns: np.ndarray, what: str = "") -> None:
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


def _check_line_pose(problems: Problems, topic: str, t: int, ent_id: str, line: Any) -> None:
    if line.HasField("pose"):
        p, o = line.pose.position, line.pose.orientation
        if (p.x, p.y, p.z, o.x, o.y, o.z) != (0.0,) * 6 or o.w not in (0.0, 1.0):
            problems.add(topic, t, f"entity {ent_id!r}: line primitives must have an identity pose (points are in "
                                   "the map frame)")


def _read_polygons(problems: Problems, topic: str, msg: _Msg, prefix: str, default_layer: str,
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


def _read_lanes(problems: Problems, msg: _Msg) -> tuple[Lane, ...]:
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


def _read_agents(problems: Problems, msgs: list[_Msg]) -> AgentFrames:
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


def _read_log_info(problems: Problems, infos: list[dict[str, str]]) -> dict[str, Any]:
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
    for key, fld in EGO_KEYS.items():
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
    problems = Problems(str(path))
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
                elif topic in UNDECODED_TOPICS:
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


def _assemble(problems: Problems, by_topic: dict[str, list[_Msg]], infos: list[dict[str, str]],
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


def _read_camera(problems: Problems, by_topic: dict[str, list[_Msg]],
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

