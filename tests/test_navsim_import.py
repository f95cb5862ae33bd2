"""Importing the NAVSIM fixture: the LogSegment against NAVSIM's own numbers (results/*.npz, manifest.json), the MCAP
round trip, the import-navsim stage (scene list, resume, convert), and the one-line errors."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data

pytest.importorskip("pyproj", reason="pyproj (a dependency of import-navsim) is not installed")

from pipeline.sources.navsim.nuplan_map import NuPlanMapError  # noqa: E402
from pipeline.sources.navsim.openscene import (  # noqa: E402
    NavsimImportError,
    SceneFilter,
    import_openscene_log,
    read_openscene_frames,
    read_scene_filter,
)
from pipeline.sources.navsim.pickles import PickleLoadError, load_pickle  # noqa: E402
from pipeline.types import AgentCol, DrivingCommand  # noqa: E402

LOG = "2021.01.11.14.03.27_veh-41_01017_01240"


@pytest.fixture(scope="module")
def fx() -> Path:
    return shared_data("navsim_fixture")


@pytest.fixture(scope="module")
def manifest(fx: Path) -> dict:
    return json.loads((fx / "manifest.json").read_text())


@pytest.fixture(scope="module")
def filt(fx: Path) -> SceneFilter:
    return read_scene_filter(fx / "config" / "common" / "train_test_split" / "scene_filter" / "navfix1.yaml")


@pytest.fixture(scope="module")
def imported(fx: Path, filt: SceneFilter):
    return import_openscene_log(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl", maps_root=fx / "maps",
                                sensor_blobs=fx / "sensor_blobs" / "navfix1", scene_filter=filt)


def _corners(state: np.ndarray) -> np.ndarray:
    c, s = np.cos(state[AgentCol.YAW]), np.sin(state[AgentCol.YAW])
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [state[AgentCol.LENGTH] / 2, state[AgentCol.WIDTH] / 2]
    return state[[AgentCol.CX, AgentCol.CY]] + half @ np.array([[c, s], [-s, c]])


def test_scene_filter_and_scenes(filt: SceneFilter, imported, manifest: dict) -> None:
    assert (filt.num_history_frames, filt.num_future_frames, filt.frame_interval, filt.has_route) == (4, 10, 1, True)
    assert filt.log_names == (LOG,) and filt.tokens == tuple(manifest["tokens"])
    assert [s.token for s in imported.scenes] == manifest["tokens"]
    assert [s.frame_idx for s in imported.scenes] == manifest["token_frames"]
    for s in imported.scenes:
        assert s.t0_ns == int(imported.log.pose_time_ns[s.frame_idx])
        assert (s.first_frame, s.last_frame) == (s.frame_idx - 3, s.frame_idx + 10)


def test_ego_state_equals_navsims_metric_cache(fx: Path, imported) -> None:
    log = imported.log
    assert log.dataset == "navsim" and log.log_id == LOG and log.map_name == "us-nv-las-vegas-strip"
    assert log.base_link_origin == "rear_axle" and log.ego.rear_axle_to_center_m == 1.461
    for s in imported.scenes:
        z = np.load(fx / "results" / f"{s.token}.npz", allow_pickle=False)
        i = s.frame_idx
        assert int(z["ego_time_us"]) * 1000 == log.pose_time_ns[i]
        assert np.abs(log.ego_xyz_m[i, :2] - z["ego_state_rear_axle"][:2]).max() < 1e-6
        assert abs(log.ego_yaw_rad[i] - z["ego_state_rear_axle"][2]) < 1e-9


def test_agent_boxes_equal_navsims_observation(fx: Path, imported) -> None:
    log = imported.log
    checked = 0
    for s in imported.scenes:
        z = np.load(fx / "results" / f"{s.token}.npz", allow_pickle=False)
        for step in (0, 5, 10):  # the 10 Hz observation at the keyframes t0, t0 + 0.5 s, t0 + 1 s
            ids, _, st = log.agents.frame(s.frame_idx + step // 5)
            rows = {t: k for k, t in enumerate(ids)}
            sel = z["obs_time_idx"] == step
            for tok, box in zip(z["obs_tokens"][sel], z["obs_box_xy"][sel]):
                if tok not in rows:
                    continue  # NAVSIM copies a track seen at one keyframe into every frame (labels session)
                mine = _corners(st[rows[tok]])
                d = np.linalg.norm(box[:4, None, :] - mine[None], axis=-1).min(axis=1)
                assert d.max() < 1e-6, (s.token, step, tok, d)
                checked += 1
    assert checked > 100


def test_categories_velocities_and_commands(fx: Path, imported) -> None:
    log = imported.log
    frames = read_openscene_frames(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl")
    assert set(log.agents.category) == {"vehicle", "traffic_cone", "barrier", "pedestrian"}
    f = frames[5]
    ids, cats, st = log.agents.frame(5)
    yaw = log.ego_yaw_rad[5]
    for tok, v in zip(f["anns"]["track_tokens"], f["anns"]["gt_velocity_3d"]):
        k = list(ids).index(tok)
        speed = np.hypot(*st[k, [AgentCol.VX, AgentCol.VY]])
        assert abs(speed - np.hypot(v[0], v[1])) < 1e-9
        if speed > 1:  # map-frame velocity = ego-frame velocity rotated by the ego yaw
            ang = np.arctan2(st[k, AgentCol.VY], st[k, AgentCol.VX]) - np.arctan2(v[1], v[0])
            assert abs(np.angle(np.exp(1j * (ang - yaw)))) < 1e-9
    expect = [int(np.argmax(fr["driving_command"])) for fr in frames]
    assert log.command.tolist() == expect and DrivingCommand.LEFT in expect and log.command_source == "route"


def test_front_camera(fx: Path, imported) -> None:
    log = imported.log
    frames = read_openscene_frames(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl")
    assert len(log.image_jpeg) == 40 and (log.camera.width, log.camera.height) == (64, 32)
    cam = frames[0]["cams"]["CAM_F0"]
    assert log.image_jpeg[0] == (fx / "sensor_blobs" / "navfix1" / cam["data_path"]).read_bytes()  # raw bytes kept
    np.testing.assert_array_equal(log.camera.K, cam["cam_intrinsic"])
    expect_t = frames[0]["lidar2ego_translation"] + cam["sensor2lidar_translation"]  # identity lidar2ego rotation
    np.testing.assert_allclose(log.camera.ego_from_cam[:3, 3], expect_t, atol=1e-12)
    np.testing.assert_allclose(log.camera.ego_from_cam[:3, :3], cam["sensor2lidar_rotation"], atol=1e-12)
    assert log.image_time_ns[5] == cam_time(frames[5])


def cam_time(f: dict) -> int:
    return int(f["cams"]["CAM_F0"]["timestamp"]) * 1000


def test_map_window_and_mcap_round_trip(imported, tmp_path: Path) -> None:
    from pipeline.log import read_log, write_log

    log = imported.log
    layers = {p.layer for p in log.map.drivable}
    assert layers == {"ROADBLOCK", "INTERSECTION", "CARPARK_AREA"}
    assert sum(ln.is_intersection for ln in log.map.lanes) == 32 and len(log.map.crosswalks) == 4
    write_log(log, tmp_path / "a.mcap")
    back = read_log(tmp_path / "a.mcap")
    np.testing.assert_array_equal(back.pose_time_ns, log.pose_time_ns)
    np.testing.assert_array_equal(back.ego_xyz_m, log.ego_xyz_m)
    assert np.abs(back.ego_yaw_rad - log.ego_yaw_rad).max() < 1e-14
    np.testing.assert_array_equal(back.agents.track_id, log.agents.track_id)
    np.testing.assert_array_equal(back.agents.state[:, :3], log.agents.state[:, :3])
    assert back.image_jpeg == log.image_jpeg and back.command.tolist() == log.command.tolist()
    assert {p.poly_id for p in back.map.drivable} == {p.poly_id for p in log.map.drivable}
    assert {ln.lane_id: ln.successors for ln in back.map.lanes} == {ln.lane_id: ln.successors for ln in log.map.lanes}


def _log_copy(fx: Path, tmp_path: Path, change=None) -> Path:
    d = tmp_path / "logs"
    d.mkdir(parents=True, exist_ok=True)
    frames = load_pickle(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl")
    if change:
        change(frames)
    p = d / f"{LOG}.pkl"
    p.write_bytes(pickle.dumps(frames, protocol=4))
    return p


def test_library_errors(fx: Path, tmp_path: Path) -> None:
    src = fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl"
    with pytest.raises(NavsimImportError, match=r"token\(s\) \['0000000000000000'\] not in this log"):
        import_openscene_log(src, maps_root=fx / "maps", tokens=["b3ecdd54fa1393d8", "0000000000000000"])

    def elsewhere(frames: list) -> None:
        for f in frames:
            f["map_location"] = "us-ca-nowhere"

    with pytest.raises(NuPlanMapError, match="unknown map location 'us-ca-nowhere'") as e:
        import_openscene_log(_log_copy(fx, tmp_path / "a", elsewhere), maps_root=fx / "maps")
    assert "\n" not in str(e.value)
    short = tmp_path / "short.pkl"
    short.write_bytes(src.read_bytes()[:-100])
    with pytest.raises(PickleLoadError, match=r"short\.pkl: truncated pickle"):
        import_openscene_log(short, maps_root=fx / "maps")

    def no_blob(frames: list) -> None:
        frames[3]["cams"]["CAM_F0"]["data_path"] = f"{LOG}/CAM_F0/missing.jpg"

    with pytest.raises(NavsimImportError, match=r"missing\.jpg: CAM_F0 image of frame 3"):
        import_openscene_log(_log_copy(fx, tmp_path / "b", no_blob), maps_root=fx / "maps",
                             sensor_blobs=fx / "sensor_blobs" / "navfix1")

    def animal(frames: list) -> None:
        frames[0]["anns"]["gt_names"][0] = "animal"

    res = import_openscene_log(_log_copy(fx, tmp_path / "d", animal), maps_root=fx / "maps")
    assert res.unknown_categories == {"animal": 1} and res.sidecar()["unknown_categories"] == {"animal": 1}
    ids, cats, _ = res.log.agents.frame(0)
    assert cats[list(ids).index(load_pickle(src)[0]["anns"]["track_tokens"][0])] == "generic_object"

    def bad_cmd(frames: list) -> None:
        frames[2]["driving_command"] = np.array([1, 1, 0, 0])

    with pytest.raises(NavsimImportError, match="frame 2: driving_command: not a one-hot"):
        import_openscene_log(_log_copy(fx, tmp_path / "c", bad_cmd), maps_root=fx / "maps")


def test_stage_resume_and_convert(fx: Path, tmp_path: Path, manifest: dict) -> None:
    from pipeline.cli import main
    from pipeline.scenes import scene_key

    flt = fx / "config" / "common" / "train_test_split" / "scene_filter" / "navfix1.yaml"
    args = ["import-navsim", "--logs", str(fx / "navsim_logs" / "navfix1"), "--sensor-blobs",
            str(fx / "sensor_blobs" / "navfix1"), "--maps", str(fx / "maps"), "--filter", str(flt),
            "--out", str(tmp_path / "out")]
    assert main(args) == 0
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert man["counts"]["scenes"] == 8 and man["counts"]["logs_written"] == 1 and not man["rejected"]
    assert [s["token"] for s in man["scenes"]] == manifest["tokens"]
    assert any(k.endswith("map.gpkg") for k in man["inputs"]) and any(k.endswith(".jpg") for k in man["inputs"])
    side = json.loads((tmp_path / "out" / f"navsim_{LOG}.navsim.json").read_text())
    assert side["frames"][5]["roadblock_ids"] == manifest["route"] and side["frames"][5]["traffic_lights"]
    mcap = tmp_path / "out" / f"navsim_{LOG}.mcap"
    before = mcap.read_bytes()
    assert main(args) == 0  # resumed, unchanged
    assert mcap.read_bytes() == before
    assert json.loads((tmp_path / "out" / "manifest.json").read_text()) == man
    assert main(args + ["--workers", "2", "--force"]) == 0  # a process pool gives the same bytes
    assert mcap.read_bytes() == before

    assert main(["convert", str(tmp_path / "out"), "--out", str(tmp_path / "shards")]) == 0
    conv = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    # with the sidecar beside the log, convert cuts exactly NAVSIM's scenes, named by their tokens
    assert conv["shards"][0]["scene_ids"] == [s["token"] for s in man["scenes"]]
    assert main(["convert", str(tmp_path / "out"), "--out", str(tmp_path / "stride"), "--no-navsim-scenes"]) == 0
    ids = set(json.loads((tmp_path / "stride" / "manifest.json").read_text())["shards"][0]["scene_ids"])
    for s in man["scenes"]:
        assert scene_key(LOG, s["t0_ns"]) in ids  # the stride cut also has a scene at every NAVSIM t0


def test_convert_scene_at_navsim_t0_has_the_cached_ego_state(fx: Path, imported) -> None:
    from pipeline.scenes import cut_scenes

    scenes, _ = cut_scenes(imported.log)
    by_t0 = {sc.obs.t0_ns: sc for sc in scenes}
    for s in imported.scenes:
        z = np.load(fx / "results" / f"{s.token}.npz", allow_pickle=False)
        sc = by_t0[s.t0_ns]
        assert np.abs(sc.world_from_scene[:2] - z["ego_state_rear_axle"][:2]).max() < 1e-6
        assert abs(sc.world_from_scene[2] - z["ego_state_rear_axle"][2]) < 1e-9


def test_stage_rejects_missing_tokens_and_bad_logs(fx: Path, tmp_path: Path) -> None:
    from pipeline.cli import main

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copyfile(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl", logs / f"{LOG}.pkl")
    (logs / "broken.pkl").write_bytes((logs / f"{LOG}.pkl").read_bytes()[:4000])
    toks = tmp_path / "tokens.txt"
    toks.write_text("b3ecdd54fa1393d8\nffffffffffffffff\n")
    rc = main(["import-navsim", "--logs", str(logs), "--maps", str(fx / "maps"), "--filter", str(toks),
               "--out", str(tmp_path / "out")])
    assert rc == 1
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    rej = {r["input"]: r["reason"] for r in man["rejected"]}
    assert "token ffffffffffffffff" in rej
    assert "truncated pickle" in rej[str(logs / "broken.pkl")] and "\n" not in rej[str(logs / "broken.pkl")]
    assert [s["token"] for s in man["scenes"]] == ["b3ecdd54fa1393d8"] and man["counts"]["logs_written"] == 1


def test_distorted_camera_is_undistorted_or_kept_raw(fx: Path, tmp_path: Path) -> None:
    import cv2

    def distort(frames: list) -> None:
        for f in frames:
            f["cams"]["CAM_F0"]["distortion"] = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])

    src = _log_copy(fx, tmp_path, distort)
    blobs = fx / "sensor_blobs" / "navfix1"
    raw = (blobs / load_pickle(src)[0]["cams"]["CAM_F0"]["data_path"]).read_bytes()
    und = import_openscene_log(src, maps_root=fx / "maps", sensor_blobs=blobs).log
    assert und.image_jpeg[0] != raw
    assert cv2.imdecode(np.frombuffer(und.image_jpeg[0], np.uint8), cv2.IMREAD_COLOR).shape == (32, 64, 3)
    kept = import_openscene_log(src, maps_root=fx / "maps", sensor_blobs=blobs, undistort=False).log
    assert kept.image_jpeg[0] == raw


def test_scene_filter_yaml_subset_and_default_windows(fx: Path, tmp_path: Path) -> None:
    from pipeline.sources.navsim.openscene import navsim_scenes

    y = tmp_path / "f.yaml"
    y.write_text("_target_: navsim.common.dataclasses.SceneFilter  # comment\n_convert_: 'all'\n"
                 "num_history_frames: 4\nnum_future_frames: 10\nframe_interval: 2\nhas_route: false\n"
                 "max_scenes: null\nlog_names: null\ntokens: ['527e3499366513df', \"53d6765b8b2fd085\"]\n"
                 "include_synthetic_scenes: true\n")
    f = read_scene_filter(y)
    assert (f.frame_interval, f.has_route, f.max_scenes, f.log_names) == (2, False, None, None)
    assert f.tokens == ("527e3499366513df", "53d6765b8b2fd085") and f.ignored_keys == ("include_synthetic_scenes",)
    frames = read_openscene_frames(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl")
    assert [s.frame_idx for s in navsim_scenes(frames, f)] == [9, 13]  # windows start at even frames only
    # NAVSIM's default SceneFilter: windows of 14 frames every 14 frames; the third (28..41) is too short
    assert [s.frame_idx for s in navsim_scenes(frames, SceneFilter())] == [3, 17]
    assert len(navsim_scenes(frames, SceneFilter(frame_interval=1, max_scenes=3))) == 3
    for text, msg in (("tokens: 5\n", "'tokens' must be a list"), ("  - x\n", "list item outside a list"),
                      ("a:\n  b: 1\n", "unsupported YAML"), ("num_history_frames: 0\n", "num_history_frames must"),
                      ("has_route: maybe\n", "'has_route' must be true or false")):
        y.write_text(text)
        with pytest.raises(NavsimImportError, match=msg):
            read_scene_filter(y)


def test_stage_max_scenes_and_no_camera(fx: Path, tmp_path: Path) -> None:
    from pipeline.log import read_log
    from pipeline.stages.import_navsim import run_import_navsim

    y = tmp_path / "f.yaml"
    y.write_text("num_history_frames: 4\nnum_future_frames: 10\nframe_interval: 1\nmax_scenes: 3\n")
    man = run_import_navsim(fx / "navsim_logs" / "navfix1", fx / "maps", tmp_path / "out", filter_path=y)
    assert [s["frame_idx"] for s in man["scenes"]] == [3, 4, 5] and man["counts"]["scenes"] == 3
    log = read_log(tmp_path / "out" / f"navsim_{LOG}.mcap")
    assert log.camera is None and len(log.pose_time_ns) == 40
    side = json.loads((tmp_path / "out" / f"navsim_{LOG}.navsim.json").read_text())
    assert [s["token"] for s in side["scenes"]] == [s["token"] for s in man["scenes"]]
