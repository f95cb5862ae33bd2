"""Tests of the Argoverse 2 importer: synthetic AV2 folders built here, plus the two real logs in ../shared/data/av2."""

from __future__ import annotations

import json
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.types import OBJECT_TYPES, STATIC_TYPES, AgentCol, DrivingCommand, LogSegment

pa = pytest.importorskip("pyarrow", reason="pyarrow (the optional 'av2' extra) is not installed")
import pyarrow.feather as feather  # noqa: E402

from pipeline.sources.av2 import (  # noqa: E402  (after the pyarrow skip)
    AV2_CATEGORY_MAP,
    AV2_EGO,
    Av2CategoryWarning,
    Av2ImportError,
    CommandRule,
    derive_driving_commands,
    import_av2_log,
    lane_centerline_xy,
    resample_polyline_xy,
    track_velocities_mps,
)

AV2_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "av2"
REAL_LOGS = ("adcf7d18-0510-35b0-a2fa-b4cea13a6d76", "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")

T0_NS = 315_966_000_000_000_000


# ---------------------------------------------------------------------------------------------------- helpers


def points_in_polygon(pts_xy: np.ndarray, ring_xy: np.ndarray) -> np.ndarray:
    """Even-odd ray casting: (N, 2) points, (M, 2) open ring -> (N,) bool."""
    a = ring_xy[None, :, :]
    b = np.roll(ring_xy, -1, axis=0)[None, :, :]
    p = pts_xy[:, None, :]
    straddle = (a[..., 1] > p[..., 1]) != (b[..., 1] > p[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[..., 0] + (p[..., 1] - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    hits = straddle & (p[..., 0] < x_cross)
    return (hits.sum(axis=1) % 2) == 1


def quat_z(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw -> (N, 4) quaternion w, x, y, z."""
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)


def pts(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in xy]


def write_synthetic_log(root: Path, *, ego_yaw: float = 0.3, n_sweeps: int = 21) -> dict[str, np.ndarray]:
    """A small AV2 folder: ego at 4 m/s along heading ``ego_yaw`` (poses at 50 Hz, sweeps at 10 Hz), a car at a
    known constant city velocity, a bollard, an unknown category, an EGO_VEHICLE row, a simple map."""
    root.mkdir(parents=True)
    (root / "map").mkdir()
    pose_ns = T0_NS + np.arange(5 * (n_sweeps - 1) + 1, dtype=np.int64) * 20_000_000
    t_s = (pose_ns - T0_NS) * 1e-9
    heading = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    ego_xy = np.array([100.0, 50.0]) + 4.0 * t_s[:, None] * heading
    q = quat_z(np.full(t_s.shape, ego_yaw))
    feather.write_feather(pa.table({
        "timestamp_ns": pose_ns, "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "tx_m": ego_xy[:, 0], "ty_m": ego_xy[:, 1], "tz_m": np.full(t_s.shape, 2.0),
    }), root / "city_SE3_egovehicle.feather")

    sweep_ns = pose_ns[::5]
    ts = (sweep_ns - T0_NS) * 1e-9
    ego_sweep = ego_xy[::5]
    car_v = np.array([-3.0, 1.5])
    car_city = np.array([120.0, 55.0]) + ts[:, None] * car_v
    car_yaw_city = 2.0
    bollard_city = np.array([110.0, 60.0])
    rows: dict[str, list] = {k: [] for k in ("timestamp_ns", "track_uuid", "category", "xy_city", "yaw_city")}

    def add(track: str, cat: str, xy: np.ndarray, yaw: float) -> None:
        for i, t in enumerate(sweep_ns):
            rows["timestamp_ns"].append(t)
            rows["track_uuid"].append(track)
            rows["category"].append(cat)
            rows["xy_city"].append(xy[i] if xy.ndim == 2 else xy)
            rows["yaw_city"].append(yaw)

    add("car-0000-full-uuid", "REGULAR_VEHICLE", car_city, car_yaw_city)
    add("bollard-1", "BOLLARD", bollard_city, 0.5)
    add("ufo-1", "FLYING_SAUCER", bollard_city + 3.0, 0.0)
    add("ego", "EGO_VEHICLE", ego_sweep, ego_yaw)
    xy_city = np.array(rows["xy_city"])
    t_idx = np.searchsorted(sweep_ns, np.array(rows["timestamp_ns"]))
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    d = xy_city - ego_sweep[t_idx]
    xy_ego = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    qb = quat_z(np.array(rows["yaw_city"]) - ego_yaw)
    n = len(rows["timestamp_ns"])
    feather.write_feather(pa.table({
        "timestamp_ns": np.array(rows["timestamp_ns"], np.int64),
        "track_uuid": rows["track_uuid"], "category": rows["category"],
        "length_m": np.full(n, 4.5), "width_m": np.full(n, 1.9), "height_m": np.full(n, 1.6),
        "qw": qb[:, 0], "qx": qb[:, 1], "qy": qb[:, 2], "qz": qb[:, 3],
        "tx_m": xy_ego[:, 0], "ty_m": xy_ego[:, 1], "tz_m": np.full(n, -1.0),
        "num_interior_pts": np.full(n, 10, np.int64),
    }), root / "annotations.feather")

    left = np.array([[0.0, 2.0], [50.0, 2.0], [100.0, 2.0]])
    right = np.array([[0.0, -2.0], [100.0, -2.0]])
    archive = {
        "drivable_areas": {"7": {"id": 7, "area_boundary": pts(np.array([[0, -10], [300, -10], [300, 200],
                                                                         [0, 200], [0, -10]]))}},
        "lane_segments": {
            "11": {"id": 11, "is_intersection": False, "lane_type": "VEHICLE",
                   "left_lane_boundary": pts(left), "right_lane_boundary": pts(right),
                   "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "SOLID_WHITE",
                   "successors": [12], "predecessors": [], "left_neighbor_id": None, "right_neighbor_id": 13},
            "12": {"id": 12, "is_intersection": True, "lane_type": "BIKE",
                   "left_lane_boundary": pts(left + [100, 0]), "right_lane_boundary": pts(right + [100, 0]),
                   "left_lane_mark_type": "NONE", "right_lane_mark_type": "NONE",
                   "successors": [], "predecessors": [11], "left_neighbor_id": None, "right_neighbor_id": None},
        },
        "pedestrian_crossings": {"5": {"id": 5, "edge1": pts(np.array([[10, -3], [10, 3]])),
                                       "edge2": pts(np.array([[13, -3], [13, 3]]))}},
    }
    (root / "map" / f"log_map_archive_{root.name}____PIT_city_1.json").write_text(json.dumps(archive))
    return {"sweep_ns": sweep_ns, "ego_xy": ego_sweep, "car_city": car_city, "car_v": car_v,
            "car_yaw": np.full(len(sweep_ns), car_yaw_city), "bollard": bollard_city}


@pytest.fixture()
def synth_log(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    d = tmp_path / "synthlog-0001"
    return d, write_synthetic_log(d)


def import_quiet(d: Path, **kw) -> LogSegment:
    with pytest.warns(Av2CategoryWarning):
        return import_av2_log(d, render_camera=False, **kw)


def rewrite_table(path: Path, fn) -> None:
    feather.write_feather(fn(feather.read_table(path)), path)


# ---------------------------------------------------------------------------------------------------- pure functions


def test_category_map_covers_av2_categories_and_targets_object_types():
    av2_categories = {
        "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS", "CONSTRUCTION_BARREL",
        "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_CROSSING_SIGN",
        "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER", "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE",
        "SCHOOL_BUS", "SIGN", "STOP_SIGN", "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB",
        "VEHICULAR_TRAILER", "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER",
    }
    assert set(AV2_CATEGORY_MAP) == av2_categories
    assert set(AV2_CATEGORY_MAP.values()) <= set(OBJECT_TYPES)
    for static in ("BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "SIGN", "STOP_SIGN"):
        assert AV2_CATEGORY_MAP[static] in STATIC_TYPES
    for moving in ("REGULAR_VEHICLE", "PEDESTRIAN", "BICYCLIST", "BUS"):
        assert AV2_CATEGORY_MAP[moving] not in STATIC_TYPES


def test_track_velocities_central_one_sided_and_single():
    code = np.array([0, 0, 0, 1, 2, 2])
    t = np.array([0, 100, 300, 0, 0, 200], np.int64) * 1_000_000
    xy = np.array([[0.0, 0], [1, 0], [5, 0], [9, 9], [0, 0], [0, 2]])
    v = track_velocities_mps(code, t, xy)
    np.testing.assert_allclose(v[:, 0], [10.0, 5 / 0.3, 20.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(v[:, 1], [0, 0, 0, 0, 10.0, 10.0])


def test_resample_and_centerline():
    line = np.array([[0.0, 0], [1, 0], [3, 0]])
    np.testing.assert_allclose(resample_polyline_xy(line, 4), [[0, 0], [1, 0], [2, 0], [3, 0]])
    c = lane_centerline_xy(np.array([[0.0, 2], [5, 2], [10, 2]]), np.array([[0.0, -2], [10, -2]]))
    np.testing.assert_allclose(c, [[0, 0], [5, 0], [10, 0]])


def test_derive_driving_commands_turns_and_straight():
    t_ns = np.arange(100, dtype=np.int64) * 100_000_000
    s = np.arange(100) * 0.8  # 8 m/s
    straight = derive_driving_commands(t_ns, np.stack([s, 0 * s], 1), np.zeros(100))
    assert np.all(straight == DrivingCommand.STRAIGHT)
    # 90 degree arc of radius 15 m starting at index 50, travelled at 8 m/s.
    yaw = np.clip((s - s[50]) / 15.0, 0.0, np.pi / 2)
    left = derive_driving_commands(t_ns, np.stack([s, 0 * s], 1), yaw)  # positions don't matter beyond arc length
    assert left[45] == DrivingCommand.LEFT and left[0] == DrivingCommand.STRAIGHT
    assert left[-1] == DrivingCommand.STRAIGHT
    right = derive_driving_commands(t_ns, np.stack([s, 0 * s], 1), -yaw)
    np.testing.assert_array_equal(right == DrivingCommand.RIGHT, left == DrivingCommand.LEFT)
    # A stricter threshold turns fewer poses into LEFT.
    strict = derive_driving_commands(t_ns, np.stack([s, 0 * s], 1), yaw, CommandRule(turn_deg=80.0))
    assert (strict == DrivingCommand.LEFT).sum() < (left == DrivingCommand.LEFT).sum()


# ---------------------------------------------------------------------------------------------------- synthetic logs


def test_synthetic_import_exact_geometry(synth_log):
    d, truth = synth_log
    with pytest.warns(Av2CategoryWarning, match=r"FLYING_SAUCER"):
        log = import_av2_log(d, render_camera=False)
    np.testing.assert_array_equal(log.pose_time_ns, truth["sweep_ns"])  # pose table is 50 Hz, sweeps 10 Hz
    np.testing.assert_allclose(log.ego_xyz_m[:, :2], truth["ego_xy"], atol=1e-9)
    np.testing.assert_allclose(log.ego_xyz_m[:, 2], 2.0)
    np.testing.assert_allclose(log.ego_yaw_rad, 0.3)
    assert log.dataset == "av2" and log.base_link_origin == "rear_axle" and log.ego == AV2_EGO
    assert log.map_name == "PIT_city_1" and log.log_id == "synthlog-0001"
    assert "CC BY-NC-SA 4.0" in log.license and "Argo AI" in log.license and "\u00a9 2022 Argo AI, LLC" in log.source
    np.testing.assert_array_equal(log.command_time_ns, log.pose_time_ns)
    assert np.all(log.command == DrivingCommand.STRAIGHT)

    a = log.agents
    np.testing.assert_array_equal(a.time_ns, truth["sweep_ns"])
    assert "ego" not in set(a.track_id.tolist())  # EGO_VEHICLE rows dropped
    for f in range(a.num_frames):
        ids, cats, st = a.frame(f)
        assert list(ids) == ["bollard-1", "car-0000-full-uuid", "ufo-1"]
        assert list(cats) == ["barrier", "vehicle", "generic_object"]
        np.testing.assert_allclose(st[1, [AgentCol.CX, AgentCol.CY]], truth["car_city"][f], atol=1e-9)
        np.testing.assert_allclose(st[1, AgentCol.YAW], 2.0, atol=1e-12)
        np.testing.assert_allclose(st[1, AgentCol.CZ], 1.0, atol=1e-12)  # 2.0 (ego z) - 1.0
        np.testing.assert_allclose(st[1, [AgentCol.VX, AgentCol.VY]], truth["car_v"], atol=1e-6)
        np.testing.assert_allclose(st[0, [AgentCol.CX, AgentCol.CY]], truth["bollard"], atol=1e-9)
        np.testing.assert_array_equal(st[[0, 2]][:, [AgentCol.VX, AgentCol.VY]], 0.0)  # static types
        np.testing.assert_allclose(st[:, AgentCol.LENGTH : AgentCol.HEIGHT + 1], [[4.5, 1.9, 1.6]] * 3)

    m = log.map
    assert [p.poly_id for p in m.drivable] == ["7"] and m.drivable[0].xy.shape == (4, 2)  # closing vertex dropped
    assert m.drivable[0].layer == "ROADBLOCK"
    lane11, lane12 = m.lanes
    assert lane11.lane_id == "11" and lane11.successors == ("12",) and lane11.right_neighbor == "13"
    assert lane11.left_neighbor == "" and lane11.left_mark == "DASHED_WHITE" and lane11.right_mark == "SOLID_WHITE"
    assert not lane11.is_intersection and lane12.is_intersection and lane12.lane_type == "BIKE"
    assert lane12.predecessors == ("11",)
    np.testing.assert_allclose(lane11.center_xy, [[0, 0], [50, 0], [100, 0]])
    (cw,) = m.crosswalks
    assert cw.layer == "CROSSWALK"
    np.testing.assert_allclose(cw.xy, [[10, -3], [10, 3], [13, 3], [13, -3]])


def test_missing_pyarrow_gives_install_hint(synth_log, monkeypatch):
    d, _ = synth_log
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.feather", None)
    with pytest.raises(Av2ImportError, match=r"pip install -e '\.\[av2\]' in the checkout"):
        import_av2_log(d, render_camera=False)


@pytest.mark.parametrize("case, pattern", [
    ("no_annotations", r"annotations\.feather: missing table"),
    ("no_poses", r"city_SE3_egovehicle\.feather: missing table"),
    ("no_column", r"annotations\.feather: missing column\(s\) \['qz'\]"),
    ("nan", r"annotations\.feather: column 'tx_m' has 1 NaN/inf value\(s\), first at row 3, timestamp_ns"),
    ("pose_nan", r"city_SE3_egovehicle\.feather: column 'qw' has 1 NaN"),
    ("missing_pose", r"city_SE3_egovehicle\.feather: no ego pose at annotation timestamp_ns 31596600040"),
    ("bad_size", r"annotations\.feather: non-positive box size .* track_uuid car-0000-full-uuid"),
    ("dup_track", r"annotations\.feather: track_uuid .* appears twice at timestamp_ns"),
    ("corrupt", r"annotations\.feather: cannot read Feather table"),
    ("no_map", r"map: expected exactly one log_map_archive_\*\.json"),
    ("bad_map", r"lane_segments\[11\]\.left_lane_boundary: polyline has 1 < 2 points"),
    ("map_key", r"missing dict 'pedestrian_crossings'"),
    ("partial_z", r"lane_segments\[11\]\.left_lane_boundary: 2 of 3 points have a z \(all or none\)"),
    ("nan_z", r"drivable_areas\[7\]\.area_boundary: NaN/inf z at point 1"),
])
def test_validation_errors_name_file_and_field(synth_log, case, pattern):
    d, truth = synth_log
    ann, poses = d / "annotations.feather", d / "city_SE3_egovehicle.feather"
    map_file = next((d / "map").glob("log_map_archive_*.json"))

    def set_col(table, name, fn):
        i = table.column_names.index(name)
        return table.set_column(i, name, pa.array(fn(table.column(name).to_numpy().copy())))

    def nan_at(i):
        def f(a):
            a[i] = np.nan
            return a
        return f

    if case == "no_annotations":
        ann.unlink()
    elif case == "no_poses":
        poses.unlink()
    elif case == "no_column":
        rewrite_table(ann, lambda t: t.drop_columns(["qz"]))
    elif case == "nan":
        rewrite_table(ann, lambda t: set_col(t, "tx_m", nan_at(3)))
    elif case == "pose_nan":
        rewrite_table(poses, lambda t: set_col(t, "qw", nan_at(7)))
    elif case == "missing_pose":
        target = int(truth["sweep_ns"][4])
        rewrite_table(poses, lambda t: t.filter(pa.array(t.column("timestamp_ns").to_numpy() != target)))
    elif case == "bad_size":
        rewrite_table(ann, lambda t: set_col(t, "width_m", lambda a: np.where(np.arange(len(a)) == 2, 0.0, a)))
    elif case == "dup_track":
        rewrite_table(ann, lambda t: pa.concat_tables([t, t.slice(0, 1)]))
    elif case == "corrupt":
        ann.write_bytes(ann.read_bytes()[:200])
    elif case == "no_map":
        map_file.unlink()
    elif case == "bad_map":
        m = json.loads(map_file.read_text())
        m["lane_segments"]["11"]["left_lane_boundary"] = m["lane_segments"]["11"]["left_lane_boundary"][:1]
        map_file.write_text(json.dumps(m))
    elif case == "map_key":
        m = json.loads(map_file.read_text())
        del m["pedestrian_crossings"]
        map_file.write_text(json.dumps(m))
    elif case == "partial_z":
        m = json.loads(map_file.read_text())
        del m["lane_segments"]["11"]["left_lane_boundary"][1]["z"]
        map_file.write_text(json.dumps(m))
    elif case == "nan_z":
        m = json.loads(map_file.read_text())
        m["drivable_areas"]["7"]["area_boundary"][1]["z"] = float("nan")
        map_file.write_text(json.dumps(m))  # Python's json writes NaN, and reads it back
    with pytest.raises(Av2ImportError, match=pattern), warnings.catch_warnings():
        warnings.simplefilter("ignore", Av2CategoryWarning)
        import_av2_log(d, render_camera=False)


def test_front_camera_images_are_used(synth_log):
    cv2 = pytest.importorskip("cv2")
    d, truth = synth_log
    cam_dir = d / "sensors" / "cameras" / "ring_front_center"
    cam_dir.mkdir(parents=True)
    # 20 Hz images offset by 10 ms from the sweeps, plus one far outside the log.
    img_ns = np.concatenate([truth["sweep_ns"][0] + 10_000_000 + np.arange(39) * 50_000_000,
                             [truth["sweep_ns"][-1] + 5_000_000_000]])
    for i, t in enumerate(img_ns):
        img = np.full((64, 48, 3), i % 255, np.uint8)
        cv2.imwrite(str(cam_dir / f"{int(t)}.jpg"), img)
    log = import_quiet(d)
    assert log.camera is not None and (log.camera.width, log.camera.height) == (48, 64)
    # default calibration scaled from 1550 x 2048
    np.testing.assert_allclose(log.camera.K[0, 0], 1776.04 * 48 / 1550)
    assert len(log.image_jpeg) == len(log.image_time_ns) == len(truth["sweep_ns"]) - 1  # last sweep: no image
    np.testing.assert_array_equal(log.image_time_ns, truth["sweep_ns"][:-1] + 10_000_000)
    dec = cv2.imdecode(np.frombuffer(log.image_jpeg[3], np.uint8), cv2.IMREAD_COLOR)
    assert abs(int(dec.mean()) - 6) <= 2  # the image at sweep 3 is image index 6


def _write_front_calibration(d: Path, width: int, height: int, k: tuple[float, float, float]) -> None:
    """``calibration/`` as AV2 publishes it for ring_front_center (intrinsics + ego-from-sensor pose)."""
    cal = d / "calibration"
    cal.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table({
        "sensor_name": ["ring_front_center"], "fx_px": [1776.04], "fy_px": [1776.04], "cx_px": [778.0],
        "cy_px": [1013.5], "k1": [k[0]], "k2": [k[1]], "k3": [k[2]], "width_px": [width], "height_px": [height]}),
        cal / "intrinsics.feather")
    feather.write_feather(pa.table({
        "sensor_name": ["ring_front_center"], "qw": [0.5], "qx": [-0.5], "qy": [0.5], "qz": [-0.5],
        "tx_m": [1.635], "ty_m": [0.003], "tz_m": [1.398]}), cal / "egovehicle_SE3_sensor.feather")


def test_rectified_av2_images_pass_through_unchanged(synth_log):
    """AV2 images are already rectified: with AV2 intrinsics and non-zero k1..k3 the JPEG bytes are kept as they
    are (a second cv2.undistort bent straight lines by ~11 px); undistortion stays an explicit choice."""
    cv2 = pytest.importorskip("cv2")
    d, truth = synth_log
    w, h = 1550, 2048  # ring_front_center, portrait
    _write_front_calibration(d, w, h, (-0.265, -0.045, 0.012))  # AV2-magnitude radial distortion
    cam_dir = d / "sensors" / "cameras" / "ring_front_center"
    cam_dir.mkdir(parents=True)
    grid = np.full((h, w, 3), 255, np.uint8)
    grid[::64] = 0
    grid[:, ::64] = 0
    files = []
    for t in truth["sweep_ns"][:2]:
        p = cam_dir / f"{int(t)}.jpg"
        cv2.imwrite(str(p), grid)
        files.append(p)
    log = import_quiet(d)
    assert log.camera is not None and (log.camera.width, log.camera.height) == (w, h)
    np.testing.assert_allclose(log.camera.K[0, 0], 1776.04)
    assert log.image_jpeg == tuple(p.read_bytes() for p in files)  # byte for byte: no second undistortion
    # the explicit per-source choice still undistorts (and visibly changes the grid)
    raw = import_quiet(d, undistort_images=True)
    a = cv2.imdecode(np.frombuffer(log.image_jpeg[0], np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    b = cv2.imdecode(np.frombuffer(raw.image_jpeg[0], np.uint8), cv2.IMREAD_GRAYSCALE).astype(int)
    assert np.mean(np.abs(a - b) > 64) > 0.05


def test_sweep_without_annotations_keeps_10hz_poses(synth_log):
    d, truth = synth_log
    gone = int(truth["sweep_ns"][7])
    rewrite_table(d / "annotations.feather",
                  lambda t: t.filter(pa.array(t.column("timestamp_ns").to_numpy() != gone)))
    log = import_quiet(d)
    np.testing.assert_array_equal(log.pose_time_ns, truth["sweep_ns"])  # the gap is filled from the pose table
    assert log.agents.num_frames == len(truth["sweep_ns"]) - 1 and gone not in log.agents.time_ns


def test_unknown_category_warning_counts_rows(synth_log):
    d, truth = synth_log
    with pytest.warns(Av2CategoryWarning, match=rf"{len(truth['sweep_ns'])} annotation row\(s\)"):
        import_av2_log(d, render_camera=False)


# ---------------------------------------------------------------------------------------------------- real AV2 logs


def _real_log_dir(log_id: str) -> Path:
    d = AV2_DIR / log_id
    if not d.is_dir():
        pytest.skip(f"Argoverse 2 sample log not found at {d} (needs ../shared/data/av2 next to the repo)")
    return d


_CACHE: dict[str, LogSegment] = {}


def real_log(log_id: str) -> LogSegment:
    d = _real_log_dir(log_id)
    if log_id not in _CACHE:
        _CACHE[log_id] = import_av2_log(d, render_camera=False)
    return _CACHE[log_id]


EXPECTED = {  # measured on the provided logs; data_formats.md §3.2
    "adcf7d18-0510-35b0-a2fa-b4cea13a6d76": dict(tracks=146, rows=12078, drivable=8, lanes=199, crossings=11,
                                                 map_name="PIT_city_57819"),
    "7fab2350-7eaf-3b7e-a39d-6937a4c1bede": dict(tracks=114, rows=11364, drivable=13, lanes=183, crossings=11,
                                                 map_name="PIT_city_47896"),
}


@pytest.mark.parametrize("log_id", REAL_LOGS)
def test_real_log_counts(log_id):
    log = real_log(log_id)
    exp = EXPECTED[log_id]
    assert len(log.pose_time_ns) == 156 and abs(log.duration_s - 15.5) < 0.01
    dt_ms = np.diff(log.pose_time_ns) * 1e-6
    assert np.all((dt_ms > 90) & (dt_ms < 110))  # ~10 Hz sweeps, not the ~170 Hz pose table
    np.testing.assert_array_equal(log.agents.time_ns, log.pose_time_ns)
    assert len(np.unique(log.agents.track_id)) == exp["tracks"] and log.agents.state.shape == (exp["rows"], 9)
    assert set(log.agents.category.tolist()) <= set(OBJECT_TYPES)
    assert {"vehicle", "pedestrian", "barrier"} <= set(log.agents.category.tolist())
    assert len(log.map.drivable) == exp["drivable"] and len(log.map.lanes) == exp["lanes"]
    assert len(log.map.crosswalks) == exp["crossings"] and log.map_name == exp["map_name"]
    assert np.all(np.isfinite(log.agents.state))
    assert np.all(log.agents.state[:, AgentCol.LENGTH : AgentCol.HEIGHT + 1] > 0)
    assert log.camera is None and len(log.image_jpeg) == 0


def test_real_log_categories_mapped_from_source():
    log = real_log(REAL_LOGS[1])
    table = feather.read_table(AV2_DIR / REAL_LOGS[1] / "annotations.feather")
    src = dict(zip(table.column("track_uuid").to_pylist(), table.column("category").to_pylist()))
    mapped = dict(zip(log.agents.track_id.tolist(), log.agents.category.tolist()))
    assert mapped == {k: AV2_CATEGORY_MAP[v] for k, v in src.items()}
    assert "MOTORCYCLE" in src.values() and "STROLLER" in src.values()


@pytest.mark.parametrize("log_id", REAL_LOGS)
def test_real_log_ego_inside_drivable_area(log_id):
    log = real_log(log_id)
    rear_xy = log.ego_xyz_m[:, :2]
    fwd = np.stack([np.cos(log.ego_yaw_rad), np.sin(log.ego_yaw_rad)], axis=1)
    center_xy = rear_xy + log.ego.rear_axle_to_center_m * fwd
    for name, p in (("rear axle", rear_xy), ("box centre", center_xy)):
        inside = np.zeros(len(p), bool)
        for poly in log.map.drivable:
            inside |= points_in_polygon(p, poly.xy)
        assert inside.all(), f"{log_id}: {np.count_nonzero(~inside)} {name} poses outside the drivable area"
    # The test can fail: a pose moved 200 m sideways is outside.
    off = rear_xy[:1] + np.array([[0.0, 500.0]])
    assert not any(points_in_polygon(off, poly.xy)[0] for poly in log.map.drivable)


@pytest.mark.parametrize("log_id", REAL_LOGS)
def test_real_log_agent_velocities_plausible(log_id):
    a = real_log(log_id).agents
    speed = np.hypot(a.state[:, AgentCol.VX], a.state[:, AgentCol.VY])
    assert speed.max() < 40.0
    static = np.isin(a.category, STATIC_TYPES)
    assert np.all(speed[static] == 0.0)
    assert np.median(speed[a.category == "pedestrian"]) < 2.5
    checked = 0
    for tid in np.unique(a.track_id[a.category == "vehicle"]):
        rows = np.flatnonzero(a.track_id == tid)
        if len(rows) < 50:
            continue
        t_ns = np.repeat(a.time_ns, np.diff(a.frame_start))[rows]
        xy = a.state[rows][:, [AgentCol.CX, AgentCol.CY]]
        # path length on a 1 s grid (filters box jitter), over the same span
        every = xy[::10]
        span_s = (t_ns[::10][-1] - t_ns[0]) * 1e-9
        mean_speed = np.linalg.norm(np.diff(every, axis=0), axis=1).sum() / span_s
        if mean_speed < 3.0:
            continue
        checked += 1
        measured = speed[rows][: (len(every) - 1) * 10 + 1].mean()
        assert abs(measured - mean_speed) < 0.15 * mean_speed + 0.3, (tid, measured, mean_speed)
    assert checked >= 2


@pytest.mark.parametrize("log_id", REAL_LOGS)
def test_real_log_lane_centerlines_between_boundaries(log_id):
    lanes = real_log(log_id).map.lanes
    inside = total = 0
    for lane in lanes:
        c = lane.center_xy[1:-1] if len(lane.center_xy) > 2 else 0.5 * (lane.center_xy[:1] + lane.center_xy[1:])
        inside += int(points_in_polygon(c, lane.polygon_xy()).sum())
        total += len(c)
        width = np.linalg.norm(lane.left_xy[0] - lane.right_xy[0])
        assert 0.5 < width < 15.0, lane.lane_id
    assert inside / total > 0.99
    assert sum(lane.is_intersection for lane in lanes) > 0
    assert {lane.lane_type for lane in lanes} <= {"VEHICLE", "BIKE", "BUS"}


def test_real_log_derived_commands():
    straight = real_log(REAL_LOGS[0])  # straight drive with a stop
    turn = real_log(REAL_LOGS[1])  # +62.6 degree (left) turn
    for log in (straight, turn):
        assert log.command.dtype == np.int8 and len(log.command) == len(log.pose_time_ns)
        assert set(np.unique(log.command).tolist()) <= {int(c) for c in DrivingCommand}
    assert np.all(straight.command == DrivingCommand.STRAIGHT)
    assert (turn.command == DrivingCommand.LEFT).sum() >= 30 and not np.any(turn.command == DrivingCommand.RIGHT)


def test_real_log_import_is_deterministic():
    d = _real_log_dir(REAL_LOGS[0])
    a, b = import_av2_log(d, render_camera=False), real_log(REAL_LOGS[0])
    np.testing.assert_array_equal(a.agents.state, b.agents.state)
    np.testing.assert_array_equal(a.agents.track_id, b.agents.track_id)
    assert a.source == b.source


def test_real_log_missing_sweep_pose_named(tmp_path):
    src = _real_log_dir(REAL_LOGS[0])
    d = tmp_path / REAL_LOGS[0]
    shutil.copytree(src, d)
    ann_t = feather.read_table(d / "annotations.feather").column("timestamp_ns").to_numpy()
    victim = int(np.unique(ann_t)[10])
    rewrite_table(d / "city_SE3_egovehicle.feather",
                  lambda t: t.filter(pa.array(t.column("timestamp_ns").to_numpy() != victim)))
    with pytest.raises(Av2ImportError, match=rf"no ego pose at annotation timestamp_ns {victim}"):
        import_av2_log(d, render_camera=False)


# ---------------------------------------------------------------------------------------------------- integration


def test_real_log_rendered_camera():
    d = _real_log_dir(REAL_LOGS[1])
    log = import_av2_log(d, render_camera=True)
    assert log.camera is not None and len(log.image_jpeg) == len(log.image_time_ns) > 0
    assert "rendered" in log.source
    import cv2

    img = cv2.imdecode(np.frombuffer(log.image_jpeg[0], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (log.camera.height, log.camera.width) and img.std() > 1.0


def test_real_log_mcap_round_trip(tmp_path):
    from pipeline.log import read_log, write_log

    log = real_log(REAL_LOGS[1])
    path = tmp_path / "av2.mcap"
    write_log(log, path)
    back = read_log(path)
    assert log.command_source == back.command_source == "derived"
    assert back.log_id == log.log_id and back.dataset == "av2" and back.base_link_origin == "rear_axle"
    assert back.license == log.license
    np.testing.assert_array_equal(back.pose_time_ns, log.pose_time_ns)
    np.testing.assert_allclose(back.ego_xyz_m, log.ego_xyz_m, atol=1e-6)
    np.testing.assert_allclose(back.ego_yaw_rad, log.ego_yaw_rad, atol=1e-6)
    np.testing.assert_array_equal(back.agents.time_ns, log.agents.time_ns)
    np.testing.assert_array_equal(back.agents.frame_start, log.agents.frame_start)
    order_a = np.lexsort((log.agents.track_id, np.repeat(log.agents.time_ns, np.diff(log.agents.frame_start))))
    order_b = np.lexsort((back.agents.track_id, np.repeat(back.agents.time_ns, np.diff(back.agents.frame_start))))
    np.testing.assert_array_equal(back.agents.track_id[order_b], log.agents.track_id[order_a])
    np.testing.assert_array_equal(back.agents.category[order_b], log.agents.category[order_a])
    np.testing.assert_allclose(back.agents.state[order_b], log.agents.state[order_a], atol=1e-5)
    np.testing.assert_array_equal(back.command, log.command)
    assert len(back.map.lanes) == len(log.map.lanes) and len(back.map.drivable) == len(log.map.drivable)
    assert len(back.map.crosswalks) == len(log.map.crosswalks)
    lanes_a = {ln.lane_id: ln for ln in log.map.lanes}
    for ln in back.map.lanes:
        ref = lanes_a[ln.lane_id]
        np.testing.assert_allclose(ln.center_xy, ref.center_xy, atol=1e-5)
        assert ln.successors == ref.successors and ln.is_intersection == ref.is_intersection
    for f in ("length_m", "width_m", "height_m", "rear_axle_to_center_m", "wheel_base_m"):
        assert getattr(back.ego, f) == pytest.approx(getattr(log.ego, f)), f
    assert back.time_epoch == "av2" and back.map_name == log.map_name and "Argo AI" in back.source
    cw = {p.poly_id: p.xy for p in log.map.crosswalks}
    for p in back.map.crosswalks:
        np.testing.assert_allclose(p.xy, cw[p.poly_id], atol=1e-5)
    # map heights survive the log: equal to the source JSON's z (docs/av2.md)
    src = json.loads(next((_real_log_dir(REAL_LOGS[1]) / "map").glob("log_map_archive_*.json")).read_text())
    for ln in back.map.lanes:
        rec = src["lane_segments"][ln.lane_id]
        np.testing.assert_array_equal(ln.left_z_m, [q["z"] for q in rec["left_lane_boundary"]])
        np.testing.assert_array_equal(ln.right_z_m, [q["z"] for q in rec["right_lane_boundary"]])
        np.testing.assert_array_equal(ln.center_z_m, lanes_a[ln.lane_id].center_z_m)
    cw_z = {p.poly_id: p.z_m for p in log.map.crosswalks}
    da_z = {p.poly_id: p.z_m for p in log.map.drivable}
    assert all(np.array_equal(p.z_m, cw_z[p.poly_id]) and len(p.z_m) == len(p.xy) for p in back.map.crosswalks)
    assert all(np.array_equal(p.z_m, da_z[p.poly_id]) and len(p.z_m) == len(p.xy) for p in back.map.drivable)
