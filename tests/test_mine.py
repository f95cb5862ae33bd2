"""Hard-negative mining: known answers on hand-built scenes, the human filter, resume/determinism, NegativeTable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bank.augment import interpolate_2hz_to_10hz
from bank.io import write_bank
from bank.schema import SourceKind
from pipeline.formats.negatives import NegativeTable
from pipeline.mining import (
    FAILURE_NAMES,
    FailureKind,
    MineConfig,
    mine_scene,
    perturb_expert,
    perturbation_grid,
    primary_failure,
    qualifying_failures,
    select_negatives,
)
from pipeline.pdm import LabelCol
from pipeline.scenes import cut_scenes
from pipeline.stages.mine import run_mine
from pipeline.types import AgentFrames, DrivingCommand, Lane, LogSegment, MapData, MapPolygon, Scene
from tests.conftest import _jpeg, make_straight_log

SPEED = 8.0
HALF_W = 2.297 / 2  # PACIFICA
CAR_W = 1.9
CLEARANCE = 0.6
PARKED_Y = -(HALF_W + CLEARANCE + CAR_W / 2)  # the expert (y = 0) passes it with 0.6 m clearance
COLUMNS = [c.name for c in LabelCol]


def make_log(log_id: str = "parked", road_right_y: float = -4.5, parked: bool = True, duration_s: float = 8.0
             ) -> LogSegment:
    """Ego at 8 m/s east along y = 0; a car parked on the right shoulder 22 m ahead of the first scene's t0 with
    0.6 m lateral clearance to the expert's box; drivable area from ``road_right_y`` to 5.25 m."""
    n = int(round(duration_s * 10)) + 1
    t_ns = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000
    t_s = np.arange(n) * 0.1
    ids, cats, states, starts = [], [], [], [0]
    for _ in range(n):
        if parked:
            ids.append("parked")
            cats.append("vehicle")
            states.append([SPEED * 1.5 + 22.0, PARKED_Y, 0.8, 0.0, 4.5, CAR_W, 1.6, 0.0, 0.0])
        starts.append(len(ids))
    agents = AgentFrames(time_ns=t_ns.copy(), frame_start=np.array(starts, np.int64),
                         track_id=np.array(ids, dtype="<U8"), category=np.array(cats, dtype="<U8"),
                         state=np.array(states, np.float64).reshape(-1, 9))
    x = np.linspace(-50.0, 250.0, 61)
    lanes = (Lane("lane_r", left_xy=np.column_stack([x, np.full_like(x, 1.75)]),
                  right_xy=np.column_stack([x, np.full_like(x, -1.75)]),
                  center_xy=np.column_stack([x, np.zeros_like(x)]), left_neighbor="lane_l"),
             Lane("lane_l", left_xy=np.column_stack([x, np.full_like(x, 5.25)]),
                  right_xy=np.column_stack([x, np.full_like(x, 1.75)]),
                  center_xy=np.column_stack([x, np.full_like(x, 3.5)]), right_neighbor="lane_r"))
    road = MapPolygon("road", np.array([[-50.0, road_right_y], [250.0, road_right_y], [250.0, 5.25], [-50.0, 5.25]]))
    cw = MapPolygon("cw", np.array([[60.0, road_right_y], [63.0, road_right_y], [63.0, 5.25], [60.0, 5.25]]),
                    layer="CROSSWALK")
    base = make_straight_log(duration_s=duration_s)
    return LogSegment(
        log_id=log_id, dataset="test", pose_time_ns=t_ns, ego_xyz_m=np.column_stack([SPEED * t_s, 0 * t_s, 0 * t_s]),
        ego_yaw_rad=np.zeros(n), agents=agents, map=MapData(drivable=(road,), lanes=lanes, crosswalks=(cw,)),
        command_time_ns=t_ns.copy(), command=np.full(n, int(DrivingCommand.STRAIGHT), np.int8), camera=base.camera,
        image_time_ns=t_ns.copy(), image_jpeg=tuple(_jpeg(i) for i in range(n)), map_name="test")


def shifted(offset_m: float, ramp_s: float = 1.0) -> np.ndarray:
    """(8, 3) straight 8 m/s path that moves sideways by ``offset_m`` over the first ``ramp_s`` seconds."""
    t = 0.5 * np.arange(1, 9)
    y = offset_m * np.minimum(1.0, t / ramp_s)
    return np.column_stack([SPEED * t, y, np.zeros_like(t)])


def make_bank(path: Path, trajs: list[np.ndarray], log_ids: list[str] | None = None,
              scene_ids: list[str] | None = None, kinds: list[int] | None = None) -> Path:
    p = np.stack(trajs).astype(np.float32)
    n = len(p)
    meta = {"log_id": np.array(log_ids or ["other_log"] * n), "scene_id": np.array(scene_ids or [f"other__{i}"
                                                                                               for i in range(n)]),
            "speed_mps": np.full(n, SPEED, np.float32), "command": np.full(n, 1, np.int8),
            "kind": np.array(kinds or [int(SourceKind.EXPERT)] * n, np.int8), "param": np.zeros(n, np.float32)}
    write_bank(path, p, interpolate_2hz_to_10hz(p), meta, info={"test": True})
    return path


def shard_dir(root: Path, logs: list[LogSegment], stride_s: float = 0.5) -> tuple[Path, list[Scene]]:
    from pipeline.formats.shard import write_shard_dir
    from pipeline.scenes import SceneConfig

    groups = [("train", log.log_id, cut_scenes(log, SceneConfig(stride_s=stride_s))[0]) for log in logs]
    write_shard_dir(root, groups)
    return root, [s for _, _, scenes in groups for s in scenes]


def _mine(scene: Scene, trajs: list[np.ndarray], cfg: MineConfig):
    from bank.retrieval import Retriever

    bank = np.stack(trajs).astype(np.float32)
    d, i = Retriever(bank, cfg.distance).radius(scene.expert_future[None], cfg.eps_geo)[0]
    keep = d < cfg.eps_geo
    return mine_scene(scene, bank[i[keep]], i[keep], d[keep], np.zeros(keep.sum(), np.int8), cfg, COLUMNS)


# ------------------------------------------------------------------------------------------------ known answers


def test_parked_car_close_collider_is_mined_far_one_is_not():
    scene = cut_scenes(make_log())[0][0]
    np.testing.assert_allclose(scene.expert_future[:, 1], 0.0, atol=1e-5)
    safe_left, collide, far = shifted(0.3), shifted(-0.8), shifted(-1.5)
    cfg = MineConfig(eps_geo=1.0, perturb=False)
    res = _mine(scene, [safe_left, collide, far], cfg)
    assert res.expert_labels[LabelCol.NC] == 1.0 and res.expert_labels[LabelCol.DAC] == 1.0
    assert res.num_bank == 2  # the 1.5 m entry lies outside eps_geo and is never labelled
    assert res.bank_index.tolist() == [1]
    assert FAILURE_NAMES[res.kind[0]] == "collision"
    assert res.labels[0, LabelCol.NC] == 0.0
    assert res.agent_id.tolist() == ["parked"]
    assert 0.5 < res.dist_m[0] < 1.0
    assert 1.0 < res.first_failure_s[0] < 4.0
    # sanity of the known answer: the far entry would collide too, so only eps_geo keeps it out
    from pipeline.pdm import build_context, score

    lab = score(build_context(scene.world, ego=scene.ego_spec), np.stack([safe_left, collide, far]))
    assert lab.nc.tolist() == [1.0, 0.0, 0.0]


def test_expert_failing_dac_never_qualifies_dac_negatives():
    right_shift = shifted(-0.45)
    cfg = MineConfig(eps_geo=1.0, perturb=False)
    # road edge at -1.5 m: the expert (box edge at -1.15 m) is on the road, the shifted entry (-1.6 m) is not
    ok = _mine(cut_scenes(make_log(road_right_y=-1.5, parked=False))[0][0], [right_shift], cfg)
    assert ok.expert_labels[LabelCol.DAC] == 1.0
    assert [FAILURE_NAMES[k] for k in ok.kind] == ["offroad"]
    # road edge at -1.0 m: the expert itself leaves the drivable area, so the same entry is no negative
    bad = _mine(cut_scenes(make_log(road_right_y=-1.0, parked=False))[0][0], [right_shift], cfg)
    assert bad.expert_labels[LabelCol.DAC] == 0.0
    assert bad.num_bank == 1 and len(bad.kind) == 0


def test_qualifying_rule_and_primary_kind():
    cfg = MineConfig()
    f = len(COLUMNS)
    expert = np.ones(f, np.float32)
    expert[LabelCol.TTC] = 0.0  # the expert fails TTC: TTC never qualifies
    expert[LabelCol.PDMS] = 0.9
    cand = np.ones((4, f), np.float32)
    cand[:, LabelCol.PDMS] = 0.9
    cand[0, LabelCol.NC] = 0.5  # static-object collision: counts
    cand[1, LabelCol.TTC] = 0.0  # shared failure: not a negative
    cand[2, LabelCol.PDMS] = 0.5  # drop 0.4 > 0.3
    cand[3, [LabelCol.DAC, LabelCol.NC]] = 0.0
    q = qualifying_failures(cand, expert, cfg, COLUMNS)
    assert q[0, FailureKind.COLLISION] and not q[1].any() and q[2, FailureKind.PDMS_DROP]
    assert q[3, FailureKind.COLLISION] and q[3, FailureKind.OFFROAD]
    steps = np.full((4, 5), np.inf)
    steps[3, FailureKind.COLLISION], steps[3, FailureKind.OFFROAD] = 20, 12
    kind, step = primary_failure(q, steps)
    assert kind.tolist() == [FailureKind.COLLISION, -1, FailureKind.PDMS_DROP, FailureKind.COLLISION]
    assert step[3] == 20 and np.isinf(step[2])  # the step of the primary (most severe) failure
    q2 = qualifying_failures(cand, expert, MineConfig(safety="factor"), COLUMNS)
    assert not q2[2].any()


def test_select_round_robin_dedup_and_cap():
    dist = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.15, 0.9])
    kind = np.array([0, 0, 0, 0, 1, -1, 2])
    poses = np.arange(7 * 24, dtype=float).reshape(7, 8, 3)
    poses[1] = poses[0]  # duplicate of the closest
    sel = select_negatives(dist, kind, poses, max_per_scene=3)
    # round 1 takes the closest of each kind (0, 4, 6); the duplicate 1 is dropped; then sorted by distance
    assert sel.tolist() == [0, 4, 6]
    assert select_negatives(dist, kind, poses, 5).tolist() == [0, 2, 3, 4, 6]


def test_spread_ranks():
    from pipeline.mining import spread_ranks

    assert spread_ranks(5, 10).tolist() == [0, 1, 2, 3, 4]
    r = spread_ranks(1000, 512)
    assert len(r) == 512 and r[0] == 0 and r[-1] == 999 and np.all(np.diff(r) >= 1)


def test_perturbations_are_flagged_and_within_eps():
    scene = cut_scenes(make_log())[0][0]
    cfg = MineConfig(eps_geo=1.0, min_candidates=64)
    grid = perturbation_grid(cfg)
    p = perturb_expert(scene.expert_future_10hz.astype(np.float64), grid)
    assert p.shape == (len(grid), 8, 3)
    res = _mine(scene, [shifted(3.0)], cfg)  # the bank offers nothing close -> perturbations only
    assert res.num_bank == 0 and res.num_perturb > 0
    assert len(res.kind) >= 1  # right shifts towards the parked car collide
    assert np.all(res.bank_index == -1) and np.all(res.dist_m < 1.0)
    assert np.all(np.any(res.perturb_params != np.array([0.0, 1.0, 0.0], np.float32), axis=1))
    col = res.kind == FailureKind.COLLISION
    # collisions come from moving right (towards the parked car): a right shift or a clockwise heading offset
    assert np.all((res.perturb_params[col, 0] < 0) | (res.perturb_params[col, 2] < 0))
    assert "collision" in [FAILURE_NAMES[k] for k in res.kind]


# ------------------------------------------------------------------------------------------------ stage


@pytest.fixture
def mined(tmp_path):
    shards, scenes = shard_dir(tmp_path / "shards", [make_log("parked")])
    own = scenes[0]
    trajs = [shifted(0.3), shifted(-0.8), shifted(-1.5), own.expert_future.astype(float), shifted(-0.6)]
    logs = ["other", "other", "other", own.obs.log_id, "other"]
    sids = ["o__1", "o__2", "o__3", own.obs.scene_id, "o__5"]
    bank = make_bank(tmp_path / "bank", trajs, logs, sids)
    cfg = MineConfig(perturb=False)
    man = run_mine(shards, bank, tmp_path / "neg", cfg)
    return tmp_path, shards, bank, cfg, man, scenes


def test_run_mine_outputs_manifest_and_table(mined):
    root, shards, bank, cfg, man, scenes = mined
    c = man["counts"]
    assert c["shards_mined"] == 1 and c["scenes"] == len(scenes) == 4
    assert c["scenes_with_negatives"] >= 1 and c["per_kind"]["collision"] >= 1
    assert man["shard_dir"] == str(shards.resolve()) and man["bank_dir"] == str(bank.resolve())
    assert sum(man["distance_histogram"]["counts"]) == c["negatives"]
    z = np.load(root / "neg/negatives/train/parked.npz", allow_pickle=False)
    assert set(man["arrays"]) <= set(z.files)
    assert z["poses"].shape == (c["negatives"], 8, 3) and z["labels"].shape == (c["negatives"], len(COLUMNS))
    assert 3 not in z["bank_index"].tolist()  # the expert's own entry is never a negative
    done = json.loads((root / "neg/negatives/train/parked.done.json").read_text())
    assert done["summary"]["scene_ids"] == [s.obs.scene_id for s in scenes]
    table = NegativeTable(root / "neg")
    poses, labels, cols = table.get(scenes[0].obs.scene_id)
    assert cols == COLUMNS and poses.dtype == np.float32 and labels.shape == (len(poses), len(cols))
    assert len(poses) >= 1
    rec = table.record(scenes[0].obs.scene_id)
    np.testing.assert_array_equal(poses, z["poses"][z["scene_row"] == 0])
    assert set(rec["failure"].tolist()) <= set(FAILURE_NAMES)
    with pytest.raises(KeyError):
        table.get("nope")


def test_run_mine_resume_and_determinism(mined, tmp_path):
    root, shards, bank, cfg, man, _ = mined
    npz = root / "neg/negatives/train/parked.npz"
    first = npz.read_bytes()
    mtime = npz.stat().st_mtime_ns
    man2 = run_mine(shards, bank, root / "neg", cfg)  # resumed: nothing is rewritten
    assert npz.stat().st_mtime_ns == mtime
    assert man2["counts"] == man["counts"]
    run_mine(shards, bank, root / "neg2", cfg)
    assert (root / "neg2/negatives/train/parked.npz").read_bytes() == first
    # a changed config re-mines
    assert man["counts"]["negatives"] >= 1
    man3 = run_mine(shards, bank, root / "neg", MineConfig(perturb=False, eps_geo=0.5))  # the collider is 0.75 m off
    assert man3["counts"]["negatives"] == 0
    assert npz.read_bytes() != first


def test_config_validation():
    with pytest.raises(ValueError, match="factors"):
        MineConfig(factors=("XYZ",))
    with pytest.raises(ValueError):
        MineConfig(eps_geo=0)
