"""The label stage: outputs, resume, identical results on the process and Ray backends, the CLI entry points."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.cli import main as pipe_main
from pipeline.formats.labels import LabelTable
from pipeline.pdm import LabelCol
from pipeline.stages.label import LabelStageConfig, load_trajectories, run_label
from tests.conftest import SHARED_DATA, make_straight_log, write_shard_dir


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("lab")
    write_shard_dir(root / "shards", [make_straight_log(log_id="a"), make_straight_log(log_id="b", speed_mps=4.0)])
    t = 0.5 * np.arange(1, 9)
    vocab = np.stack([np.stack([v * t, np.full(8, y), np.zeros(8)], -1) for v in (0.0, 4.0, 8.0, 12.0)
                      for y in (0.0, 3.5, 7.0)]).astype(np.float32)
    np.save(root / "vocab.npy", vocab)
    return root


def test_labels_written_resumable_and_looked_up(shard_dir, tmp_path):
    out = tmp_path / "labels"
    man = run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    assert man["counts"]["scenes"] == 8 and man["counts"]["candidates"] == 12
    assert man["columns"][: 7] == ["NC", "DAC", "DDC", "EP", "TTC", "C", "PDMS"]
    assert man["candidates_kind"] == "vocabulary" and LabelTable(out).kind == "vocabulary"
    files = sorted(out.rglob("*.npy"))
    before = {p: p.read_bytes() for p in files}
    table = LabelTable(out)
    sid = man["shards"][0]["scene_ids"][0]
    lab = table.vocab_labels(sid)
    assert lab.shape == (12, len(LabelCol))
    # moving to y = 7 m leaves the road (the drivable area ends at 5.25 m): DAC 0, hence PDMS 0. (The v = 0 entry
    # is not off-road: the tracker brakes from the ego's speed and never gets there.)
    assert np.all(lab[5::3, LabelCol.DAC] == 0) and np.all(lab[5::3, LabelCol.PDMS] == 0)
    assert np.all(lab[0::3, LabelCol.DAC] == 1)
    assert table.expert_labels(sid)[LabelCol.PDMS] > 0.5
    (out / "labels" / "train" / "a.done.json").unlink()
    run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    assert {p: p.read_bytes() for p in sorted(out.rglob("*.npy"))} == before


@pytest.mark.slow
def test_ray_backend_gives_identical_labels(shard_dir, tmp_path):
    pytest.importorskip("ray")
    a, b = tmp_path / "a", tmp_path / "b"
    run_label(shard_dir / "shards", shard_dir / "vocab.npy", a, LabelStageConfig(workers=2, backend="process"))
    run_label(shard_dir / "shards", shard_dir / "vocab.npy", b, LabelStageConfig(workers=1, backend="ray"))
    for p in sorted(a.rglob("*.npy")):
        assert p.read_bytes() == (b / p.relative_to(a)).read_bytes()


def test_bad_trajectory_files(tmp_path):
    np.save(tmp_path / "bad.npy", np.zeros((4, 8)))
    with pytest.raises(ValueError, match="K×T×3"):
        load_trajectories(tmp_path / "bad.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(ValueError, match="junk.npy"):
        load_trajectories(tmp_path / "junk.npy")
    with pytest.raises(FileNotFoundError):
        load_trajectories(tmp_path / "missing.npy")
    t = 0.5 * np.arange(1, 9)
    poses = np.stack([t, 0 * t, 0 * t], -1)[None]
    np.save(tmp_path / "deg.npy", poses + [0.0, 0.0, 45.0])  # headings in degrees
    with pytest.raises(ValueError, match=r"deg\.npy: headings reach 45 \(expected radians"):
        load_trajectories(tmp_path / "deg.npy")
    np.save(tmp_path / "int.npy", poses.astype(np.int64))
    with pytest.raises(ValueError, match="expected float poses"):
        load_trajectories(tmp_path / "int.npy")


def test_label_cli(shard_dir, tmp_path, capsys):
    rc = pipe_main(["label", str(shard_dir / "shards"), "--vocab", str(shard_dir / "vocab.npy"), "--out",
                    str(tmp_path / "l")])
    assert rc == 0
    assert json.loads((tmp_path / "l" / "manifest.json").read_text())["counts"]["shards_labelled"] == 2


def test_score_scene_cli_on_golden(tmp_path):
    scene = SHARED_DATA / "navsim_golden" / "straight_scene.npz"
    if not scene.exists():
        pytest.skip(f"{scene} not available")
    out = tmp_path / "o.npz"
    assert pipe_main(["score-scene", str(scene), "--out", str(out)]) == 0
    got = np.load(out)
    want = np.load(SHARED_DATA / "navsim_golden" / "straight_navsim_labels.npz")
    for k in ("nc", "dac", "ttc", "c"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    np.testing.assert_allclose(got["pdms"], want["pdms"], atol=1e-3)


def test_ego_choice_replaces_the_footprint_and_keys_the_units(shard_dir, tmp_path):
    from pipeline.formats.shard import iter_shard
    from pipeline.sources.av2 import AV2_EGO
    from pipeline.stages.label import with_ego
    from pipeline.types import PACIFICA

    scenes = list(iter_shard(sorted((shard_dir / "shards").rglob("*.tar"))[0]))[:2]
    fusion = [dataclasses.replace(s, ego_spec=AV2_EGO) for s in scenes]
    assert with_ego(fusion, "log") == fusion  # the logged vehicle, unchanged
    assert all(s.ego_spec == PACIFICA for s in with_ego(fusion, "pacifica"))  # NAVSIM-identical
    with pytest.raises(ValueError, match="ego"):
        with_ego(fusion, "truck")
    with pytest.raises(ValueError):
        LabelStageConfig(ego="truck")
    out = tmp_path / "l"
    run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    man = run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig(ego="pacifica"))
    assert man["config"]["ego"] == "pacifica"
    assert man["counts"]["shards_labelled"] == 2 and all(e["ego"] == "pacifica" for e in man["shards"])
    rc = pipe_main(["label", str(shard_dir / "shards"), "--vocab", str(shard_dir / "vocab.npy"), "--out",
                    str(tmp_path / "c"), "--ego", "pacifica"])
    assert rc == 0 and json.loads((tmp_path / "c" / "manifest.json").read_text())["config"]["ego"] == "pacifica"


def test_a_new_labeler_version_relabels_instead_of_resuming(shard_dir, tmp_path, monkeypatch):
    """Labels made by an older labeler are recomputed: the labeler version keys every unit."""
    import pipeline.stages.label as label_stage
    from pipeline.pdm.labels import LABELER_VERSION

    out = tmp_path / "labels"

    def keys() -> list[str]:
        return [json.loads(p.read_text())["key"] for p in sorted(out.rglob("*.done.json"))]

    man = run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    assert man["labeler_version"] == LABELER_VERSION
    first = keys()
    run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    assert keys() == first  # resumed
    monkeypatch.setattr(label_stage, "LABELER_VERSION", LABELER_VERSION + 1)
    newer = run_label(shard_dir / "shards", shard_dir / "vocab.npy", out, LabelStageConfig())
    assert newer["labeler_version"] == LABELER_VERSION + 1
    assert len(keys()) == 2 and not set(keys()) & set(first)  # every shard relabelled under a new key


def test_references_planned_by_convert_give_the_same_labels(tmp_path):
    """convert stores each scene's PDM-Closed reference (v1, the scene's footprint); label reuses it and writes the
    same bytes as planning it itself, also where it must plan anyway (v2, another footprint)."""
    from pipeline.formats.shard import iter_shard
    from pipeline.pdm.score import build_context, reference_key, score

    logs = tmp_path / "logs"
    assert pipe_main(["synth", "--out", str(logs), "--logs", "2", "--duration-s", "8", "--image-width", "64",
                      "--image-height", "32", "--scenarios", "stop_behind,junction_straight"]) == 0
    for name, flag in (("cached", []), ("planned", ["--no-pdm-reference"])):
        assert pipe_main(["convert", str(logs), "--out", str(tmp_path / name), *flag]) == 0
    cached = [s for p in sorted((tmp_path / "cached").rglob("*.tar")) for s in iter_shard(p)]
    planned = [s for p in sorted((tmp_path / "planned").rglob("*.tar")) for s in iter_shard(p)]
    assert cached and all(s.world.reference_poses.shape == (41, 3) for s in cached)
    assert all(str(s.world.reference_key) == reference_key(s.world, s.ego_spec, "v1") for s in cached)
    assert all(s.world.reference_poses.shape == (0, 3) for s in planned)
    vocab = tmp_path / "vocab.npy"
    np.save(vocab, np.stack([s.expert_future for s in planned[::3]]).astype(np.float32))
    cands = np.load(vocab).astype(np.float64)
    for a, b in zip(cached, planned):  # every float64 bit (the stage stores float32)
        assert np.array_equal(score(build_context(a.world, ego=a.ego_spec), cands).matrix(np.float64),
                              score(build_context(b.world, ego=b.ego_spec), cands).matrix(np.float64), equal_nan=True)
    for extra in ([], ["--mode", "v2"], ["--ego", "pacifica"]):
        got = {}
        for name in ("cached", "planned"):
            out = tmp_path / f"labels_{name}_{len(extra)}{''.join(extra)}"
            assert pipe_main(["label", str(tmp_path / name), "--vocab", str(vocab), "--out", str(out), *extra]) == 0
            got[name] = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*.npy"))}
        assert got["cached"] and got["cached"] == got["planned"], extra


def test_a_damaged_stored_reference_is_refused_naming_the_field(tmp_path):
    from pipeline.formats.shard import ShardError, decode_scene, encode_scene
    from pipeline.pdm.score import with_reference
    from pipeline.scenes import cut_scenes
    from tests.conftest import make_straight_log

    scene = cut_scenes(make_straight_log(log_id="a"))[0][0]
    scene = dataclasses.replace(scene, world=with_reference(scene.world, scene.ego_spec))
    bad = dataclasses.replace(scene, world=dataclasses.replace(scene.world,
                                                               reference_poses=scene.world.reference_poses[:5]))
    with pytest.raises((ShardError, ValueError), match="reference_poses"):
        decode_scene(encode_scene(bad), "x.tar:0")
    nan = scene.world.reference_poses.copy()
    nan[3, 1] = np.nan
    bad = dataclasses.replace(scene, world=dataclasses.replace(scene.world, reference_poses=nan))
    with pytest.raises((ShardError, ValueError), match="reference_poses"):
        decode_scene(encode_scene(bad), "x.tar:0")
    # a scene edited after planning (an agent moved) never reuses the stale reference: it is planned again
    from pipeline.pdm.score import build_context

    states = scene.world.agent_states.copy()
    states[:, :, 0] += 0.5
    edited = dataclasses.replace(scene.world, agent_states=states)
    fresh = with_reference(edited, scene.ego_spec)
    assert str(fresh.reference_key) != str(scene.world.reference_key)
    np.testing.assert_array_equal(build_context(edited, ego=scene.ego_spec).pending_reference.poses[0],
                                  fresh.reference_poses)
