"""Shared fixtures: a small hand-built driving log, and the location of ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.types import (
    AgentFrames,
    CameraInfo,
    DrivingCommand,
    Lane,
    LogSegment,
    MapData,
    MapPolygon,
)

os.environ.setdefault("DAWAM_NO_PROGRESS", "1")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_data(sub: str) -> Path:
    """Path under ../shared/data, or skip the test with the reason."""
    p = SHARED_DATA / sub
    if not p.exists():
        pytest.skip(f"shared data {p} not available (the repository's ../shared/data folder is absent)")
    return p


def _jpeg(i: int, w: int = 64, h: int = 32) -> bytes:
    img = np.full((h, w, 3), (i * 7) % 255, np.uint8)
    cv2.putText(img, str(i), (2, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def make_straight_log(duration_s: float = 8.0, speed_mps: float = 8.0, log_id: str = "straight_test",
                      t_start_ns: int = 1_700_000_000_000_000_000, with_camera: bool = True) -> LogSegment:
    """Ego driving east at constant speed in the right lane of a two-lane eastbound road (lanes 3.5 m wide),
    with a lead car, a parked cone on the shoulder and a car that appears mid-log in the left lane."""
    n = int(round(duration_s * 10)) + 1
    t_ns = t_start_ns + np.arange(n, dtype=np.int64) * 100_000_000
    t_s = np.arange(n) * 0.1
    ego_xyz = np.column_stack([speed_mps * t_s, np.zeros(n), np.zeros(n)])
    ego_yaw = np.zeros(n)
    rows_id, rows_cat, rows_state, starts = [], [], [], [0]
    for k in range(n):
        frame = [("lead", "vehicle", [20.0 + 6.0 * t_s[k], 0.0, 0.8, 0.0, 4.5, 1.9, 1.6, 6.0, 0.0]),
                 ("cone_1", "traffic_cone", [30.0, -2.4, 0.3, 0.0, 0.4, 0.4, 0.7, 0.0, 0.0])]
        if t_s[k] >= 2.0:
            frame.append(("late_car", "vehicle", [-10.0 + 10.0 * t_s[k], 3.5, 0.8, 0.0, 4.6, 1.9, 1.5, 10.0, 0.0]))
        for tid, cat, st in frame:
            rows_id.append(tid)
            rows_cat.append(cat)
            rows_state.append(st)
        starts.append(len(rows_id))
    agents = AgentFrames(time_ns=t_ns.copy(), frame_start=np.array(starts, np.int64), track_id=np.array(rows_id),
                         category=np.array(rows_cat), state=np.array(rows_state, np.float64))
    x = np.linspace(-50.0, 250.0, 61)
    lanes = (
        Lane("lane_r", left_xy=np.column_stack([x, np.full_like(x, 1.75)]),
             right_xy=np.column_stack([x, np.full_like(x, -1.75)]), center_xy=np.column_stack([x, np.zeros_like(x)]),
             left_neighbor="lane_l"),
        Lane("lane_l", left_xy=np.column_stack([x, np.full_like(x, 5.25)]),
             right_xy=np.column_stack([x, np.full_like(x, 1.75)]), center_xy=np.column_stack([x, np.full_like(x, 3.5)]),
             right_neighbor="lane_r"),
    )
    road = MapPolygon("road", np.array([[-50.0, -1.75 - 1.0], [250.0, -2.75], [250.0, 5.25], [-50.0, 5.25]]))
    cw = MapPolygon("cw_1", np.array([[60.0, -2.75], [63.0, -2.75], [63.0, 5.25], [60.0, 5.25]]), layer="CROSSWALK")
    cam = CameraInfo(width=64, height=32, K=np.array([[32.0, 0, 32], [0, 32.0, 16], [0, 0, 1]]),
                     ego_from_cam=np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, 1.6], [0, 0, 0, 1]], float))
    return LogSegment(
        log_id=log_id, dataset="test", pose_time_ns=t_ns, ego_xyz_m=ego_xyz, ego_yaw_rad=ego_yaw, agents=agents,
        map=MapData(drivable=(road,), lanes=lanes, crosswalks=(cw,)),
        command_time_ns=t_ns.copy(), command=np.full(n, int(DrivingCommand.STRAIGHT), np.int8),
        camera=cam if with_camera else None,
        image_time_ns=t_ns.copy() if with_camera else np.zeros(0, np.int64),
        image_jpeg=tuple(_jpeg(i) for i in range(n)) if with_camera else (),
        map_name="test_map", license="CC0", source="tests/conftest.py",
    )


@pytest.fixture
def straight_log() -> LogSegment:
    return make_straight_log()


def write_shard_dir(root: Path, logs: list[LogSegment], splits: dict[str, str] | None = None) -> Path:
    """A shard directory as `convert` writes it (manifest + shards), built in-process without MCAP."""
    from pipeline.formats.shard import write_shard_dir as write_dir
    from pipeline.scenes import cut_scenes

    groups = []
    for log in logs:
        split = (splits or {}).get(log.log_id, "train")
        groups.append((split, log.log_id, cut_scenes(log, split=split)[0]))
    return write_dir(root, groups)


@pytest.fixture(scope="session")
def tiny_train_data(tmp_path_factory):
    """Shards (train + val), a vocabulary and its labels for trainer tests."""
    from bank.augment import perturb_lateral, perturb_longitudinal

    root = tmp_path_factory.mktemp("train_data")
    logs = [make_straight_log(log_id=f"log{i}", speed_mps=5.0 + 2 * i, duration_s=8.0) for i in range(3)]
    write_shard_dir(root / "shards", logs, splits={"log2": "val"})
    from pipeline.formats.shard import SceneDataset

    ds = SceneDataset(root / "shards", "train")
    experts = np.stack([ds[i].expert_future for i in range(len(ds))]).astype(np.float32)
    vocab = np.concatenate([experts] + [perturb_lateral(experts, o) for o in (-3.0, -1.5, 1.5, 3.0)]
                           + [perturb_longitudinal(experts, s) for s in (0.5, 1.5)]).astype(np.float32)
    np.save(root / "vocab.npy", vocab)
    from pipeline.stages.label import LabelStageConfig, run_label

    run_label(root / "shards", root / "vocab.npy", root / "labels", LabelStageConfig())
    return root
