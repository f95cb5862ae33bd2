"""dawam log layout v1: MCAP round trip, determinism, and one test per validation rule."""

from __future__ import annotations

import io
import struct
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory

from dawam_core import rotation
from pipeline.log import LOG_INFO_NAME, LogValidationError, layout, read_log, write, write_log
from pipeline.types import (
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

T0_NS = 1_700_000_000_123_456_789  # unix ns, deliberately not a round number
DT_NS = 100_000_000


def _jpeg(i: int, w: int = 32, h: int = 16) -> bytes:
    img = np.full((h, w, 3), 40 * i % 255, np.uint8)
    img[:, i % w] = 255
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_log(seconds: float = 3.0, n_extra_agents: int = 0, image_every: int = 5, image_size=(32, 16)) -> LogSegment:
    """Straight ego at 10 m/s along a heading of 0.3 rad, a lead car, a pedestrian that appears mid-log, a cone."""
    T = int(round(seconds * 10)) + 1
    t = T0_NS + DT_NS * np.arange(T, dtype=np.int64)
    t_s = (t - T0_NS) * 1e-9
    yaw = 0.3
    xyz = np.stack([2000.5 + 10 * t_s * np.cos(yaw), -317.25 + 10 * t_s * np.sin(yaw), np.full(T, 12.75)], -1)
    ids, cats, rows, counts = [], [], [], []
    rng = np.random.default_rng(0)
    for f in range(T):
        n = 0
        # lead vehicle 20 m ahead, 9 m/s
        c = xyz[f] + np.array([np.cos(yaw), np.sin(yaw), 0.0]) * (20 - t_s[f])
        rows.append([c[0], c[1], 13.5, yaw, 4.8, 2.0, 1.6, 9 * np.cos(yaw), 9 * np.sin(yaw)])
        ids.append("vehicle-3f2a9c7e-0b1d-4e5f-8a6b-7c8d9e0f1a2b")  # full, long track id
        cats.append("vehicle")
        n += 1
        if f >= T // 2:  # pedestrian appears mid-log; its first velocity is unknown
            v = [np.nan, np.nan] if f == T // 2 else [0.0, 1.3]
            rows.append([2010.0, -300.0 + 0.13 * (f - T // 2), 12.9, 1.5707963267948966, 0.6, 0.7, 1.8, *v])
            ids.append("pedestrian-77")
            cats.append("pedestrian")
            n += 1
        rows.append([2015.125, -310.5, 12.4, -2.9, 0.4, 0.4, 0.9, 0.0, 0.0])
        ids.append("cone-1")
        cats.append("traffic_cone")
        n += 1
        for k in range(n_extra_agents):
            rows.append([1900 + 3 * k + rng.random(), -250 - k, 13.0, rng.uniform(-3, 3), 4.5, 1.9, 1.5, 5.0, -1.0])
            ids.append(f"extra-{k:03d}")
            cats.append("vehicle")
            n += 1
        counts.append(n)
    agents = AgentFrames(time_ns=t.copy(), frame_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                         track_id=np.array(ids), category=np.array(cats), state=np.array(rows, np.float64))
    lane_a = Lane("la", left_xy=np.array([[0.0, 1.75], [50.0, 1.75], [100.0, 1.8]]),
                  right_xy=np.array([[0.0, -1.75], [100.0, -1.75]]), center_xy=np.array([[0.0, 0.0], [100.0, 0.025]]),
                  successors=("lb",), left_neighbor="lc", lane_type="VEHICLE", left_mark="DASHED_WHITE",
                  right_mark="SOLID_WHITE")
    lane_b = Lane("lb", left_xy=np.array([[100.0, 1.8], [120.0, 10.0]]), right_xy=np.array([[100.0, -1.75],
                                                                                              [124.0, 9.0]]),
                  center_xy=np.array([[100.0, 0.025], [121.5, 9.5]]), is_intersection=True, predecessors=("la",),
                  successors=("x1", "x2"), lane_type="VEHICLE")
    drivable = (MapPolygon("rb-1", np.array([[-5.0, -5.0], [105.0, -5.0], [105.0, 5.0], [-5.0, 5.0]]), "ROADBLOCK"),
                MapPolygon("int-9", np.array([[100.0, -5.0], [130.0, -5.0], [130.0, 20.0], [100.0, 20.0],
                                              [95.0, 7.0]]), "INTERSECTION"))
    crosswalks = (MapPolygon("cw-1", np.array([[90.0, -5.0], [94.0, -5.0], [94.0, 5.0], [90.0, 5.0]]), "CROSSWALK"),)
    K = np.array([[40.0, 0.0, 16.0], [0.0, 40.0, 8.0], [0.0, 0.0, 1.0]])
    ego_from_cam = np.eye(4)
    ego_from_cam[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # optical: z fwd, x right, y down
    ego_from_cam[:3, 3] = [1.5, 0.02, 1.6]
    cam = CameraInfo(width=image_size[0], height=image_size[1], K=K, ego_from_cam=ego_from_cam)
    img_idx = np.arange(0, T, image_every)
    cmd_t = t[::5].copy()
    cmd = np.array([DrivingCommand(i % 4) for i in range(len(cmd_t))], np.int8)
    return LogSegment(
        log_id="test-log-001", dataset="unit", pose_time_ns=t, ego_xyz_m=xyz, ego_yaw_rad=np.full(T, yaw),
        agents=agents, map=MapData(drivable=drivable, lanes=(lane_a, lane_b), crosswalks=crosswalks),
        command_time_ns=cmd_t, command=cmd, camera=cam, image_time_ns=t[img_idx].copy(),
        image_jpeg=tuple(_jpeg(int(i), *image_size) for i in img_idx),
        ego=EgoSpec(length_m=4.9, width_m=1.95, height_m=1.5, rear_axle_to_center_m=1.3, wheel_base_m=2.9),
        map_name="test-town", license="CC0", source="tests/test_logio.py",
    )


def assert_logs_equal(a: LogSegment, b: LogSegment) -> None:
    for name in ("log_id", "dataset", "map_name", "base_link_origin", "time_epoch", "license", "source", "ego",
                 "image_jpeg", "command_source"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("pose_time_ns", "ego_xyz_m", "command_time_ns", "command", "image_time_ns"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert b.pose_time_ns.dtype == np.int64 and b.command.dtype == np.int8
    np.testing.assert_allclose(b.ego_yaw_rad, a.ego_yaw_rad, rtol=0, atol=1e-12)
    ga, gb = a.agents, b.agents
    for name in ("time_ns", "frame_start", "track_id", "category"):
        np.testing.assert_array_equal(getattr(ga, name), getattr(gb, name), err_msg=name)
    exact = [c for c in AgentCol if c != AgentCol.YAW]
    np.testing.assert_array_equal(ga.state[:, exact], gb.state[:, exact])  # NaN (unknown velocity) == NaN
    np.testing.assert_allclose(gb.state[:, AgentCol.YAW], ga.state[:, AgentCol.YAW], rtol=0, atol=1e-12)
    assert len(a.map.lanes) == len(b.map.lanes)
    for la, lb in zip(a.map.lanes, b.map.lanes):
        for f in ("lane_id", "is_intersection", "predecessors", "successors", "left_neighbor", "right_neighbor",
                  "lane_type", "left_mark", "right_mark"):
            assert getattr(la, f) == getattr(lb, f), f
        for f in ("left_xy", "right_xy", "center_xy"):
            np.testing.assert_array_equal(getattr(la, f), getattr(lb, f))
    for pa_all, pb_all in ((a.map.drivable, b.map.drivable), (a.map.crosswalks, b.map.crosswalks)):
        assert [(p.poly_id, p.layer) for p in pa_all] == [(p.poly_id, p.layer) for p in pb_all]
        for pa, pb in zip(pa_all, pb_all):
            np.testing.assert_array_equal(pa.xy, pb.xy)
    assert (a.camera is None) == (b.camera is None)
    if a.camera is not None:
        ca, cb = a.camera, b.camera
        assert (ca.width, ca.height, ca.frame_id) == (cb.width, cb.height, cb.frame_id)
        np.testing.assert_array_equal(ca.K, cb.K)
        np.testing.assert_allclose(cb.ego_from_cam, ca.ego_from_cam, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------ round trip


def test_round_trip(tmp_path: Path) -> None:
    log = make_log()
    path = tmp_path / "log.mcap"
    write_log(log, path)
    back = read_log(path)
    assert_logs_equal(log, back)
    assert back.agents.num_frames == 31 and "pedestrian-77" not in back.agents.frame(0)[0]
    assert not list(tmp_path.glob(".*.tmp")), "atomic write left a temporary file"


@pytest.mark.parametrize("compression,encoding", [("lz4", "protobuf"), ("none", "json"), ("zstd", "json")])
def test_reader_accepts_lz4_and_json(tmp_path: Path, compression: str, encoding: str) -> None:
    log = make_log(seconds=1.5)
    path = tmp_path / "log.mcap"
    write._write_log(log, path, compression=compression, message_encoding=encoding)
    assert_logs_equal(log, read_log(path))


def test_yaw_round_trip_accuracy() -> None:
    yaw = np.linspace(-2 * np.pi + 1e-9, 2 * np.pi, 100_001)
    back = rotation.quat_xyzw_to_yaw(rotation.yaw_to_quat_xyzw(yaw))
    assert np.max(np.abs(back - yaw)) < 1e-14
    # Outside (-2π, 2π] the angle comes back congruent mod 2π.
    far = rotation.quat_xyzw_to_yaw(rotation.yaw_to_quat_xyzw(np.array([7.0])))
    assert abs(np.angle(np.exp(1j * (far[0] - 7.0)))) < 1e-14


def test_file_layout_is_foxglove_and_v1(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_log(make_log(seconds=1.0), path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schemas = {ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding)
                   for ch in summary.channels.values()}
        assert schemas[layout.TOPIC_TF] == ("foxglove.FrameTransform", "protobuf")
        assert schemas[layout.TOPIC_ANNOTATIONS] == ("foxglove.SceneUpdate", "protobuf")
        assert schemas[layout.TOPIC_IMAGE] == ("foxglove.CompressedImage", "protobuf")
        assert schemas[layout.TOPIC_CAMERA_INFO] == ("foxglove.CameraCalibration", "protobuf")
        assert schemas[layout.TOPIC_ODOM] == ("foxglove.Odometry", "protobuf")
        assert schemas[layout.TOPIC_COMMAND] == ("dawam.DrivingCommand", "json")
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        info = next(m.metadata for m in reader.iter_metadata() if m.name == LOG_INFO_NAME)
        assert info["dawam_layout_version"] == "1" and info["base_link_origin"] == "rear_axle"
        assert set(layout.LOG_INFO_KEYS) <= set(info)
        lanes = next(d for _, _, _, d in reader.iter_decoded_messages(topics=[layout.TOPIC_LANES]))
        ent = lanes.entities[0]
        assert ent.id == "lane/la" and [ln.type for ln in ent.lines] == [0, 0, 0]  # LINE_STRIP
        md = {kv.key: kv.value for kv in ent.metadata}
        assert md["successors"] == "lb" and md["is_intersection"] == "0" and md["left_neighbor"] == "lc"
        ann = next(d for _, _, _, d in reader.iter_decoded_messages(topics=[layout.TOPIC_ANNOTATIONS]))
        cube = ann.entities[0].cubes[0]
        assert (cube.size.x, cube.size.y, cube.size.z) == (4.8, 2.0, 1.6)
        assert cube.pose.orientation.x == 0.0 and cube.pose.orientation.y == 0.0


def test_deterministic_bytes(tmp_path: Path) -> None:
    log = make_log()
    write_log(log, tmp_path / "a.mcap")
    time.sleep(0.01)
    write_log(log, tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    # Rewriting what was read gives the same bytes again.
    write_log(read_log(tmp_path / "a.mcap"), tmp_path / "c.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "c.mcap").read_bytes()


def test_log_without_camera_or_agents(tmp_path: Path) -> None:
    log = make_log(seconds=1.0).replace(camera=None, image_time_ns=np.zeros(0, np.int64), image_jpeg=())
    log = log.replace(agents=AgentFrames(time_ns=log.pose_time_ns.copy(),
                                         frame_start=np.zeros(len(log.pose_time_ns) + 1, np.int64),
                                         track_id=np.zeros(0, "<U1"), category=np.zeros(0, "<U1"),
                                         state=np.zeros((0, 9))))
    write_log(log, tmp_path / "log.mcap")
    back = read_log(tmp_path / "log.mcap")
    assert back.camera is None and back.image_jpeg == () and back.agents.num_frames == 11
    assert_logs_equal(log, back)


def test_writer_rejects_bad_log_atomically(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    bad = log.replace(ego_xyz_m=np.where(np.arange(11)[:, None] == 3, np.nan, log.ego_xyz_m))
    path = tmp_path / "log.mcap"
    with pytest.raises(ValueError, match="non-finite ego pose"):
        write_log(bad, path)
    assert not path.exists() and not list(tmp_path.iterdir())


def test_command_source_round_trips_and_is_validated(tmp_path: Path) -> None:
    log = make_log(seconds=1.0).replace(command_source="derived")
    write_log(log, tmp_path / "d.mcap")
    assert read_log(tmp_path / "d.mcap").command_source == "derived"
    with pytest.raises(ValueError, match="command_source 'gps'"):
        write_log(log.replace(command_source="gps"), tmp_path / "g.mcap")


def test_read_speed_20s_200_frames_50_agents(tmp_path: Path) -> None:
    log = make_log(seconds=19.9, n_extra_agents=47, image_every=1, image_size=(512, 256))
    assert len(log.image_jpeg) == 200 and log.agents.frame(0)[0].shape[0] == 49
    path = tmp_path / "big.mcap"
    write_log(log, path)
    read_log(path)  # warm-up (imports, protobuf class building)
    t = time.perf_counter()
    back = read_log(path)
    dt = time.perf_counter() - t
    assert len(back.image_jpeg) == 200
    assert dt < 2.0, f"read_log took {dt:.2f} s"  # ~0.2-0.3 s measured; loose bound for a loaded CI machine


def test_docs_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    doc = Path(__file__).resolve().parents[1] / "docs" / "log_format.md"
    code = doc.read_text().split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(doc), "exec"), {})
    assert (tmp_path / "logs" / "run7.mcap").stat().st_mode & 0o044  # readable by others, unlike mkstemp's 0600


# ------------------------------------------------------------------------------------------------ validation


def _problems(path: Path) -> LogValidationError:
    with pytest.raises(LogValidationError) as info:
        read_log(path)
    return info.value


def assert_problem(err: LogValidationError, path: Path, topic: str, log_time_ns: int | None, *words: str) -> None:
    """Some line of the error names ``path``, ``topic`` and ``log_time_ns`` and contains ``words``."""
    t = "n/a" if log_time_ns is None else f"{log_time_ns} ns"
    lines = [ln for ln in str(err).splitlines()
             if str(path) in ln and f"topic {topic}," in ln and f"log_time {t}" in ln]
    assert lines, f"no problem for {topic} at {t} in:\n{err}"
    assert any(all(w in ln for w in words) for ln in lines), f"{words} not in {lines}"


def _write_bad(tmp_path: Path, log: LogSegment, **kw: Any) -> Path:
    path = tmp_path / "bad.mcap"
    write._write_log(log, path, check=False, **kw)
    return path


def rewrite(src: Path, dst: Path, *, schema_names: dict[str, str] | None = None,
            edit: Callable[[str, int, bytes], bytes | None] | None = None,
            metadata: Callable[[dict[str, str]], dict[str, str]] | None = None,
            retime: Callable[[str, int], int] | None = None) -> Path:
    """Copy an MCAP with the plain ``mcap`` writer (file order kept), renaming schemas per topic and editing message
    data, log times and metadata."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        msgs = list(reader.iter_messages(log_time_order=False))
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    out = io.BytesIO()
    w = McapWriter(out)
    w.start()
    ch_map = {}
    for ch in summary.channels.values():
        sc = summary.schemas[ch.schema_id]
        name = (schema_names or {}).get(ch.topic, sc.name)
        sid = w.register_schema(name=name, encoding=sc.encoding, data=sc.data)
        ch_map[ch.id] = w.register_channel(topic=ch.topic, message_encoding=ch.message_encoding, schema_id=sid)
    for _, ch, m in msgs:
        data = edit(ch.topic, m.log_time, m.data) if edit else m.data
        t = retime(ch.topic, m.log_time) if retime else m.log_time
        if data is not None:
            w.add_message(ch_map[ch.id], log_time=t, data=data, publish_time=t)
    for name, md in meta:
        w.add_metadata(name, metadata(md) if metadata else md)
    w.finish()
    dst.write_bytes(out.getvalue())
    return dst


@pytest.fixture
def good(tmp_path: Path) -> tuple[LogSegment, Path]:
    log = make_log(seconds=1.0)
    path = tmp_path / "good.mcap"
    write_log(log, path)
    return log, path


def test_truncated_file(tmp_path: Path, good) -> None:
    _, src = good
    raw = src.read_bytes()
    path = tmp_path / "truncated.mcap"
    path.write_bytes(raw[: len(raw) * 2 // 3])
    err = _problems(path)
    assert len(err.problems) == 1 and "truncated or corrupt" in str(err) and str(path) in str(err)
    p = err.problems[0]
    assert p.topic.startswith("/") and p.log_time_ns is not None  # the last message that could still be read
    assert_problem(err, path, p.topic, p.log_time_ns, "readable up to")
    path.write_bytes(raw[:5])
    err = _problems(path)
    assert "truncated or corrupt" in str(err) and str(path) in str(err)


@pytest.mark.parametrize("where", ["chunk", "summary"])
def test_corrupt_bytes(tmp_path: Path, good, where: str) -> None:
    _, src = good
    raw = bytearray(src.read_bytes())
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = summary.chunk_indexes[0]
    at = chunk.chunk_start_offset + chunk.chunk_length // 2 if where == "chunk" else len(raw) - 200
    raw[at: at + 16] = bytes(b ^ 0x5A for b in raw[at: at + 16])
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(raw))
    err = _problems(path)
    assert len(err.problems) == 1 and "truncated or corrupt" in str(err) and str(path) in str(err)


def test_not_an_mcap(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("hello, this is not a log")
    err = _problems(path)
    assert "truncated or corrupt" in str(err) and "(file structure)" in str(err) and "log_time n/a" in str(err)


def test_nan_pose(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    xyz = log.ego_xyz_m.copy()
    xyz[4, 1] = np.nan
    path = _write_bad(tmp_path, log.replace(ego_xyz_m=xyz))
    err = _problems(path)
    assert_problem(err, path, "/tf", int(log.pose_time_ns[4]), "NaN/inf", "pose")


def test_nan_box_and_inf_velocity(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    st = log.agents.state.copy()
    st[0, AgentCol.CX] = np.nan
    st[log.agents.frame_start[2], AgentCol.VX] = np.inf
    path = _write_bad(tmp_path, log.replace(agents=log.agents.__class__(**{**log.agents.__dict__, "state": st})))
    err = _problems(path)
    assert_problem(err, path, "/markers/annotations", int(log.agents.time_ns[0]), "NaN/inf in box")
    assert_problem(err, path, "/markers/annotations", int(log.agents.time_ns[2]), "NaN/inf velocity")
    assert err.total == 2


def test_zero_box_size(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    st = log.agents.state.copy()
    f = 3
    st[log.agents.frame_start[f] + 1, AgentCol.WIDTH] = 0.0
    st[log.agents.frame_start[f + 1], AgentCol.LENGTH] = -1.0
    path = _write_bad(tmp_path, log.replace(agents=AgentFrames(**{**log.agents.__dict__, "state": st})))
    err = _problems(path)
    assert_problem(err, path, "/markers/annotations", int(log.agents.time_ns[f]), "cone-1", "must be > 0")
    assert_problem(err, path, "/markers/annotations", int(log.agents.time_ns[f + 1]), "vehicle-3f2a", "must be > 0")


def test_two_vertex_polygon_and_nan_vertex(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    da = (MapPolygon("thin", np.array([[0.0, 0.0], [1.0, 0.0]])), *log.map.drivable)
    cw = (MapPolygon("cw-nan", np.array([[0.0, 0.0], [1.0, np.nan], [1.0, 1.0]]), "CROSSWALK"),)
    path = _write_bad(tmp_path, log.replace(map=MapData(drivable=da, lanes=log.map.lanes, crosswalks=cw)))
    err = _problems(path)
    t0 = int(log.pose_time_ns[0])
    assert_problem(err, path, "/map/drivable_area", t0, "da/thin", "2 vertices")
    assert_problem(err, path, "/map/crosswalks", t0, "cw/cw-nan", "NaN/inf")


def test_duplicate_and_non_monotonic_timestamps(tmp_path: Path, good) -> None:
    log, src = good
    pt = log.pose_time_ns.copy()
    pt[5] = pt[4]  # duplicate pose time
    bad = _write_bad(tmp_path, log.replace(pose_time_ns=pt))
    ct = log.command_time_ns
    swap = {int(ct[1]): int(ct[2]), int(ct[2]): int(ct[1])}  # commands out of order in the file
    path = rewrite(bad, tmp_path / "order.mcap",
                   retime=lambda topic, t: swap.get(t, t) if topic == "/planning/driving_command" else t)
    err = _problems(path)
    assert_problem(err, path, "/tf", int(pt[4]), "duplicate timestamp")
    assert_problem(err, path, "/planning/driving_command", int(ct[1]), "non-monotonic")


def test_duplicate_entity_ids(tmp_path: Path, good) -> None:
    log, src = good
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    t_bad = int(log.agents.time_ns[2])

    def dup(topic: str, t: int, data: bytes) -> bytes:
        if topic in ("/markers/annotations", "/map/lanes") and (t == t_bad or topic == "/map/lanes"):
            msg = SceneUpdate.FromString(data)
            msg.entities.add().CopyFrom(msg.entities[0])
            return msg.SerializeToString()
        return data

    path = rewrite(src, tmp_path / "dup.mcap", edit=dup)
    err = _problems(path)
    assert_problem(err, path, "/markers/annotations", t_bad, "duplicate entity id", "vehicle-3f2a")
    assert_problem(err, path, "/map/lanes", int(log.pose_time_ns[0]), "duplicate entity id 'lane/la'")


@pytest.mark.parametrize("topic", ["/tf", "/markers/annotations", "/map/drivable_area", "/map/lanes",
                                   "/planning/driving_command"])
def test_missing_required_topic(tmp_path: Path, topic: str) -> None:
    path = _write_bad(tmp_path, make_log(seconds=1.0), skip_topics=[topic])
    err = _problems(path)
    assert_problem(err, path, topic, None, "required topic is missing")


def test_missing_metadata_and_camera_info(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    path = _write_bad(tmp_path, log, skip_metadata=True, skip_topics=["/cam_front/camera_info"])
    err = _problems(path)
    assert_problem(err, path, "metadata dawam.log_info", None, "missing metadata record")
    assert_problem(err, path, "/cam_front/camera_info", int(log.image_time_ns[0]), "needs /cam_front/camera_info")


def test_missing_camera_extrinsic(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    path = _write_bad(tmp_path, log, skip_topics=["/tf_static"])
    err = _problems(path)
    assert_problem(err, path, "/tf_static", int(log.pose_time_ns[0]), "base_link->cam_front")


def test_unknown_schema_on_known_topic(tmp_path: Path, good) -> None:
    log, src = good
    path = rewrite(src, tmp_path / "schema.mcap", schema_names={"/markers/annotations": "foxglove.PosesInFrame",
                                                                  "/cam_front/image_rect_compressed": "my.Image"})
    err = _problems(path)
    assert_problem(err, path, "/markers/annotations", int(log.agents.time_ns[0]), "unknown schema",
                   "foxglove.PosesInFrame")
    assert_problem(err, path, "/cam_front/image_rect_compressed", int(log.image_time_ns[0]), "unknown schema",
                   "my.Image")


def test_undecodable_image(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    jpegs = list(log.image_jpeg)
    jpegs[1] = b"\xff\xd8" + bytes(range(256)) * 4  # JPEG magic, garbage after
    path = _write_bad(tmp_path, log.replace(image_jpeg=tuple(jpegs)))
    err = _problems(path)
    assert_problem(err, path, "/cam_front/image_rect_compressed", int(log.image_time_ns[1]), "does not decode")
    assert err.total == 1


def test_tf_does_not_cover_annotations(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    keep = slice(2, 9)
    path = _write_bad(tmp_path, log.replace(pose_time_ns=log.pose_time_ns[keep], ego_xyz_m=log.ego_xyz_m[keep],
                                            ego_yaw_rad=log.ego_yaw_rad[keep]))
    err = _problems(path)
    assert_problem(err, path, "/tf", int(log.agents.time_ns[0]), "does not cover", "first annotation")
    assert_problem(err, path, "/tf", int(log.agents.time_ns[-1]), "does not cover", "last annotation")


def test_error_is_picklable(tmp_path: Path) -> None:
    import pickle

    path = _write_bad(tmp_path, make_log(seconds=1.0), skip_topics=["/map/lanes"])
    err = _problems(path)
    back = pickle.loads(pickle.dumps(err))
    assert str(back) == str(err) and back.problems == err.problems and back.path == str(path)


def test_wrong_layout_version(tmp_path: Path, good) -> None:
    _, src = good
    path = rewrite(src, tmp_path / "v2.mcap", metadata=lambda md: {**md, "dawam_layout_version": "2"})
    err = _problems(path)
    assert_problem(err, path, "metadata dawam.log_info", None, "dawam_layout_version is '2'")


def test_collects_every_problem_up_to_cap(tmp_path: Path) -> None:
    log = make_log(seconds=2.0)
    st = log.agents.state.copy()
    st[:, AgentCol.HEIGHT] = 0.0  # every box of every frame
    xyz = log.ego_xyz_m.copy()
    xyz[7] = np.inf
    path = _write_bad(tmp_path, log.replace(ego_xyz_m=xyz, agents=AgentFrames(**{**log.agents.__dict__,
                                                                                   "state": st})))
    err = _problems(path)
    assert err.total == len(st) + 1 > layout.MAX_PROBLEMS
    assert len(err.problems) == layout.MAX_PROBLEMS
    assert f"and {err.total - layout.MAX_PROBLEMS} more" in str(err)
    assert_problem(err, path, "/tf", int(log.pose_time_ns[7]), "NaN/inf")


# ------------------------------------------------------------------------------------------------ sane bounds


def test_pose_at_1e300_m(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    xyz = log.ego_xyz_m.copy()
    xyz[4, 0] = 1e300
    with pytest.raises(ValueError, match="ego position beyond 1e\\+07 m"):
        write_log(log.replace(ego_xyz_m=xyz), tmp_path / "refused.mcap")
    path = _write_bad(tmp_path, log.replace(ego_xyz_m=xyz))
    err = _problems(path)
    assert_problem(err, path, "/tf", int(log.pose_time_ns[4]),
                   "map->base_link position [1e+300,", "is beyond the sane bound |x|, |y|, |z| <= 1e+07 m")
    assert err.total == 1


def test_absurd_boxes_and_velocities(tmp_path: Path) -> None:
    log = make_log(seconds=1.0)
    st = log.agents.state.copy()
    fs = log.agents.frame_start
    st[fs[1], AgentCol.CY] = -2e7
    st[fs[2], AgentCol.LENGTH] = 500.0
    st[fs[3], AgentCol.VX] = 1e4
    path = _write_bad(tmp_path, log.replace(agents=AgentFrames(**{**log.agents.__dict__, "state": st})))
    err = _problems(path)
    t = log.agents.time_ns
    assert_problem(err, path, "/markers/annotations", int(t[1]), "vehicle-3f2a", "box centre", "sane bound")
    assert_problem(err, path, "/markers/annotations", int(t[2]), "box size", "plausible 100 m")
    assert_problem(err, path, "/markers/annotations", int(t[3]), "velocity", "|vx|, |vy| <= 200 m/s")
    assert err.total == 3


def test_map_points_and_ego_dimensions_bounded(tmp_path: Path, good) -> None:
    log, src = good
    bad_lane = Lane("far", left_xy=np.array([[0.0, 1.0], [3e7, 1.0]]), right_xy=np.array([[0.0, -1.0], [1.0, -1.0]]),
                    center_xy=np.array([[0.0, 0.0], [1.0, 0.0]]))
    path = _write_bad(tmp_path, log.replace(map=MapData(drivable=log.map.drivable, lanes=(*log.map.lanes, bad_lane),
                                                        crosswalks=log.map.crosswalks)))
    err = _problems(path)
    assert_problem(err, path, "/map/lanes", int(log.pose_time_ns[0]), "lane 'lane/far' left", "sane bound")
    path = rewrite(src, tmp_path / "ego.mcap", metadata=lambda md: {**md, "ego_length_m": "1e300"})
    err = _problems(path)
    assert_problem(err, path, "metadata dawam.log_info", None, "ego_length_m='1e300'", "plausible 100 m")


def test_zero_quaternion_box(tmp_path: Path, good) -> None:
    log, src = good
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    t_bad = int(log.agents.time_ns[3])

    def zero(topic: str, t: int, data: bytes) -> bytes:
        if topic == "/markers/annotations" and t == t_bad:
            msg = SceneUpdate.FromString(data)
            o = msg.entities[0].cubes[0].pose.orientation
            o.x = o.y = o.z = o.w = 0.0
            return msg.SerializeToString()
        return data

    path = rewrite(src, tmp_path / "q.mcap", edit=zero)
    err = _problems(path)
    assert_problem(err, path, "/markers/annotations", t_bad, "vehicle-3f2a", "not a unit quaternion")
    assert err.total == 1


def test_lane_id_with_comma_is_refused(tmp_path: Path, good) -> None:
    log, src = good
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    def comma(topic: str, t: int, data: bytes) -> bytes:
        if topic == "/map/lanes":
            msg = SceneUpdate.FromString(data)
            msg.entities[0].id = "lane/a,b"
            return msg.SerializeToString()
        return data

    path = rewrite(src, tmp_path / "comma.mcap", edit=comma)
    assert_problem(_problems(path), path, "/map/lanes", int(log.pose_time_ns[0]), "'lane/a,b'", "comma")


# ------------------------------------------------------------------------------------------------ timestamps


@pytest.mark.parametrize("topic", ["/tf", "/markers/annotations", "/cam_front/image_rect_compressed",
                                   "/planning/driving_command", "/map/lanes"])
def test_header_timestamp_must_equal_log_time(tmp_path: Path, good, topic: str) -> None:
    log, src = good
    at = int(log.pose_time_ns[0 if topic == "/map/lanes" else 5])  # every one of these topics has a message there

    def shift(tp: str, t: int) -> int:  # that message 1 ns later; its header stamp stays
        return t + 1 if tp == topic and t == at else t

    path = rewrite(src, tmp_path / "stamp.mcap", retime=shift)
    err = _problems(path)
    assert_problem(err, path, topic, at + 1, "header timestamp", "differs from log_time")
    assert err.total == 1  # one message, one problem


def test_unset_header_timestamp_is_not_checked(tmp_path: Path, good) -> None:
    log, src = good
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    def unset(topic: str, t: int, data: bytes) -> bytes:
        if topic == "/tf":
            msg = FrameTransform.FromString(data)
            msg.ClearField("timestamp")
            return msg.SerializeToString()
        return data

    assert_logs_equal(log, read_log(rewrite(src, tmp_path / "unset.mcap", edit=unset)))


# ------------------------------------------------------------------------------------------------ integrity


def test_metadata_byte_damage_is_detected(tmp_path: Path, good) -> None:
    """The data-section CRC covers the metadata record (chunk CRCs do not): a changed letter in the map name is an
    error, never a log with another map name."""
    _, src = good
    raw = bytearray(src.read_bytes())
    at = raw.index(b"test-town")
    raw[at] ^= 0x01
    path = tmp_path / "meta.mcap"
    path.write_bytes(bytes(raw))
    err = _problems(path)
    assert len(err.problems) == 1 and "data section CRC mismatch" in str(err)


def test_writer_computes_both_crcs(good) -> None:
    _, src = good
    raw = src.read_bytes()
    footer = len(raw) - 8 - 29
    summary_start, summary_crc = struct.unpack_from("<Q", raw, footer + 9)[0], struct.unpack_from("<I", raw,
                                                                                                    footer + 25)[0]
    data_crc = struct.unpack_from("<I", raw, summary_start - 4)[0]
    assert raw[summary_start - 13] == 0x0F and summary_crc != 0 and data_crc == zlib.crc32(raw[:summary_start - 13])
