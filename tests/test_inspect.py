"""Inspection of mined negatives: BEV pictures, the gallery and charts, the MCAP export; Argoverse end to end."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.formats.negatives import NegativeTable
from pipeline.mining import MineConfig
from pipeline.render.bev import EXPERT_BGR, FAILURE_BGR, Trajectory, default_view, ego_box_xy, render_bev
from pipeline.scenes import cut_scenes
from pipeline.stages.inspect import InspectConfig, run_inspect, summarise
from pipeline.stages.mine import run_mine
from tests.test_mine import make_bank, make_log, shard_dir, shifted

AV2_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "av2"


@pytest.fixture(scope="module")
def mined(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    shards, scenes = shard_dir(root / "shards", [make_log("parked")])
    bank = make_bank(root / "bank", [shifted(0.3), shifted(-0.8), shifted(-1.5), shifted(-0.6)])
    run_mine(shards, bank, root / "neg", MineConfig(perturb=False))
    return root, scenes


def test_render_bev_draws_trajectories_and_footprints():
    scene = cut_scenes(make_log())[0][0]
    empty = render_bev(scene, [], size_px=400, range_m=60.0, legend=False)
    assert empty.shape == (400, 400, 3) and empty.dtype == np.uint8
    assert len(np.unique(empty.reshape(-1, 3), axis=0)) > 5  # map, agents, ego are drawn
    neg = shifted(-0.8)
    drawn = render_bev(scene, [(scene.expert_future, EXPERT_BGR, "expert", True),
                               Trajectory(neg, FAILURE_BGR["collision"], "collision")],
                       size_px=400, range_m=60.0, legend=False, highlight_agent=0,
                       footprint_at=[(neg[3], FAILURE_BGR["collision"])])
    diff = np.any(drawn != empty, axis=-1)
    assert diff.sum() > 300
    # the changed pixels are where the trajectories go: around the expert's end point, 32 m ahead
    view = default_view(400, 60.0)
    u, v = np.round(view.pixel_from_scene(np.array([24.0, -0.8]))).astype(int)
    assert diff[v - 4:v + 5, u - 4:u + 5].any()
    # and nowhere far to the left of the road (y = +20 m)
    u2, _ = np.round(view.pixel_from_scene(np.array([24.0, 20.0]))).astype(int)
    assert not diff[:, : u2].any()
    # the collision colour appears (the red negative is drawn)
    assert np.any(np.all(drawn == np.array(FAILURE_BGR["collision"], np.uint8), axis=-1))


def test_ego_box_is_centred_ahead_of_rear_axle():
    from pipeline.types import PACIFICA

    box = ego_box_xy(np.array([0.0, 0.0, 0.0]), PACIFICA)
    np.testing.assert_allclose(box.mean(axis=0), [PACIFICA.rear_axle_to_center_m, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.ptp(box, axis=0), [PACIFICA.length_m, PACIFICA.width_m], atol=1e-12)


def test_inspect_single_scene_png(mined, tmp_path):
    root, scenes = mined
    sid = scenes[0].obs.scene_id
    out = run_inspect(root / "neg", tmp_path / "one", InspectConfig(size_px=400), scene=sid)
    img = cv2.imread(out["files"][0])
    assert img is not None and img.shape[0] == 400 and img.shape[1] > 400  # BEV (cropped) + side panel
    assert out["negatives"] >= 1
    html = (tmp_path / "one" / f"{sid}.html").read_text()
    assert "collision" in html and "parked" in html
    # the side panel is not blank (camera frames + table)
    panel = img[:, 400:]
    assert np.count_nonzero(panel.std(axis=-1) > 0) + len(np.unique(panel.reshape(-1, 3), axis=0)) > 100
    with pytest.raises(ValueError, match="missing__1"):
        run_inspect(root / "neg", tmp_path / "x", InspectConfig(), scene="missing__1")


def test_inspect_gallery_and_summary(mined, tmp_path, capsys):
    root, scenes = mined
    res = run_inspect(root / "neg", tmp_path / "g", InspectConfig(size_px=300, max_scenes=3))
    g = tmp_path / "g"
    index = (g / "index.html").read_text()
    assert index.count("<div class='c'>") == 3
    for name in ("failure_kinds", "distance_to_expert", "negatives_per_scene"):
        chart = cv2.imread(str(g / "charts" / f"{name}.png"))
        assert chart is not None and chart.std() > 5
    thumbs = sorted((g / "thumbs").glob("*.jpg"))
    assert len(thumbs) == 3 and all(p.stat().st_size > 1000 for p in thumbs)
    th = cv2.imread(str(thumbs[0]))
    assert th.shape[0] == 320 and 0.6 * 320 - 1 <= th.shape[1] <= 320  # the BEV alone, not the whole picture shrunk
    assert index.count("<table class=s>") == 3 and "PDMS" in index  # the factor table as HTML text
    assert index.count("MCAP</a>") == 3 and len(list((g / "mcap").glob("*.mcap"))) == 3
    page = next((g / "scenes").glob("*.html")).read_text()
    assert "../mcap/" in page and "../index.html" in page
    assert len(list((g / "scenes").glob("*.png"))) == 3
    printed = capsys.readouterr().out
    assert "collision" in printed and "scenes with >= 1 negative" in printed
    table = NegativeTable(root / "neg")
    summ = summarise(table)
    assert res["summary"]["negatives"] == summ["negatives"] == table.manifest["counts"]["negatives"]


def test_inspect_mcap(mined, tmp_path):
    from mcap.reader import make_reader

    root, scenes = mined
    sid = scenes[0].obs.scene_id
    out = run_inspect(root / "neg", tmp_path / "m", InspectConfig(format="mcap"), scene=sid)
    with open(out["files"][0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    assert {"/planning/expert", "/planning/negatives", "/markers/annotations", "/map/drivable_area", "/map/lanes",
            "/tf"} <= topics
    # /tf: 1.5 s of history (the input camera frames), the expert's 4 s, then extrapolated to the last agent frame
    assert counts["/markers/annotations"] == 51 and counts["/tf"] == 16 + 40 + 10 and counts["/markers/ego"] == 1
    from mcap_protobuf.decoder import DecoderFactory

    with open(out["files"][0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        negs = [m for _, ch, _, m in reader.iter_decoded_messages(topics=["/planning/negatives"])]
    assert len(negs[0].entities) == out["negatives"] >= 1


# ------------------------------------------------------------------------------------------------ what the labels saw


def _hand_built(kind: str, offset_m: float = -0.8, agent_id: str = "parked", legacy: bool = False):
    """The parked-car scene with one candidate scored by the labeler, as a negatives record of ``kind``
    (``collision``: the labeler's collision step and agent; ``ttc``: its TTC step and agent, as mining stores;
    ``legacy``: no agent, as negatives mined before the labeler reported TTC agents)."""
    from pipeline.pdm import LabelCol, build_context, score

    scene = cut_scenes(make_log())[0][0]
    cand = shifted(offset_m)
    ctx = build_context(scene.world, ego=scene.ego_spec)
    lab = score(ctx, np.stack([cand, scene.expert_future.astype(np.float64)]))
    m = lab.matrix(np.float32)
    step = float(lab.collision_step[0] if kind == "collision" else lab.ttc_step[0])
    assert np.isfinite(step)
    agent = -1 if legacy else int(lab.collision_agent[0] if kind == "collision" else lab.ttc_agent[0])
    rec = {"poses": cand[None].astype(np.float32), "labels": m[:1], "dist_m": np.array([0.5], np.float32),
           "failure": np.array([kind]), "failure_mask": np.zeros(1, np.int8),
           "first_failure_s": np.array([0.1 * step], np.float32), "agent_index": np.array([agent], np.int32),
           "agent_id": np.array([agent_id if agent >= 0 else ""]), "source": np.array(["bank"]),
           "bank_index": np.array([7]), "bank_kind": np.zeros(1, np.int8),
           "perturb_params": np.array([[0.0, 1.0, 0.0]], np.float32), "expert_labels": m[1],
           "bank_candidates": np.int32(1), "perturb_candidates": np.int32(0)}
    return scene, rec, [c.name for c in LabelCol], int(step)


def _agent_box(scene, agent: int, frame: int) -> np.ndarray:
    from pipeline.render.bev import box_corners_xy
    from pipeline.types import SceneAgentCol as C

    s = np.asarray(scene.world.agent_states, np.float64)[frame, agent]
    return box_corners_xy(s[[C.CX, C.CY]], np.array(s[C.YAW]), np.array(s[C.LENGTH]), np.array(s[C.WIDTH]))


def test_collision_footprint_is_the_simulated_ego_and_overlaps_the_agent():
    """The drawn failure footprint is where the labels measured the collision: the LQR-tracked ego at the collision
    step overlaps the colliding agent; the raw candidate pose is drawn faint beside it."""
    from pipeline.render.inspection import _failure_poses, analyse_failures, boxes_overlap, render_scene_parts

    scene, rec, columns, step = _hand_built("collision")
    fail = analyse_failures(scene, rec)
    assert fail.step[0] == step and fail.agent[0] == 0 and not fail.inferred[0] and fail.agent_id == ("parked",)
    drawn = _failure_poses(rec, fail)
    solid = [p for p, _, style in drawn if style == "solid"]
    faint = [p for p, _, style in drawn if style == "faint"]
    assert len(solid) == len(faint) == 1
    np.testing.assert_allclose(solid[0], fail.states[0, step, :3])
    agent = _agent_box(scene, 0, step)
    assert boxes_overlap(ego_box_xy(solid[0], scene.ego_spec), agent)
    assert not np.allclose(solid[0][:2], faint[0][:2], atol=0.05)  # the raw candidate is elsewhere
    # in the picture: the collision colour lies inside the agent's box at the collision step
    bev, _ = render_scene_parts(scene, rec, columns, size_px=600, range_m=40.0, with_camera=False, fail=fail)
    from pipeline.render.inspection import _content_view

    view = _content_view(scene, rec, fail, 600, 40.0)
    mask = np.zeros(bev.shape[:2], np.uint8)
    cv2.fillPoly(mask, [np.round(view.pixel_from_scene(agent)).astype(np.int32)], 1)
    red = np.all(bev == np.array(FAILURE_BGR["collision"], np.uint8), axis=-1)
    assert np.count_nonzero(red & (mask > 0)) > 3


def test_ttc_negative_names_its_agent(tmp_path):
    """The labeler reports the agent of a TTC violation; mining stores it and the picture names and outlines it,
    with the frame of the projected-box contact."""
    from pipeline.render.bev import HIGHLIGHT_BGR
    from pipeline.render.inspection import analyse_failures, render_scene_parts, table_rows

    scene, rec, columns, step = _hand_built("ttc", offset_m=-0.7)
    assert rec["agent_index"][0] == 0  # the labeler's ttc_agent
    fail = analyse_failures(scene, rec)
    assert fail.agent[0] == 0 and not fail.inferred[0] and fail.agent_id == ("parked",)
    assert step <= fail.agent_frame[0] <= step + 9
    assert table_rows(rec, columns, fail)[1]["agent"] == "parked"
    bev, _ = render_scene_parts(scene, rec, columns, size_px=400, range_m=40.0, with_camera=False, fail=fail)
    assert np.any(np.all(bev == np.array(HIGHLIGHT_BGR, np.uint8), axis=-1))  # outlined


def test_legacy_ttc_negative_infers_its_agent(tmp_path):
    """A TTC negative mined before the labeler reported TTC agents names the agent found at the TTC step, marked
    inferred."""
    from pipeline.render.inspection import analyse_failures, scene_page, table_rows

    scene, rec, columns, step = _hand_built("ttc", offset_m=-0.7, legacy=True)
    fail = analyse_failures(scene, rec)
    assert fail.agent[0] == 0 and fail.inferred[0] and fail.agent_id == ("parked",)
    assert step <= fail.agent_frame[0] <= step + 9
    rows = table_rows(rec, columns, fail)
    assert rows[1]["agent"] == "parked (inferred)"
    assert table_rows(rec, columns, fail, short_agents=True)[1]["agent"] == "a*"
    assert "parked (inferred)" in scene_page(scene.scene_id, "x.png", rows)
    from pipeline.render.bev import HIGHLIGHT_BGR
    from pipeline.render.inspection import render_scene_parts

    bev, _ = render_scene_parts(scene, rec, columns, size_px=400, range_m=40.0, with_camera=False, fail=fail)
    assert np.any(np.all(bev == np.array(HIGHLIGHT_BGR, np.uint8), axis=-1))  # outlined


def test_full_track_ids_and_distinct_highlight():
    from pipeline.render.bev import _AGENT_BGR, HIGHLIGHT_BGR, scene_legend
    from pipeline.render.inspection import analyse_failures, table_rows

    long_id = "591c1c70-2f3e-3a6f-8a1b-5e0c2d9f7a41"
    scene, rec, columns, _ = _hand_built("collision", agent_id=long_id)
    rows = table_rows(rec, columns, analyse_failures(scene, rec))
    assert rows[1]["agent"] == long_id  # never cut
    assert HIGHLIGHT_BGR not in _AGENT_BGR.values() and HIGHLIGHT_BGR not in FAILURE_BGR.values()
    names = [t for _, t, _ in scene_legend(scene, highlight=True)]
    for want in ("ego at t0", "vehicle at t0", "agents at 1, 2, 3, 4 s", "involved agent", "crosswalk",
                 "lane edges", "lane centerlines", "route centerline"):
        assert any(want in n for n in names), want


def test_fit_view_crops_to_content_and_keeps_the_ego():
    from pipeline.render.bev import fit_view

    v = fit_view(np.array([[0.0, 0.0], [10.0, 2.0]]), 400, 60.0, min_range_m=20.0, margin_m=2.0)
    assert v.range_m == 20.0 and v.center_xy_m == (5.0, 1.0)
    wide = fit_view(np.array([[-2.0, 0.0], [90.0, 0.0]]), 400, 60.0, margin_m=3.0,
                    keep_xy=np.array([[-2.0, -1.0], [3.0, 1.0]]))
    assert wide.range_m == 60.0 and wide.center_xy_m[0] - 30.0 <= -5.0  # the ego box + margin stays inside
    narrow = fit_view(np.array([[0.0, -1.0], [40.0, 1.0]]), 400, 60.0, margin_m=2.0, min_aspect=0.6)
    assert narrow.range_m == 44.0 and narrow.width_px == 240  # a straight road: narrower than tall, not empty
    scene = cut_scenes(make_log())[0][0]
    assert render_bev(scene, [], view=narrow, legend=False).shape == (400, 240, 3)


def test_gallery_scene_choice_spreads_over_logs_and_time():
    from pipeline.stages.inspect import _log_order, _round_robin, _spread_order

    order = _spread_order(list(range(9)))
    assert order[0] == 4 and set(order[:3]) == {4, 0, 8}
    assert _round_robin([["a1", "a2", "a3"], ["b1"]]) == ["a1", "b1", "a2", "a3"]
    sid = [f"log__{t}" for t in range(10)]  # t0s 0..9; kinds: collision at 0-5, ttc at 6-9
    got = _log_order({"collision": sid[:6], "ttc": sid[6:]}, 4)
    assert got[0] == "log__3" and got[1] == "log__9"  # kinds alternate, the second far in time from the first
    assert len(got) == 4 and len(set(got)) == 4 and not {"log__2", "log__4"} & set(got[:3])


# ------------------------------------------------------------------------------------------------ Argoverse


def _av2_available() -> None:
    if not AV2_DIR.exists():
        pytest.skip(f"shared data {AV2_DIR} not available")
    if importlib.util.find_spec("pyarrow") is None:
        pytest.skip("pyarrow (the optional 'av2' extra) is not installed")


@pytest.mark.slow
def test_mine_argoverse_logs(tmp_path):
    """Both AV2 logs: cut scenes (rendered camera), bank = their experts + mirrored/perturbed copies, mine, inspect."""
    _av2_available()
    from pipeline.sources.av2 import import_av2_log

    if importlib.util.find_spec("pipeline.render") is None:
        pytest.skip("pipeline.render (the camera renderer needed for scenes of camera-less AV2 logs) is missing")
    logs = [import_av2_log(d, render_camera=True) for d in sorted(AV2_DIR.iterdir()) if d.is_dir()]
    summ = mine_av2(logs, tmp_path, stride_s=1.0)  # every other t0 keeps the test short
    assert summ["scenes"] > 10
    assert summ["fraction_with_negatives"] > 0.5  # the issue: negatives in most scenes
    assert sum(summ["per_kind"].values()) == summ["negatives"]
    # the gallery spreads over both logs, and every TTC negative names the agent the labeler reported
    index = (tmp_path / "gallery" / "index.html").read_text()
    assert all(d.name in index for d in AV2_DIR.iterdir() if d.is_dir())
    from pipeline.render.inspection import analyse_failures
    from pipeline.stages.inspect import _Scenes

    table = NegativeTable(tmp_path / "neg")
    scenes = _Scenes(table)
    ttc = named = 0
    for sid in table.scene_ids:
        rec = table.record(sid)
        if (rec["failure"] == "ttc").any():
            fail = analyse_failures(scenes.get(sid), rec)
            is_ttc = rec["failure"] == "ttc"
            ttc += int(is_ttc.sum())
            named += int(np.sum((rec["agent_index"][is_ttc] >= 0) & ~fail.inferred[is_ttc]))
    assert ttc > 0 and named == ttc


def mine_av2(logs, root: Path, cfg: MineConfig | None = None, inspect_scenes: int = 4, stride_s: float = 0.5
             ) -> dict:
    """Shards from ``logs``, a bank of their experts (+ mirrored, lateral and heading copies), mine, gallery."""
    from bank.augment import augment_experts
    from bank.io import write_bank
    from bank.schema import SourceKind
    from pipeline.formats.shard import iter_shard

    shards, _ = shard_dir(root / "shards", logs, stride_s)
    scenes = [s for p in sorted((root / "shards/shards/train").glob("*.tar")) for s in iter_shard(p)]
    p10 = np.stack([s.expert_future_10hz for s in scenes]).astype(np.float64)
    meta = {"log_id": np.array([s.obs.log_id for s in scenes]), "scene_id": np.array([s.scene_id for s in scenes]),
            "speed_mps": np.array([float(s.obs.ego_status[0]) for s in scenes], np.float32),
            "command": np.array([s.obs.driving_command for s in scenes], np.int8),
            "kind": np.full(len(scenes), int(SourceKind.EXPERT), np.int8), "param": np.zeros(len(scenes), np.float32)}
    p2, p10a, meta_a = augment_experts(p10, meta, mirrored=True, lateral_offsets_m=(-1.5, -0.75, 0.75, 1.5),
                                       longitudinal_scales=(0.8, 1.2), heading_offsets_rad=(-0.05, 0.05))
    write_bank(root / "bank", p2, p10a, meta_a)
    man = run_mine(shards, root / "bank", root / "neg", cfg or MineConfig())
    run_inspect(root / "neg", root / "gallery", InspectConfig(max_scenes=inspect_scenes))
    return summarise(NegativeTable(root / "neg")) | {"manifest": man}
