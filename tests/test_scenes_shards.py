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


# ------------------------------------------------------------------------------------------------ damaged shards


@pytest.fixture
def small_shard(tmp_path):
    """A shard directory holding one two-scene shard (as convert writes it) and the scenes read back."""
    log = make_straight_log(duration_s=7.0, log_id="a")
    d = write_shard_dir(tmp_path, [log])
    tar = d / "shards/train/a.tar"
    return d, tar, list(iter_shard(tar))


def _flip(path, at: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= mask
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("field,at", [("name", 3), ("mode", 100 + 4), ("size", 124 + 5), ("mtime", 136 + 3),
                                      ("checksum", 148 + 2), ("typeflag", 156), ("magic", 257 + 1),
                                      ("uname", 265), ("unused tail", 511)])
def test_damaged_tar_header_byte_is_an_error_never_fewer_scenes(small_shard, field, at):
    d, tar, scenes = small_shard
    idx = load_index(tar)
    header = int(idx[1, 2, 0]) - 512  # scene 1's cam_f0_m05.jpg: scene 0 reads fine, the shard must still fail
    _flip(tar, header + at)
    with pytest.raises(ShardError, match=r"a\.tar: scene (row 1|a__\d+): .*tar header") as err:
        list(iter_shard(tar))
    assert "\n" not in str(err.value) and "cam_f0_m05.jpg" in str(err.value)
    ds = SceneDataset(d)
    assert ds[0].obs.scene_id == scenes[0].obs.scene_id
    with pytest.raises(ShardError, match="tar header"):
        ds[1]


@pytest.mark.parametrize("offset,size", [(-4096, None), (1 << 60, None), (2**63 - 1, None), (2**62, 2**62),
                                         (512 * 3, None), (None, -1), (None, 2**63 - 1)])
def test_index_with_negative_or_huge_offset_is_one_line(small_shard, offset, size):
    d, tar, _ = small_shard
    ip = tar.with_name("a.tar.idx.npy")
    idx = np.load(ip)
    idx[0, 1, 0] = idx[0, 1, 0] if offset is None else offset
    idx[0, 1, 1] = idx[0, 1, 1] if size is None else size
    np.save(ip, idx)
    for read in (lambda: load_index(tar), lambda: list(iter_shard(tar)), lambda: SceneDataset(d)):
        with pytest.raises(ShardError) as err:
            read()
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{ip}: entry (scene 0, member json) has offset {int(idx[0, 1, 0])}")


@pytest.mark.parametrize("how", ["drop last row", "drop first row", "empty", "int32", "(n,5,2)", "npz", "truncated",
                                 "huge shape", "swap rows"])
def test_damaged_index_never_gives_fewer_scenes(small_shard, how):
    d, tar, _ = small_shard
    ip = tar.with_name("a.tar.idx.npy")
    idx = np.load(ip)
    raw = ip.read_bytes()
    if how == "drop last row":
        np.save(ip, idx[:-1])
    elif how == "drop first row":
        np.save(ip, idx[1:])
    elif how == "empty":
        np.save(ip, idx[:0])
    elif how == "int32":
        np.save(ip, idx.astype(np.int32))
    elif how == "(n,5,2)":
        np.save(ip, idx[..., :2].copy())
    elif how == "npz":
        with open(ip, "wb") as f:
            np.savez(f, idx=idx)
    elif how == "truncated":
        ip.write_bytes(raw[:-8])
    elif how == "huge shape":  # a header promising 10^13 scenes over the real data: no allocation, one line
        import io

        hdr = io.BytesIO()
        np.lib.format.write_array_header_1_0(hdr, {"descr": "<i8", "fortran_order": False,
                                                   "shape": (10**13, 5, 3)})
        ip.write_bytes(hdr.getvalue() + raw[128:])
    else:
        np.save(ip, idx[::-1].copy())
    with pytest.raises(ShardError) as err:
        list(iter_shard(tar))  # without the manifest's count: the tar itself shows what is missing
    assert "\n" not in str(err.value) and str(ip) in str(err.value)


def test_truncated_or_extended_tar_is_an_error(small_shard):
    _, tar, _ = small_shard
    raw = tar.read_bytes()
    for data in (raw[:-512], raw[:-1], raw + b"\0" * 512, raw[:-10240]):
        tar.write_bytes(data)
        with pytest.raises(ShardError, match=r"a\.tar"):
            list(iter_shard(tar))


def test_corrupted_jpeg_bytes_name_the_member(small_shard):
    d, tar, _ = small_shard
    idx = load_index(tar)
    off, size = int(idx[0, 3, 0]), int(idx[0, 3, 1])  # scene 0's cam_f0_t0.jpg
    _flip(tar, off + size // 2, 0x10)
    with pytest.raises(ShardError, match=r"a\.tar: scene row 0: member a__\d+\.cam_f0_t0\.jpg is corrupt"):
        list(iter_shard(tar))
    ds = SceneDataset(d)
    with pytest.raises(ShardError, match=r"scene a__\d+: member a__\d+\.cam_f0_t0\.jpg is corrupt"):
        ds.observation(0)  # the model's input frame: never handed out damaged


@pytest.mark.parametrize("jpeg", [b"", b"not a jpeg at all", b"\xff\xd8\xff\xe0\x00\x10JFIF", "no EOI"])
def test_non_jpeg_camera_member_with_a_valid_crc(small_shard, jpeg):
    """What a producer bug writes: the CRC matches, but the member is no JPEG (checked from its markers, without
    decoding)."""
    from pipeline.formats.shard import ShardReader, _write_members

    _, tar, _ = small_shard
    reader = ShardReader(tar)
    rows = [reader.read(r) for r in range(len(reader))]
    reader.close()
    key, payloads = rows[1]
    payloads[3] = payloads[3][:-2] if jpeg == "no EOI" else jpeg
    _write_members(tar, rows)
    with pytest.raises(ShardError, match=r"scene row 1: member a__\d+\.cam_f0_t0\.jpg is not a JPEG"):
        list(iter_shard(tar))


@pytest.mark.parametrize("what", ["nan history", "1e300 origin", "float64 history", "bad command", "scene id",
                                  "ego missing", "num_agents"])
def test_scene_content_is_validated(small_shard, what):
    import json

    from dawam_core.io import npz_bytes
    from pipeline.formats.shard import ShardReader, _write_members

    _, tar, _ = small_shard
    reader = ShardReader(tar)
    rows = [reader.read(r) for r in range(len(reader))]
    reader.close()
    payloads = rows[0][1]
    with np.load(__import__("io").BytesIO(payloads[0])) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(payloads[1])
    expect = {"nan history": "'obs.ego_history' holds NaN/inf",
              "1e300 origin": "'world_from_scene' holds 1e+300, beyond the sane bound",
              "float64 history": "'obs.ego_history' has dtype float64", "bad command": "'obs.driving_command' is 7",
              "scene id": "'scene_id' 'a__1' does not match", "ego missing": "field 'ego' has keys",
              "num_agents": "json num_agents is 99"}[what]
    if what == "nan history":
        arrays["obs.ego_history"][3, 1] = np.nan
    elif what == "1e300 origin":
        arrays["world_from_scene"][0] = 1e300
    elif what == "float64 history":
        arrays["obs.ego_history"] = arrays["obs.ego_history"].astype(np.float64)
    elif what == "bad command":
        arrays["obs.driving_command"] = np.array(7, np.int64)
    elif what == "scene id":
        meta["scene_id"] = "a__1"
    elif what == "ego missing":
        del meta["ego"]["wheel_base_m"]
    else:
        meta["num_agents"] = 99
    payloads[0] = npz_bytes(arrays, compresslevel=1)
    payloads[1] = json.dumps(meta).encode()
    _write_members(tar, rows)
    with pytest.raises(ShardError, match="a.tar: scene row 0: ") as err:
        list(iter_shard(tar))
    assert expect in str(err.value) and "\n" not in str(err.value)
