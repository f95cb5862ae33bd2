"""Read and validate a layout-v1 MCAP file into a :class:`~pipeline.types.LogSegment`.

Accepts protobuf or json message encodings and zstd/lz4/uncompressed chunks; raises
:class:`~pipeline.log.validate.LogValidationError` listing every problem found (file, topic, log time, what).

Nothing read from the file is trusted. Besides the rules of ``docs/log_format.md`` the reader checks:

* **Integrity of every byte.** The footer (opcode, length, magic), the summary CRC and the data-section CRC of the
  ``DataEnd`` record (which covers the header, every chunk record and the ``dawam.log_info`` metadata record) are
  verified before anything is parsed; chunk CRCs are verified as chunks are read. A CRC of 0 means "not computed"
  (allowed by MCAP; :func:`~pipeline.log.write.write_log` always computes both), so only files from other writers
  can carry undetected damage, and only where they left a CRC out.
* **Sane magnitudes** (constants in :mod:`pipeline.log.layout`): map-frame positions (ego pose, box centres, map
  points) ``|x|, |y|, |z| <= MAX_COORD_M`` (1e7 m, enough for UTM); box sizes and ego dimensions in
  ``(0, MAX_BOX_SIZE_M]`` (100 m; ``|rear_axle_to_center_m| <= 100 m``); agent velocities
  ``|vx|, |vy| <= MAX_SPEED_MPS`` (200 m/s); camera extrinsic translation ``<= MAX_EXTRINSIC_M`` (100 m); ``K``
  entries ``<= MAX_INTRINSIC`` with ``fx, fy > 0``; image sides ``<= 65535`` px; every orientation quaternion of
  unit norm within ``QUAT_NORM_TOL`` (1e-3; a zero quaternion is not "identity"); log times within int64.
* **Header timestamps equal log times.** Where the layout defines a header timestamp (``FrameTransform.timestamp``,
  every ``SceneEntity.timestamp`` and ``SceneEntityDeletion.timestamp`` of a ``SceneUpdate``,
  ``CompressedImage.timestamp``, ``CameraCalibration.timestamp``, the ``timestamp`` of ``dawam.DrivingCommand``)
  and the message sets it, it must equal the message's ``log_time`` exactly (``sec, nsec`` = ``divmod(log_time,
  1e9)``), else it is a problem at that message. The reader uses ``log_time``; a differing header stamp means the
  producer and the reader disagree about when the data was valid, so it is an error, not a warning. An unset
  timestamp is not checked (``/odom`` is not decoded, so not checked either).
* **Map heights only where the file says so.** A map entity's point z are returned (``Lane.*_z_m``,
  ``MapPolygon.z_m``) only under metadata ``z=map`` (then checked finite and bounded); ``z=ego`` or no key marks
  display heights (the writer's nearest-ego-pose fill), returned as unknown.
* **What it returns is writable.** Ids are non-empty and unique after their ``da/``, ``lane/``, ``cw/`` prefix is
  removed, lane ids contain no comma, and the assembled :class:`~pipeline.types.LogSegment` passes
  :func:`~pipeline.log.validate.check_log` (the writer's own checks): the reader never returns a log that
  :func:`~pipeline.log.write.write_log` would refuse.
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
    MAX_BOX_SIZE_M,
    MAX_COORD_M,
    MAX_EXTRINSIC_M,
    MAX_IMAGE_SIDE_PX,
    MAX_INTRINSIC,
    MAX_LOG_TIME_NS,
    MAX_SPEED_MPS,
    METADATA_TOPIC,
    QUAT_NORM_TOL,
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
    Z_FROM_EGO,
    Z_FROM_MAP,
    Z_KEY,
    JsonDecoderFactory,
)
from pipeline.log.validate import LogValidationError, Problems, check_log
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


_NS: Final[int] = 1_000_000_000


def _beyond(values: np.ndarray, bound: float) -> np.ndarray:
    """(N, C) → (N,) bool, True where some finite value exceeds ``bound`` in magnitude (NaN/inf are reported
    separately)."""
    with np.errstate(invalid="ignore"):
        return np.any(np.abs(np.where(np.isfinite(values), values, 0.0)) > bound, axis=1) if values.size \
            else np.zeros(len(values), bool)


def _bad_quat(q: np.ndarray) -> np.ndarray:
    """(N, 4) → (N,) bool, True where a finite quaternion is not of unit norm within :data:`QUAT_NORM_TOL`."""
    if not q.size:
        return np.zeros(len(q), bool)
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.sqrt(np.sum(np.where(np.isfinite(q), q, 0.0) ** 2, axis=1))
    return np.isfinite(q).all(axis=1) & ~(np.abs(norm - 1.0) <= QUAT_NORM_TOL)


def _stamp_differs(problems: Problems, topic: str, t: int, holder: Any, what: str = "") -> bool:
    """Report a set header ``timestamp`` of ``holder`` that differs from the message's log time."""
    if not holder.HasField("timestamp"):
        return False
    ts = holder.timestamp
    if (ts.seconds, ts.nanos) == divmod(t, _NS):
        return False
    problems.add(topic, t, f"{what}header timestamp {ts.seconds} s {ts.nanos} ns differs from log_time (the "
                           "layout requires them equal)")
    return True


def _check_entity_stamps(problems: Problems, topic: str, msg: _Msg) -> None:
    """One problem per SceneUpdate whose entities or deletions carry a timestamp other than its log time."""
    for ent in msg.decoded.entities:
        if _stamp_differs(problems, topic, msg.log_time_ns, ent, f"entity {ent.id!r}: "):
            return
    for d in msg.decoded.deletions:
        if _stamp_differs(problems, topic, msg.log_time_ns, d, "deletion: "):
            return


def _check_command_stamp(problems: Problems, m: _Msg) -> None:
    ts = m.decoded.get("timestamp") if isinstance(m.decoded, dict) else None
    if ts is None:
        return
    sec, nsec = (ts.get("sec"), ts.get("nsec")) if isinstance(ts, dict) else (None, None)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (sec, nsec)):
        problems.add(TOPIC_COMMAND, m.log_time_ns, f"timestamp {ts!r} must be {{sec, nsec}} integers")
    elif (sec, nsec) != divmod(m.log_time_ns, _NS):
        problems.add(TOPIC_COMMAND, m.log_time_ns, f"header timestamp {sec} s {nsec} ns differs from log_time (the "
                                                   "layout requires them equal)")


class _MapIds:
    """Checks the entity ids of one map message: unique as written, non-empty and unique once ``prefix`` is removed.
    :meth:`strip` returns the map id of an entity (reporting problems as it goes)."""

    def __init__(self, problems: Problems, topic: str, t: int, prefix: str):
        self.problems, self.topic, self.t, self.prefix = problems, topic, t, prefix
        self.seen: set[str] = set()
        self.stripped: set[str] = set()

    def strip(self, ent_id: str) -> str:
        pid = ent_id[len(self.prefix):] if self.prefix and ent_id.startswith(self.prefix) else ent_id
        if ent_id in self.seen:
            self.problems.add(self.topic, self.t, f"duplicate entity id {ent_id!r}")
            return pid
        self.seen.add(ent_id)
        if not pid:
            self.problems.add(self.topic, self.t, f"entity {ent_id!r}: empty id")
        elif pid in self.stripped:
            self.problems.add(self.topic, self.t, f"entity {ent_id!r}: id {pid!r} is not unique once its prefix is "
                                                  "removed")
        self.stripped.add(pid)
        return pid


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


def _z_source(problems: Problems, topic: str, t: int, ent: Any) -> bool:
    """True when the entity's point heights are the map's own (metadata ``z=map``); ``ego`` or no key (display
    heights) reads as unknown. Other values are a problem."""
    src = _meta(ent).get(Z_KEY, Z_FROM_EGO)
    if src not in (Z_FROM_MAP, Z_FROM_EGO):
        problems.add(topic, t, f"entity {ent.id!r}: metadata {Z_KEY}={src!r} must be {Z_FROM_MAP!r} or "
                               f"{Z_FROM_EGO!r}")
    return src == Z_FROM_MAP


def _points_z(problems: Problems, topic: str, t: int, what: str, line: Any) -> np.ndarray:
    """(n,) map heights of a line's points (one per point, like its x, y), checked finite and bounded."""
    z = np.array([p.z for p in line.points], np.float64)
    if not np.all(np.isfinite(z)):
        problems.add(topic, t, f"{what} has NaN/inf heights (z) although metadata {Z_KEY}={Z_FROM_MAP!r}")
    elif _beyond(z[:, None], MAX_COORD_M).any():
        problems.add(topic, t, f"{what} has heights beyond the sane bound |z| <= {MAX_COORD_M:g} m")
    return z


def _check_line_pose(problems: Problems, topic: str, t: int, ent_id: str, line: Any) -> None:
    if line.HasField("pose"):
        p, o = line.pose.position, line.pose.orientation
        if (p.x, p.y, p.z, o.x, o.y, o.z) != (0.0,) * 6 or o.w not in (0.0, 1.0):
            problems.add(topic, t, f"entity {ent_id!r}: line primitives must have an identity pose (points are in "
                                   "the map frame)")


def _read_polygons(problems: Problems, topic: str, msg: _Msg, prefix: str, default_layer: str,
                   allowed_layers: Sequence[str]) -> tuple[MapPolygon, ...]:
    t = msg.log_time_ns
    _check_entity_stamps(problems, topic, msg)
    out = []
    ids = _MapIds(problems, topic, t, prefix)
    for ent in msg.decoded.entities:
        pid = ids.strip(ent.id)
        if not ent.lines:
            problems.add(topic, t, f"entity {ent.id!r} has no line primitive")
            continue
        _check_line_pose(problems, topic, t, ent.id, ent.lines[0])
        xy = _points_xy(ent.lines[0])
        if xy.shape[0] < 3:
            problems.add(topic, t, f"polygon {ent.id!r} has {xy.shape[0]} vertices (needs >= 3)")
        if not np.all(np.isfinite(xy)):
            problems.add(topic, t, f"polygon {ent.id!r} has NaN/inf vertices")
        elif _beyond(xy, MAX_COORD_M).any():
            problems.add(topic, t, f"polygon {ent.id!r} has vertices beyond the sane bound |x|, |y| <= "
                                   f"{MAX_COORD_M:g} m")
        layer = _meta(ent).get("layer", default_layer)
        if layer not in allowed_layers:
            problems.add(topic, t, f"polygon {ent.id!r} has layer {layer!r}, expected one of {list(allowed_layers)}")
        z = _points_z(problems, topic, t, f"polygon {ent.id!r}", ent.lines[0]) \
            if _z_source(problems, topic, t, ent) else np.zeros(0)
        out.append(MapPolygon(poly_id=pid, xy=xy, layer=layer, z_m=z))
    return tuple(out)


def _read_lanes(problems: Problems, msg: _Msg) -> tuple[Lane, ...]:
    topic, t = TOPIC_LANES, msg.log_time_ns
    _check_entity_stamps(problems, topic, msg)
    out = []
    lane_ids = _MapIds(problems, topic, t, "lane/")
    for ent in msg.decoded.entities:
        lane_id = lane_ids.strip(ent.id)
        if "," in lane_id:
            problems.add(topic, t, f"lane {ent.id!r}: lane ids must not contain a comma (successor lists are "
                                   "comma-separated)")
        if len(ent.lines) < 3:
            problems.add(topic, t, f"lane {ent.id!r} has {len(ent.lines)} lines (needs [left, right, centerline])")
            continue
        lines, heights = [], []
        with_z = _z_source(problems, topic, t, ent)
        for name, line in zip(("left", "right", "centerline"), ent.lines[:3]):
            _check_line_pose(problems, topic, t, ent.id, line)
            xy = _points_xy(line)
            if xy.shape[0] < 2:
                problems.add(topic, t, f"lane {ent.id!r} {name} has {xy.shape[0]} points (needs >= 2)")
            if not np.all(np.isfinite(xy)):
                problems.add(topic, t, f"lane {ent.id!r} {name} has NaN/inf points")
            elif _beyond(xy, MAX_COORD_M).any():
                problems.add(topic, t, f"lane {ent.id!r} {name} has points beyond the sane bound |x|, |y| <= "
                                       f"{MAX_COORD_M:g} m")
            lines.append(xy)
            heights.append(_points_z(problems, topic, t, f"lane {ent.id!r} {name}", line) if with_z
                           else np.zeros(0))
        md = _meta(ent)

        def ids(key: str) -> tuple[str, ...]:
            return tuple(s for s in md.get(key, "").split(",") if s)

        out.append(Lane(
            lane_id=lane_id,
            left_xy=lines[0], right_xy=lines[1], center_xy=lines[2],
            is_intersection=md.get("is_intersection", "0").strip().lower() in ("1", "true"),
            predecessors=ids("predecessors"), successors=ids("successors"),
            left_neighbor=md.get("left_neighbor", ""), right_neighbor=md.get("right_neighbor", ""),
            lane_type=md.get("lane_type", "VEHICLE"), left_mark=md.get("left_mark", ""),
            right_mark=md.get("right_mark", ""),
            left_z_m=heights[0], right_z_m=heights[1], center_z_m=heights[2],
        ))
    return tuple(out)


def _read_agents(problems: Problems, msgs: list[_Msg]) -> AgentFrames:
    topic = TOPIC_ANNOTATIONS
    times = np.array([m.log_time_ns for m in msgs], np.int64)
    counts, ids, cats, rows, vel_txt = [], [], [], [], []
    for m in msgs:
        n = 0
        seen: set[str] = set()
        _check_entity_stamps(problems, topic, m)
        for ent in m.decoded.entities:
            if ent.id in seen:
                problems.add(topic, m.log_time_ns, f"duplicate entity id {ent.id!r}")
            elif not ent.id:
                problems.add(topic, m.log_time_ns, "entity with an empty id (track ids must be non-empty)")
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
    finite = _finite_rows(raw)
    for r in np.flatnonzero(~finite).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: NaN/inf in box pose or size")
    for r in np.flatnonzero(_beyond(raw[:, 0:3], MAX_COORD_M)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: box centre {raw[r, 0:3].tolist()} is beyond the sane bound "
                                      f"|x|, |y|, |z| <= {MAX_COORD_M:g} m")
    bad_q = _bad_quat(raw[:, 3:7])
    for r in np.flatnonzero(bad_q).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: box orientation {raw[r, 3:7].tolist()} is not a unit "
                                      "quaternion")
    for r in np.flatnonzero(np.any(raw[:, 7:10] <= 0, axis=1)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: box size {raw[r, 7:10].tolist()} must be > 0")
    for r in np.flatnonzero(_beyond(raw[:, 7:10], MAX_BOX_SIZE_M)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: box size {raw[r, 7:10].tolist()} is beyond the plausible "
                                      f"{MAX_BOX_SIZE_M:g} m")
    for r in np.flatnonzero(np.any(given & ~np.isfinite(vel), axis=1)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: NaN/inf velocity {vel[r].tolist()} (leave vx/vy empty "
                                      "when unknown)")
    for r in np.flatnonzero(_beyond(vel, MAX_SPEED_MPS)).tolist():
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: velocity {vel[r].tolist()} is beyond the sane bound "
                                      f"|vx|, |vy| <= {MAX_SPEED_MPS:g} m/s")
    for r in [i for i, c in enumerate(cats) if c not in OBJECT_TYPES]:
        problems.add(topic, row_t[r], f"agent {ids[r]!r}: unknown category {cats[r]!r} (allowed: "
                                      f"{list(OBJECT_TYPES)})")
    state = np.empty((len(rows), len(AgentCol)), np.float64)
    state[:, AgentCol.CX:AgentCol.CZ + 1] = raw[:, 0:3]
    quat = raw[:, 3:7].copy()
    quat[~finite | bad_q] = (0.0, 0.0, 0.0, 1.0)  # reported above; keeps the yaw conversion from raising
    state[:, AgentCol.YAW] = quat_xyzw_to_yaw(quat)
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
        elif abs(val) > MAX_BOX_SIZE_M:
            problems.add(topic, None, f"{key}={info[key]!r} is beyond the plausible {MAX_BOX_SIZE_M:g} m")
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
        _check_file_crcs(raw)
        reader = make_reader(io.BytesIO(raw), validate_crcs=True, decoder_factories=factories)
        decoders: dict[int, Callable[[bytes], Any] | None] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic, t = channel.topic, message.log_time
            accepted = TOPIC_SCHEMAS.get(topic)
            if accepted is None:
                continue  # not part of the layout: ignored
            if not 0 <= t <= MAX_LOG_TIME_NS:
                problems.add(topic, None, f"log_time {t} ns is outside the int64 range")
                unusable.add(topic)
                continue
            last = (topic, t)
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
                    try:
                        dec = next((d for fac in factories
                                    if (d := fac.decoder_for(channel.message_encoding, schema)) is not None), None)
                    except Exception as exc:  # noqa: BLE001 - a schema record whose data does not parse
                        problems.add(topic, t, f"schema {schema_name!r} ({schema.encoding}) is unusable: "
                                               f"{type(exc).__name__}: {exc}")
                        dec = False
                    if dec is None:
                        problems.add(topic, t, f"no decoder for message encoding {channel.message_encoding!r} "
                                               f"with schema {schema_name!r} (use protobuf or json)")
                    decoders[channel.id] = dec or None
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


_DATA_END_LEN: Final[int] = 1 + 8 + 4  # opcode, record length, data_section_crc
_OP_FOOTER: Final[int] = 0x02
_OP_DATA_END: Final[int] = 0x0F


def _check_file_crcs(raw: bytes) -> None:
    """Verify the footer, the summary CRC and the data-section CRC before anything is parsed (the mcap reader checks
    neither: it trusts the summary and never reads the ``DataEnd`` record when seeking). A CRC of 0 is "not
    computed" (MCAP allows it) and skipped."""
    if len(raw) < 2 * len(_MCAP_MAGIC) + _FOOTER_LEN + _DATA_END_LEN or raw[-len(_MCAP_MAGIC):] != _MCAP_MAGIC:
        raise ValueError("missing MCAP footer magic (file truncated?)")
    footer = len(raw) - len(_MCAP_MAGIC) - _FOOTER_LEN
    if raw[footer] != _OP_FOOTER or struct.unpack_from("<Q", raw, footer + 1)[0] != _FOOTER_LEN - 9:
        raise ValueError(f"no footer record at byte {footer}")
    summary_start, crc = struct.unpack_from("<Q", raw, footer + 9)[0], struct.unpack_from("<I", raw, footer + 25)[0]
    if summary_start > footer or (summary_start and summary_start < len(_MCAP_MAGIC) + _DATA_END_LEN):
        raise ValueError(f"footer summary_start {summary_start} is outside the file")
    if crc and summary_start and zlib.crc32(raw[summary_start:footer + 25]) != crc:
        raise ValueError("summary section CRC mismatch")
    data_end = (summary_start or footer) - _DATA_END_LEN
    if raw[data_end] != _OP_DATA_END or struct.unpack_from("<Q", raw, data_end + 1)[0] != 4:
        raise ValueError(f"no DataEnd record at byte {data_end}, where the data section must end")
    data_crc = struct.unpack_from("<I", raw, data_end + 9)[0]
    if data_crc and zlib.crc32(memoryview(raw)[:data_end]) != data_crc:
        raise ValueError("data section CRC mismatch (header, chunks or metadata damaged)")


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
                _stamp_differs(problems, topic, m.log_time_ns, tf,
                               f"transform {tf.parent_frame_id}->{tf.child_frame_id}: ")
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
    for i in np.flatnonzero(_beyond(pose[:, 0:3], MAX_COORD_M)).tolist():
        problems.add(TOPIC_TF, pose_time[i], f"{MAP_FRAME}->{EGO_FRAME} position {pose[i, 0:3].tolist()} is beyond "
                                             f"the sane bound |x|, |y|, |z| <= {MAX_COORD_M:g} m")
    for i in np.flatnonzero(_bad_quat(pose[:, 3:7])).tolist():
        problems.add(TOPIC_TF, pose_time[i], f"{MAP_FRAME}->{EGO_FRAME} rotation {pose[i, 3:7].tolist()} is not a unit "
                                             "quaternion")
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
    for m in cmds:
        _check_command_stamp(problems, m)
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
    log = LogSegment(
        log_id=meta["log_id"], dataset=meta["dataset"], pose_time_ns=pose_time,
        ego_xyz_m=pose[:, 0:3].copy(), ego_yaw_rad=quat_xyzw_to_yaw(pose[:, 3:7]),
        agents=agents, map=MapData(drivable=drivable, lanes=lanes, crosswalks=crosswalks),
        command_time_ns=cmd_time, command=cmd_val, command_source=command_source, camera=camera,
        image_time_ns=img_time, image_jpeg=jpegs, ego=meta["ego"], map_name=meta["map_name"],
        base_link_origin=meta["base_link_origin"], time_epoch=meta["time_epoch"], license=meta["license"],
        source=meta["source"],
    )
    for issue in check_log(log):  # backstop: never return what write_log would refuse
        problems.add("(layout)", None, f"the log as read would not be writable: {issue}")
    problems.raise_if_any()
    return log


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
    for topic, msgs in ((TOPIC_IMAGE, images), (TOPIC_CAMERA_INFO, infos)):
        for m in msgs:
            _stamp_differs(problems, topic, m.log_time_ns, m.decoded)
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
    elif np.any(np.abs(K) > MAX_INTRINSIC) or not (K[0] > 0 and K[4] > 0):
        problems.add(TOPIC_CAMERA_INFO, t, f"K {K.tolist()} must have fx, fy > 0 and entries within the sane bound "
                                           f"{MAX_INTRINSIC:g}")
    if not (0 < c.width <= MAX_IMAGE_SIDE_PX and 0 < c.height <= MAX_IMAGE_SIDE_PX):
        problems.add(TOPIC_CAMERA_INFO, t, f"image size {c.width}x{c.height} must be in 1..{MAX_IMAGE_SIDE_PX}")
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
        if not np.all(np.isfinite(vals)) or _bad_quat(vals[None, 3:])[0] \
                or _beyond(vals[None, :3], MAX_EXTRINSIC_M)[0]:
            problems.add(TOPIC_TF_STATIC, ext[0], f"invalid {EGO_FRAME}->{c.frame_id} transform {vals.tolist()} "
                                                  f"(needs finite values, a unit quaternion and a translation within "
                                                  f"{MAX_EXTRINSIC_M:g} m)")
        else:
            ego_from_cam[:3, :3] = quat_xyzw_to_rotmat(vals[3:])
            ego_from_cam[:3, 3] = vals[:3]
    cam = CameraInfo(width=int(c.width), height=int(c.height), K=K.reshape(3, 3), ego_from_cam=ego_from_cam,
                     frame_id=c.frame_id or "cam_front")
    return cam, img_time, jpegs



def read_log_camera(path: str | Path) -> tuple[str, CameraInfo | None]:
    """``(log_id, camera)`` of a layout-v1 log, decoding only the metadata and the camera topics: for exports that
    need a log's calibration without its poses, agents and images (``inspect``). The file's CRCs, the schema names
    and the calibration are checked as :func:`read_log` checks them.

    Raises:
        LogValidationError: a damaged file, a missing ``dawam.log_info`` or ``log_id``, or a bad calibration.
    """
    path = Path(path)
    problems = Problems(str(path))
    raw = path.read_bytes()
    by_topic: dict[str, list[_Msg]] = {}
    extrinsic: dict[str, tuple[int, tuple[float, ...]]] = {}
    infos: list[dict[str, str]] = []
    topics = (TOPIC_TF_STATIC, TOPIC_TF, TOPIC_CAMERA_INFO)
    try:
        _check_file_crcs(raw)
        reader = make_reader(io.BytesIO(raw), validate_crcs=True,
                             decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=list(topics),
                                                                             log_time_order=False):
            name = schema.name if schema is not None else "<none>"
            if name not in TOPIC_SCHEMAS[channel.topic]:
                problems.add(channel.topic, message.log_time, f"unknown schema {name!r} (expected "
                                                              f"{' or '.join(TOPIC_SCHEMAS[channel.topic])})")
            elif channel.topic == TOPIC_CAMERA_INFO:
                by_topic.setdefault(TOPIC_CAMERA_INFO, []).append(_Msg(message.log_time, decoded))
            else:
                for tf in _transforms(decoded):
                    if tf.parent_frame_id == EGO_FRAME and tf.child_frame_id not in extrinsic:
                        tr, ro = tf.translation, tf.rotation
                        extrinsic[tf.child_frame_id] = (message.log_time, (tr.x, tr.y, tr.z, ro.x, ro.y, ro.z, ro.w))
        infos = [dict(m.metadata) for m in reader.iter_metadata() if m.name == LOG_INFO_NAME]
    except Exception as exc:  # noqa: BLE001 - mcap, decoder, zstd/lz4 errors on bad bytes: one problem, the reason
        problems.add("(file structure)", None, f"cannot read the camera of this MCAP file: {type(exc).__name__}: "
                                               f"{exc}")
        problems.raise_if_any()
    log_id = infos[0].get("log_id", "") if infos else ""
    if not log_id:
        problems.add(METADATA_TOPIC, None, f"missing metadata record {LOG_INFO_NAME!r} or its log_id")
    camera, _, _ = _read_camera(problems, by_topic, extrinsic, np.zeros(0, np.int64), check_images=False)
    problems.raise_if_any()
    return log_id, camera
