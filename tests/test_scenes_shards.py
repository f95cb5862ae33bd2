"""Scene cutting, shard round trip, random-access dataset and the no-future-leak rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.formats.shard import MEMBERS, SceneDataset, ShardError, iter_shard, load_index, write_shard
from pipeline.scenes import SceneConfig, cut_scenes
from pipeline.types import AGENT_FRAMES, FUTURE_POSES, HISTORY_STEPS, EgoCol, Observation, Scene
from tests.conftest import make_straight_log, write_shard_dir


def test_cut_scenes_counts_and_frames(straight_log):
    scenes, skipped = cut_scenes(straight_log, SceneConfig(stride_s=0.5))
    # 8 s log: t0 in [1.5, 3.0] → 4 scenes; earlier t0s lack history, later ones lack the 5 s future
    assert len(scenes) == 4
    assert skipped["no_full_history"] == 3 and skipped["no_full_future"] == 10
    s = scenes[0]
    assert s.obs.ego_history.shape == (HISTORY_STEPS, 7)
    assert s.expert_future.shape == (FUTURE_POSES, 3)
    assert s.world.agent_states.shape[0] == AGENT_FRAMES
    # constant 8 m/s east: expert future at 0.5 s spacing in the t0 frame
    np.testing.assert_allclose(s.expert_future[:, 0], 8.0 * 0.5 * np.arange(1, 9), atol=1e-4)
    np.testing.assert_allclose(s.expert_future[:, 1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(s.obs.ego_history[:, EgoCol.X], 8.0 * 0.1 * np.arange(-15, 1), atol=1e-4)
    np.testing.assert_allclose(s.obs.ego_status[0], 8.0, atol=1e-4)
    # the lead car, 20 m + 6 t ahead in the world, is at 20 - 2 t0 ahead of the ego in the scene frame
    t0 = 1.5
    lead = list(s.world.agent_tokens).index("lead")
    np.testing.assert_allclose(s.world.agent_states[0, lead, 0], 20 + 6 * t0 - 8 * t0 - 1.461 * 0, atol=1e-6)
    # the late car appears at t=2.0 s, i.e. frame 5 of the scene at t0=1.5
    late = list(s.world.agent_tokens).index("late_car")
    assert not s.world.agent_valid[:5, late].any() and s.world.agent_valid[5:, late].all()
    assert "lane_r" in s.world.route_lane_ids and "lane_l" in s.world.route_lane_ids
    assert np.all(np.abs(s.world.centerline[:, 1]) < 1e-6)  # follows the right lane's centre


def test_shard_round_trip_and_determinism(tmp_path, straight_log):
    scenes, _ = cut_scenes(straight_log)
    p1 = tmp_path / "a.tar"
    p2 = tmp_path / "b.tar"
    write_shard(p1, scenes)
    write_shard(p2, scenes)
    assert p1.read_bytes() == p2.read_bytes()
    back = list(iter_shard(p1))
    assert len(back) == len(scenes)
    for a, b in zip(scenes, back):
        _assert_scene_equal(a, b)
    idx = load_index(p1)
    assert idx.shape == (len(scenes), 5, 3) and idx.dtype == np.int64
    # Still a plain tar for WebDataset users: members in order, and the index points at their bytes and CRCs.
    import tarfile
    import zlib

    with tarfile.open(p1) as tar:
        members = tar.getmembers()
        assert [m.name for m in members[:5]] == [f"{scenes[0].obs.scene_id}.{x}" for x in MEMBERS]
        data = tar.extractfile(members[3]).read()
    assert (idx[0, 3, 0], idx[0, 3, 1], idx[0, 3, 2]) == (members[3].offset_data, len(data), zlib.crc32(data))


def _assert_scene_equal(a: Scene, b: Scene) -> None:
    assert a.obs.scene_id == b.obs.scene_id and a.obs.camera_jpegs == b.obs.camera_jpegs
    assert a.future_jpeg == b.future_jpeg and a.obs.driving_command == b.obs.driving_command
    np.testing.assert_array_equal(a.obs.ego_history, b.obs.ego_history)
    np.testing.assert_array_equal(a.expert_future, b.expert_future)
    for k in a.world.KEYS:
        want = getattr(a.world, k)
        if k in ("agent_states", "map_poly_xy", "centerline"):  # stored as float32 in the scene frame
            want = want.astype(np.float32).astype(np.float64)
        np.testing.assert_array_equal(want, getattr(b.world, k), err_msg=k)
    assert a.ego_spec == b.ego_spec


def _shard_dir(tmp_path, logs):
    return write_shard_dir(tmp_path, logs), None


def test_dataset_random_access_and_workers(tmp_path):
    logs = [make_straight_log(log_id="a"), make_straight_log(log_id="b", speed_mps=5.0)]
    d, _ = _shard_dir(tmp_path, logs)
    ds = SceneDataset(d)
    assert len(ds) == 8
    s5 = ds[5]
    assert s5.obs.log_id == "b"
    obs = ds.observation(5)
    assert isinstance(obs, Observation) and obs.scene_id == s5.obs.scene_id
    with pytest.raises(IndexError):
        ds[100]

    class Wrap(torch.utils.data.Dataset):
        def __init__(self, ds):
            self.ds = ds

        def __len__(self):
            return len(self.ds)

        def __getitem__(self, i):
            return torch.from_numpy(self.ds[i].expert_future)

    loader = torch.utils.data.DataLoader(Wrap(ds), batch_size=4, num_workers=2)
    got = torch.cat(list(loader))
    want = torch.stack([torch.from_numpy(ds[i].expert_future) for i in range(len(ds))])
    assert torch.equal(got, want)


def test_truncated_shard_is_reported(tmp_path):
    d, _ = _shard_dir(tmp_path, [make_straight_log(log_id="a")])
    tar = d / "shards/train/a.tar"
    data = tar.read_bytes()
    tar.write_bytes(data[: len(data) // 3])
    with pytest.raises(ShardError, match=r"a\.tar\.idx\.npy: entry .* outside a\.tar"):
        SceneDataset(d)  # caught when the dataset opens, not mid-training


def test_observation_does_not_see_the_future():
    """Perturbing everything after t0 leaves the observation of a scene unchanged."""
    log = make_straight_log()
    scenes, _ = cut_scenes(log)
    s = scenes[1]
    t0 = s.obs.t0_ns
    fut = log.pose_time_ns > t0
    xyz = log.ego_xyz_m.copy()
    xyz[fut, 1] += np.linspace(0, 3, fut.sum())  # swerve after t0
    state = log.agents.state.copy()
    row_t = np.repeat(log.agents.time_ns, np.diff(log.agents.frame_start))
    state[row_t > t0, 0] += 5.0
    jpegs = tuple(j if t <= t0 else b"\xff\xd8future" for j, t in zip(log.image_jpeg, log.image_time_ns))
    log2 = log.replace(ego_xyz_m=xyz, agents=dataclasses.replace(log.agents, state=state), image_jpeg=jpegs)
    s2 = cut_scenes(log2)[0][1]
    assert s2.obs.scene_id == s.obs.scene_id
    np.testing.assert_array_equal(s.obs.ego_history, s2.obs.ego_history)
    np.testing.assert_array_equal(s.obs.ego_status, s2.obs.ego_status)
    assert s.obs.camera_jpegs == s2.obs.camera_jpegs
    assert not np.array_equal(s.expert_future, s2.expert_future)  # the future did change
