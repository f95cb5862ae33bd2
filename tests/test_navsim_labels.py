"""NAVSIM's metric cache, reproduced: import-navsim + convert on the NAVSIM fixture give NAVSIM v1.1's own route,
centerline and labels (results/<token>.npz, computed by NAVSIM's metric caching and pdm_score on the same files).

Two levels, as the fixture's README describes them, each with every discrete label identical and EP, PDMS within
1e-6: with NAVSIM's cached PDM-Closed trajectory as the EP reference (isolates import, scene cut, map, route, agents
and ego state), and with the toolkit's own PDM-Closed (what ``label`` uses), whose trajectory also equals the cached
one.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data

pytest.importorskip("pyproj", reason="pyproj (a dependency of import-navsim) is not installed")

from dawam_core.se2 import to_local_poses  # noqa: E402
from pipeline.formats.shard import SceneDataset  # noqa: E402
from pipeline.pdm import build_context, score  # noqa: E402
from pipeline.scenes import NavsimSceneSpec, _agents_navsim, _log_tables  # noqa: E402
from pipeline.sources.navsim.metric_cache import plan_route  # noqa: E402
from pipeline.sources.navsim.nuplan_map import load_nuplan_map  # noqa: E402
from pipeline.sources.navsim.sidecar import SidecarError, read_navsim_sidecar  # noqa: E402
from pipeline.types import AgentCol, AgentFrames, LogSegment, MapData  # noqa: E402

LOG = "2021.01.11.14.03.27_veh-41_01017_01240"
DISCRETE = ("nc", "dac", "ddc", "ttc", "c")


@pytest.fixture(scope="module")
def fx() -> Path:
    return shared_data("navsim_fixture")


@pytest.fixture(scope="module")
def pipeline_out(fx: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("navsim")
    flt = fx / "config" / "common" / "train_test_split" / "scene_filter" / "navfix1.yaml"
    assert main(["import-navsim", "--logs", str(fx / "navsim_logs" / "navfix1"), "--sensor-blobs",
                 str(fx / "sensor_blobs" / "navfix1"), "--maps", str(fx / "maps"), "--filter", str(flt),
                 "--out", str(out / "logs")]) == 0
    assert main(["convert", str(out / "logs"), "--out", str(out / "shards")]) == 0
    return out


@pytest.fixture(scope="module")
def scenes(pipeline_out: Path, fx: Path) -> list:
    ds = SceneDataset(pipeline_out / "shards")
    out = [ds[i] for i in range(len(ds))]
    return [(s, dict(np.load(fx / "results" / f"{s.obs.scene_id}.npz", allow_pickle=False))) for s in out]


def test_convert_cuts_exactly_navsims_scenes(scenes: list, fx: Path) -> None:
    man = json.loads((fx / "manifest.json").read_text())
    assert [s.obs.scene_id for s, _ in scenes] == man["tokens"]
    for s, r in scenes:
        assert s.obs.t0_ns == int(r["ego_time_us"]) * 1000
        assert np.abs(s.world_from_scene - r["ego_state_rear_axle"]).max() < 1e-6
        # NAVSIM's ego status is the logged dynamic state (float32), not differentiated poses
        np.testing.assert_array_equal(s.world.ego[3:5], r["ego_velocity"].astype(np.float64))
        assert float(s.world.speed_limit_mps) == 13.41  # the starting lane's limit (PDM-Closed's target speeds)


def test_route_and_centerline_equal_navsims_metric_cache(fx: Path) -> None:
    side = json.loads((fx / "manifest.json").read_text())
    data = load_nuplan_map(fx / "maps", side["location"]).read(None)
    frames = {f["token"]: f for f in _frames(fx)}
    for token in side["tokens"]:
        r = np.load(fx / "results" / f"{token}.npz", allow_pickle=False)
        plan = plan_route(data, r["ego_state_rear_axle"], frames[token]["roadblock_ids"])
        assert list(plan.route_lane_ids) == r["route_lane_ids"].tolist(), token
        assert plan.centerline.shape == r["centerline"].shape, token
        np.testing.assert_array_equal(plan.centerline[:, :2], r["centerline"][:, :2])
        dh = np.angle(np.exp(1j * (plan.centerline[:, 2] - r["centerline"][:, 2])))  # +pi and -pi are one heading
        assert np.abs(dh).max() < 1e-12, token


def _frames(fx: Path) -> list[dict]:
    from pipeline.sources.navsim.openscene import read_openscene_frames

    return [{"token": str(f["token"]), "roadblock_ids": [str(x) for x in f["roadblock_ids"]]}
            for f in read_openscene_frames(fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl")]


def test_shard_scene_map_and_route_are_navsims(scenes: list) -> None:
    for s, r in scenes:
        w = s.world
        assert w.route_lane_ids.tolist() == r["route_lane_ids"].tolist()
        cl = to_local_poses(r["centerline"], s.world_from_scene)
        assert np.abs(w.centerline[:, :2] - cl[:, :2]).max() < 1e-4  # float32 in the shard
        # every polygon of NAVSIM's cached drivable map is in the scene (same id, same ring to < 0.1 mm)
        ids = w.map_poly_id.tolist()
        off = r["drivable_poly_offsets"]
        for k, tok in enumerate(r["drivable_tokens"].tolist()):
            ring = to_local_poses(np.column_stack([r["drivable_poly_xy"][off[k]:off[k + 1]],
                                                   np.zeros(off[k + 1] - off[k])]), s.world_from_scene)[:, :2]
            ring = ring[:-1] if np.allclose(ring[0], ring[-1]) else ring
            m = ids.index(tok)
            np.testing.assert_allclose(w.polygon(m), ring, atol=1e-4)


@pytest.mark.parametrize("reference", ["navsim_cached", "own"])
def test_labels_equal_navsims(scenes: list, reference: str) -> None:
    worst = {"ep": 0.0, "pdms": 0.0}
    n = 0
    for s, r in scenes:
        kw = {}
        if reference == "navsim_cached":
            rf = r["reference_full"]
            kw = dict(reference_poses=to_local_poses(rf[:, :3], s.world_from_scene),
                      reference_times_s=rf[:, 3] - rf[0, 3])
        lab = score(build_context(s.world, **kw), r["candidates"].astype(np.float64))
        for k in DISCRETE:
            bad = np.flatnonzero(getattr(lab, k) != r[k.upper()])
            assert bad.size == 0, f"{s.obs.scene_id} {k}: candidates {bad[:8]} got {getattr(lab, k)[bad[:8]]} " \
                                  f"want {r[k.upper()][bad[:8]]}"
        worst["ep"] = max(worst["ep"], float(np.abs(lab.ep - r["EP"]).max()))
        worst["pdms"] = max(worst["pdms"], float(np.abs(lab.pdms - r["PDMS"]).max()))
        n += len(r["candidates"])
    assert n == 8 * 64
    assert worst["ep"] < 1e-6 and worst["pdms"] < 1e-6, worst


def test_own_pdm_closed_trajectory_equals_navsims(scenes: list) -> None:
    from pipeline.pdm.context import prepare_context
    from pipeline.pdm.reference import plan_reference
    from pipeline.pdm.score import planner_inputs

    for s, r in scenes:
        ctx = prepare_context(s.world)
        poses, _ = plan_reference(ctx, planner_inputs(s.world, ctx))
        want = to_local_poses(r["reference_xyh"], s.world_from_scene)
        assert np.abs(poses[0, :, :2] - want[:, :2]).max() < 1e-4, s.obs.scene_id  # float32 scene storage
        assert np.abs(np.angle(np.exp(1j * (poses[0, :, 2] - want[:, 2])))).max() < 1e-5, s.obs.scene_id


def test_red_lights_on_route_are_in_the_scene(scenes: list) -> None:
    s, _ = scenes[0]  # the first scene's keyframes include the red light on the route's left-turn connector
    w = s.world
    assert w.red_light_ids.tolist() == ["140319"]
    assert w.red_light_on.shape == (51, 1) and w.red_light_on[0, 0]
    assert "140319" in w.map_poly_id.tolist()


def _tables(states: dict[int, tuple[float, float, float]], category: str = "vehicle"):
    """A log with one track at the given keyframe indices (0.5 s apart): (x, y, yaw)."""
    t_ns = (np.arange(12) * 500_000_000 + 1_000_000_000).astype(np.int64)
    rows = [[x, y, 0.0, yaw, 4.0, 2.0, 1.5, 1.0, 0.0] for _, (x, y, yaw) in sorted(states.items())]
    starts = np.zeros(13, np.int64)
    for k in states:
        starts[k + 1:] += 1
    ag = AgentFrames(time_ns=t_ns, frame_start=starts, track_id=np.array(["a"] * len(rows)),
                     category=np.array([category] * len(rows)), state=np.array(rows, np.float64))
    log = LogSegment(log_id="l", dataset="navsim", pose_time_ns=t_ns, ego_xyz_m=np.zeros((12, 3)),
                     ego_yaw_rad=np.zeros(12), agents=ag, map=MapData(), command_time_ns=t_ns,
                     command=np.zeros(12, np.int8))
    return _log_tables(log)


def test_agent_interpolation_follows_navsims_state_interpolator() -> None:
    tab = _tables({0: (0.0, 0.0, 3.0), 1: (1.0, 0.0, -3.0), 3: (3.0, 2.0, -3.0)})
    st, va = _agents_navsim(tab, 0.0)
    assert va[:16, 0].all() and not va[16:, 0].any()  # first .. last keyframe, inclusive (0 .. 1.5 s)
    assert abs(st[5, 0, AgentCol.CX] - 1.0) < 1e-12 and abs(st[10, 0, AgentCol.CY] - 1.0) < 1e-12  # over the gap
    # heading unwrapped across +-pi, then wrapped: halfway between 3.0 and -3.0 is pi, not 0
    assert abs(abs(st[2, 0, AgentCol.YAW]) - (3.0 + 0.4 * (2 * np.pi - 6.0))) < 1e-9
    # quirk: a track seen at one keyframe only is copied into every frame, with its velocity
    st, va = _agents_navsim(_tables({4: (7.0, 1.0, 0.5)}), 0.0)
    assert va[:, 0].all() and np.all(st[:, 0, AgentCol.CX] == 7.0) and np.all(st[:, 0, AgentCol.VX] == 1.0)
    # static objects get zero velocity; keyframes after t0 + 5 s are not used
    st, va = _agents_navsim(_tables({0: (0.0, 0.0, 0.0), 11: (9.0, 0.0, 0.0)}, "traffic_cone"), 0.0)
    assert va[:, 0].all() and np.all(st[:, 0, AgentCol.CX] == 0.0) and np.all(st[:, 0, AgentCol.VX] == 0.0)


def test_sidecar_errors_are_one_line(pipeline_out: Path, tmp_path: Path) -> None:
    side = json.loads((pipeline_out / "logs" / f"navsim_{LOG}.navsim.json").read_text())

    def write(d: dict) -> Path:
        p = tmp_path / "x.navsim.json"
        p.write_text(json.dumps(d))
        return p

    specs, skipped = read_navsim_sidecar(write(side))
    assert len(specs) == 8 and not skipped and isinstance(specs[0], NavsimSceneSpec)
    bad = json.loads(json.dumps(side))
    bad["scenes"][1]["metric_cache"] = {"error": "route: none of the route roadblocks is in the map window"}
    specs, skipped = read_navsim_sidecar(write(bad))
    assert len(specs) == 7 and skipped == {"navsim_route_error": [side["scenes"][1]["token"]]}
    cases = [
        (lambda d: d["scenes"][0].update(token="a.b"), r"scenes\[0\]\.token: 'a\.b' is not a NAVSIM token"),
        (lambda d: d["scenes"][0].pop("metric_cache"), r"scenes\[0\]\.metric_cache: missing"),
        (lambda d: d["scenes"][0]["metric_cache"].update(centerline=[[0, 0, float("nan")]] * 3),
         r"metric_cache\.centerline: expected >= 2 finite rows"),
        (lambda d: d["frames"][5].update(ego_dynamic_state=[1.0, 2.0]), r"ego_dynamic_state must be 4 finite"),
        (lambda d: d["frames"][6].update(traffic_lights=[["1", "yes"]]), r"traffic_lights must be"),
    ]
    for edit, msg in cases:
        d = json.loads(json.dumps(side))
        edit(d)
        with pytest.raises(SidecarError, match=msg):
            read_navsim_sidecar(write(d))
    (tmp_path / "y.navsim.json").write_text("{not json")
    with pytest.raises(SidecarError, match="unreadable sidecar"):
        read_navsim_sidecar(tmp_path / "y.navsim.json")


def test_label_candidates_cli_on_navsim_tokens(pipeline_out: Path, fx: Path, tmp_path: Path) -> None:
    """The user path: NAVSIM's candidates keyed by NAVSIM token through `label --candidates` give NAVSIM's labels
    (the table stores float16, so EP / PDMS agree to its rounding)."""
    from pipeline.cli import main
    from pipeline.formats.labels import LabelTable
    from pipeline.pdm import LabelCol

    tokens = json.loads((fx / "manifest.json").read_text())["tokens"]
    res = {t: dict(np.load(fx / "results" / f"{t}.npz", allow_pickle=False)) for t in tokens}
    np.savez(tmp_path / "proposals.npz", **{t: r["candidates"] for t, r in res.items()})
    assert main(["label", str(pipeline_out / "shards"), "--candidates", str(tmp_path / "proposals.npz"),
                 "--out", str(tmp_path / "labels")]) == 0
    table = LabelTable(tmp_path / "labels")
    for t, r in res.items():
        lab = table.candidate_labels(t).astype(np.float64)
        for col in ("NC", "DAC", "DDC", "TTC", "C"):
            np.testing.assert_array_equal(lab[:, LabelCol[col]], r[col], err_msg=f"{t} {col}")
        for col in ("EP", "PDMS"):
            np.testing.assert_allclose(lab[:, LabelCol[col]], r[col], atol=1e-3, err_msg=f"{t} {col}")


def test_bank_mining_and_gallery_on_navsim_token_scenes(pipeline_out: Path, tmp_path: Path) -> None:
    """Scene ids that are NAVSIM tokens (no <log>__<t0_ns>): the bank keeps each expert's t0 (what mining's
    same-drive exclusion reads), and the gallery groups scenes by their real log."""
    from bank.io import load_bank
    from pipeline.cli import main
    from pipeline.formats.negatives import NegativeTable
    from pipeline.mining import bank_handle
    from pipeline.stages.inspect import InspectConfig, _choose_scenes, _Scenes

    shards = pipeline_out / "shards"
    assert main(["build-bank", str(shards), "--out", str(tmp_path / "bank"), "--vocab-sizes", "4", "--split", "",
                 "--mirrored"]) == 0
    bank = load_bank(tmp_path / "bank")
    ds = SceneDataset(shards)
    t0 = {ds[i].obs.scene_id: ds[i].obs.t0_ns for i in range(len(ds))}
    meta_t0 = dict(zip(bank.meta["scene_id"].astype(str).tolist(), bank.meta["t0_ns"].tolist()))
    assert meta_t0 == t0 and len(bank.meta["t0_ns"]) == 2 * len(t0)  # experts and their mirrored copies
    assert np.array_equal(bank_handle(tmp_path / "bank", "ade").t0_ns, bank.meta["t0_ns"])
    assert main(["mine", str(shards), "--bank", str(tmp_path / "bank"), "--out", str(tmp_path / "neg"),
                 "--split", ""]) in (0, 1)
    table = NegativeTable(tmp_path / "neg")
    scenes = _Scenes(table)
    assert {scenes.log_t0(sid)[0] for sid in table.scene_ids} == {LOG}
    assert set(_choose_scenes(table, InspectConfig(max_scenes=3), scenes.log_t0)) <= set(t0)


@pytest.mark.parametrize("drop", [[0], [1], [0, 1]], ids=["ego_block_missing", "link_missing", "both"])
def test_route_correction_repairs_a_broken_route(fx: Path, drop: list[int]) -> None:
    """NAVSIM's route correction: an ego starting off-route is linked back by the backward BFS, a missing link
    between consecutive route roadblocks is inserted by the forward BFS; both give back the full route."""
    man = json.loads((fx / "manifest.json").read_text())
    data = load_nuplan_map(fx / "maps", man["location"]).read(None)
    pose = np.load(fx / "results" / f"{man['tokens'][0]}.npz", allow_pickle=False)["ego_state_rear_axle"]
    broken = [r for i, r in enumerate(man["route"]) if i not in drop]
    assert list(plan_route(data, pose, broken).roadblock_ids) == man["route"]
    with pytest.raises(ValueError, match="none of the route roadblocks"):
        plan_route(data, pose, ["999999"])
