"""The labeler reproduces NAVSIM v1.1's own labels on the golden scene (exact for discrete factors)."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.pdm import LabelCol, build_context, score, score_scene_file
from pipeline.types import PlainScene

GOLDEN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "navsim_golden"
SCENE = GOLDEN / "straight_scene.npz"
LABELS = GOLDEN / "straight_navsim_labels.npz"

pytestmark = pytest.mark.skipif(not SCENE.exists() or not LABELS.exists(),
                                reason=f"golden NAVSIM data not found at {GOLDEN}")


@pytest.fixture(scope="module")
def golden():
    with np.load(SCENE, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    with np.load(LABELS, allow_pickle=False) as z:
        expected = {k: z[k] for k in z.files}
    return arrays, expected


@pytest.fixture(scope="module")
def labels(golden):
    arrays, _ = golden
    ctx = build_context(PlainScene.from_arrays(arrays), reference_poses=arrays["ref_poses"],
                        reference_times_s=arrays["ref_times"])
    return ctx, score(ctx, arrays["candidates"])


@pytest.mark.parametrize("key", ["nc", "dac", "ddc", "ttc", "c", "collision_step", "ttc_step"])
def test_discrete_labels_exact(labels, golden, key):
    _, lab = labels
    got, want = getattr(lab, key), golden[1][key]
    bad = np.nonzero(got != want)[0]
    assert bad.size == 0, f"{key}: {bad.size} mismatches, first {bad[:10]}: got {got[bad[:10]]} want {want[bad[:10]]}"


@pytest.mark.parametrize("key", ["ep", "pdms", "progress_raw_m"])
def test_continuous_labels_close(labels, golden, key):
    _, lab = labels
    np.testing.assert_allclose(getattr(lab, key), golden[1][key], atol=1e-3, rtol=0)


def test_reference_scores(labels, golden):
    ctx, _ = labels
    exp = golden[1]
    ref = ctx.reference
    assert ref.source == "given"
    assert abs(ref.raw_progress_m - float(exp["ref_progress_raw_m"])) < 1e-3
    for k in ("nc", "dac", "ddc", "ttc", "c"):
        assert ref.labels[k] == float(exp[f"ref_{k}"]), k


def test_worked_cases(labels):
    """The README's worked cases, as a readable cross-check of the arrays above."""
    ctx, lab = labels
    tok = list(ctx.agent_tokens)
    assert lab.nc[196] == 0 and lab.collision_step[196] == 35 and tok[lab.collision_agent[196]] == "parked"
    assert lab.dac[248] == 0 and lab.dac_step[248] == 21
    assert lab.nc[120] == 0 and lab.collision_step[120] == 39 and lab.ttc[120] == 0 and lab.ttc_step[120] == 30
    assert lab.nc[70] == 0.5 and tok[lab.collision_agent[70]] == "cone"
    assert lab.pdms[119] == pytest.approx(1.0)
    accel = np.array([-7, -5, -4, -3, -2, -1.5, -1, -0.5, 0, 0.5, 1, 1.5, 2, 2.5, 3, 4])
    fails = (accel == -7) | (accel >= 2.5)
    assert np.array_equal(lab.c.reshape(16, 16) == 0, np.broadcast_to(fails, (16, 16)))


def test_matrix_columns(labels):
    _, lab = labels
    m = lab.matrix(np.float64)
    assert m.shape == (256, len(LabelCol))
    np.testing.assert_array_equal(m[:, LabelCol.NC], lab.nc)
    np.testing.assert_array_equal(m[:, LabelCol.PDMS], lab.pdms)
    assert np.isnan(m[:, LabelCol.LK]).all()  # v2 extras are NaN in v1 mode


def test_score_scene_file_roundtrip(tmp_path, golden):
    out = tmp_path / "labels.npz"
    lab = score_scene_file(SCENE, None, "v1", out)
    with np.load(out) as z:
        for k in ("nc", "dac", "ddc", "ep", "ttc", "c", "pdms", "progress_raw_m", "collision_step", "ttc_step"):
            np.testing.assert_array_equal(z[k], getattr(lab, k))
        np.testing.assert_array_equal(z["nc"], golden[1]["nc"])


def test_invariance_under_rigid_motion(golden, labels):
    """Rotating and translating the whole scene (map, agents, ego, reference) leaves every label unchanged."""
    arrays, _ = golden
    _, base = labels
    yaw, shift = 1.1, np.array([-5123.25, 20871.5])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])

    def tf(xy):
        return xy @ rot.T + shift

    a = dict(arrays)
    a["ego"] = arrays["ego"].copy()
    a["ego"][:2] = tf(arrays["ego"][:2])
    a["ego"][2] += yaw
    st = arrays["agent_states"].copy()
    st[..., 0:2] = tf(st[..., 0:2])
    st[..., 2] += yaw
    st[..., 5:7] = st[..., 5:7] @ rot.T
    a["agent_states"] = st
    a["map_poly_xy"] = tf(arrays["map_poly_xy"])
    cl = arrays["centerline"].copy()
    cl[:, :2] = tf(cl[:, :2])
    cl[:, 2] += yaw
    a["centerline"] = cl
    rp = arrays["ref_poses"].copy()
    rp[:, :2] = tf(rp[:, :2])
    rp[:, 2] += yaw
    ctx = build_context(PlainScene.from_arrays(a), reference_poses=rp, reference_times_s=arrays["ref_times"])
    lab = score(ctx, arrays["candidates"])
    for k in ("nc", "dac", "ddc", "ttc", "c", "collision_step", "ttc_step", "dac_step", "collision_agent"):
        np.testing.assert_array_equal(getattr(lab, k), getattr(base, k), err_msg=k)
    np.testing.assert_allclose(lab.ep, base.ep, atol=1e-9)
    np.testing.assert_allclose(lab.pdms, base.pdms, atol=1e-9)
