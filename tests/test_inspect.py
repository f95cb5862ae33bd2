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
    assert img is not None and img.shape[0] == 400 and img.shape[1] > 400  # BEV + side panel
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
    assert counts["/markers/annotations"] == 51 and counts["/tf"] == 41
    from mcap_protobuf.decoder import DecoderFactory

    with open(out["files"][0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        negs = [m for _, ch, _, m in reader.iter_decoded_messages(topics=["/planning/negatives"])]
    assert len(negs[0].entities) == out["negatives"] >= 1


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
