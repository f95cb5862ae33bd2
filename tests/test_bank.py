"""Tests for bank/: file round trip and errors, augmentation geometry, exact retrieval, k-means and coverage."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bank import augment, kmeans, retrieval, schema
from bank.io import BankFormatError, load_bank, load_vocab, write_bank, write_vocab
from bank.kmeans import build_vocabulary, coverage
from bank.retrieval import DISTANCES, Retriever, pairwise_distance
from bank.schema import SourceKind, TrajCol


def kinematic(n: int, rng: np.random.Generator, steps: int = 40, dt_s: float = 0.1,
              stationary_frac: float = 0.1) -> np.ndarray:
    """(n, steps, 3) smooth rear-axle trajectories from t0 (speed, acceleration, yaw rate per trajectory)."""
    v0 = rng.uniform(0, 15, n) * (rng.random(n) >= stationary_frac)
    acc = rng.normal(0, 1, n) * (v0 > 0)
    w = rng.normal(0, 0.15, n) * (v0 > 0)
    t = np.arange(1, steps + 1) * dt_s
    speed = np.maximum(v0[:, None] + acc[:, None] * t, 0.0)
    yaw = w[:, None] * t
    x = np.cumsum(speed * np.cos(yaw) * dt_s, axis=1)
    y = np.cumsum(speed * np.sin(yaw) * dt_s, axis=1)
    return np.stack([x, y, yaw], axis=-1).astype(np.float32)


def make_meta(n: int) -> dict[str, np.ndarray]:
    return {
        "log_id": np.array([f"log{i % 3}" for i in range(n)]),
        "scene_id": np.array([f"scene_{i:04d}" for i in range(n)]),
        "speed_mps": np.linspace(0, 10, n).astype(np.float32),
        "command": (np.arange(n) % 4).astype(np.int8),
        "kind": np.zeros(n, np.int8),
        "param": np.zeros(n, np.float32),
    }


# ----------------------------------------------------------------------------------------------------------- schema


def test_schema_matches_pipeline_enums():
    from pipeline.types import FUTURE_POSES, FUTURE_STEPS_10HZ, DrivingCommand, PoseCol

    assert {c.name: int(c) for c in schema.Command} == {c.name: int(c) for c in DrivingCommand}
    assert {c.name: int(c) for c in TrajCol} == {c.name: int(c) for c in PoseCol}
    assert (schema.POSES_2HZ, schema.POSES_10HZ) == (FUTURE_POSES, FUTURE_STEPS_10HZ)
    assert schema.vocab_filename(4096) == "vocab_4096.npy"


# --------------------------------------------------------------------------------------------------------------- io


def test_write_load_round_trip_is_byte_identical_and_mmapped(tmp_path):
    rng = np.random.default_rng(0)
    p10 = kinematic(50, rng)
    p2 = augment.resample_10hz_to_2hz(p10)
    meta = make_meta(50)
    meta["extra_int"] = np.arange(50)
    info = {"seed": 3, "split": "train", "np_scalar": np.float32(1.5)}
    write_bank(tmp_path / "a", p2, p10, meta, info)
    write_bank(tmp_path / "b", p2, p10, meta, info)
    for name in (schema.POSES_FILE, schema.POSES_10HZ_FILE, schema.META_FILE, schema.INFO_FILE):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert not list((tmp_path / "a").glob(".*tmp")), "temporary files left behind"

    bank = load_bank(tmp_path / "a", verify=True)
    assert isinstance(bank.poses, np.memmap) and isinstance(bank.poses_10hz, np.memmap)
    assert not bank.poses.flags.writeable
    assert len(bank) == 50
    np.testing.assert_array_equal(bank.poses, p2)
    np.testing.assert_array_equal(bank.poses_10hz, p10)
    assert bank.meta["log_id"].dtype.kind == "U" and bank.meta["log_id"][4] == "log1"
    assert bank.meta["command"].dtype == np.int8 and bank.meta["speed_mps"].dtype == np.float32
    np.testing.assert_array_equal(bank.meta["extra_int"], np.arange(50))
    assert bank.info["bank_version"] == schema.BANK_VERSION and bank.info["info"]["np_scalar"] == 1.5

    # Rewriting the same directory keeps the bytes; load without mmap gives plain arrays.
    before = (tmp_path / "a" / schema.META_FILE).read_bytes()
    write_bank(tmp_path / "a", p2, p10, meta, info)
    assert (tmp_path / "a" / schema.META_FILE).read_bytes() == before
    assert not isinstance(load_bank(tmp_path / "a", mmap=False).poses, np.memmap)


def test_write_bank_rejects_bad_input(tmp_path):
    p10 = kinematic(4, np.random.default_rng(1))
    p2 = augment.resample_10hz_to_2hz(p10)
    meta = make_meta(4)
    with pytest.raises(ValueError, match=r"poses: expected shape \(N, 8, 3\)"):
        write_bank(tmp_path, p10, p10, meta)
    with pytest.raises(ValueError, match="poses has 4 entries but poses_10hz has 3"):
        write_bank(tmp_path, p2, p10[:3], meta)
    with pytest.raises(ValueError, match="missing metadata field"):
        write_bank(tmp_path, p2, p10, {k: v for k, v in meta.items() if k != "scene_id"})
    with pytest.raises(ValueError, match="'speed_mps' has shape"):
        write_bank(tmp_path, p2, p10, {**meta, "speed_mps": np.zeros(5)})
    with pytest.raises(ValueError, match="'log_id' must hold strings"):
        write_bank(tmp_path, p2, p10, {**meta, "log_id": np.arange(4)})
    bad = p2.copy()
    bad[2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite pose in entry 2"):
        write_bank(tmp_path, bad, p10, meta)
    assert not (tmp_path / schema.INFO_FILE).exists()


def test_load_bank_errors_name_the_file(tmp_path):
    p10 = kinematic(6, np.random.default_rng(2))
    write_bank(tmp_path, augment.resample_10hz_to_2hz(p10), p10, make_meta(6), {})
    with pytest.raises(BankFormatError, match="bank.json: missing"):
        load_bank(tmp_path / "nope")

    # Corrupt the 2 Hz file: truncation is caught by np.load or the shape check, with the path in the message.
    good = (tmp_path / schema.POSES_FILE).read_bytes()
    (tmp_path / schema.POSES_FILE).write_bytes(good[:100])
    with pytest.raises(BankFormatError, match="bank.npy"):
        load_bank(tmp_path)
    (tmp_path / schema.POSES_FILE).write_bytes(good[:-4] + b"\0\0\0\1")  # same size, different content
    load_bank(tmp_path, verify=False)  # shapes still fine ...
    with pytest.raises(BankFormatError, match="bank.npy: sha256 does not match"):
        load_bank(tmp_path)  # ... but verification (the default) catches the changed .npy behind its .json
    (tmp_path / schema.POSES_FILE).write_bytes(good)

    good_meta = (tmp_path / schema.META_FILE).read_bytes()
    (tmp_path / schema.META_FILE).write_bytes(b"not a zip")
    with pytest.raises(BankFormatError, match="bank_meta.npz"):
        load_bank(tmp_path)
    (tmp_path / schema.META_FILE).write_bytes(good_meta)

    doc = json.loads((tmp_path / schema.INFO_FILE).read_text())
    (tmp_path / schema.INFO_FILE).write_text(json.dumps({**doc, "bank_version": 99}))
    with pytest.raises(BankFormatError, match="bank_version 99 is not supported"):
        load_bank(tmp_path)
    (tmp_path / schema.INFO_FILE).write_text(json.dumps({**doc, "num_entries": 7}))
    with pytest.raises(BankFormatError, match=r"bank.npy: expected shape \(7, 8, 3\)"):
        load_bank(tmp_path)
    (tmp_path / schema.INFO_FILE).write_text("{broken")
    with pytest.raises(BankFormatError, match="bank.json: not a valid bank description"):
        load_bank(tmp_path)


def test_vocab_io(tmp_path):
    v = kinematic(16, np.random.default_rng(3), steps=8, dt_s=0.5)
    path = write_vocab(tmp_path, v)
    assert path.name == "vocab_16.npy"
    np.testing.assert_array_equal(load_vocab(tmp_path, 16), v)
    np.testing.assert_array_equal(load_vocab(path), v)
    with pytest.raises(BankFormatError, match="vocab_32.npy: missing"):
        load_vocab(tmp_path, 32)
    np.save(tmp_path / "vocab_5.npy", np.zeros((5, 40, 3), np.float32))
    with pytest.raises(BankFormatError, match=r"vocab_5.npy: expected \(K, 8, 3\) float32"):
        load_vocab(tmp_path, 5)


# ---------------------------------------------------------------------------------------------------------- augment


def straight(speed_mps: float, steps: int = 8, dt_s: float = 0.5) -> np.ndarray:
    t = np.arange(1, steps + 1) * dt_s
    return np.stack([speed_mps * t, np.zeros(steps), np.zeros(steps)], axis=-1)


def test_mirror():
    p = kinematic(20, np.random.default_rng(4))
    m = augment.mirror(p)
    np.testing.assert_array_equal(m[..., 0], p[..., 0])
    np.testing.assert_array_equal(m[..., 1], -p[..., 1])
    np.testing.assert_allclose(m[..., 2], -p[..., 2], atol=1e-6)
    np.testing.assert_allclose(augment.mirror(m), p, atol=1e-6)
    assert m.dtype == np.float32


def test_perturb_lateral_straight_line_and_curve():
    p = straight(10.0)
    out = augment.perturb_lateral(p, 1.5)
    u = np.arange(1, 9) / 8
    np.testing.assert_allclose(out[:, 0], p[:, 0], atol=1e-9)  # heading 0: the shift is purely along +y
    np.testing.assert_allclose(out[:, 1], 1.5 * (3 * u**2 - 2 * u**3), atol=1e-9)
    assert out[-1, 1] == pytest.approx(1.5)
    assert np.all(out[:-1, 2] > 0) and abs(out[-1, 2]) < 0.05  # turns left, straightens out by the end
    np.testing.assert_allclose(augment.perturb_lateral(p, 0.0), p, atol=1e-12)

    # On a curve every pose moves by exactly |d_i| along its own normal.
    c = kinematic(5, np.random.default_rng(5), steps=8, dt_s=0.5, stationary_frac=0.0)
    off = augment.perturb_lateral(c, -0.8)
    moved = np.hypot(off[..., 0] - c[..., 0], off[..., 1] - c[..., 1])
    np.testing.assert_allclose(moved, 0.8 * (3 * u**2 - 2 * u**3)[None].repeat(5, 0), atol=1e-5)
    normal = np.stack([-np.sin(c[..., 2]), np.cos(c[..., 2])], -1)
    assert np.all(((off[..., :2] - c[..., :2]) * normal).sum(-1) <= 1e-6)  # to the right (negative offset)

    # Stationary trajectories keep their heading; broadcasting gives every (trajectory, offset) pair.
    still = np.zeros((8, 3))
    assert np.all(augment.perturb_lateral(still, 1.0)[:, 2] == 0)
    many = augment.perturb_lateral(c[:, None], np.array([-1.0, 0.5, 1.0])[None])
    assert many.shape == (5, 3, 8, 3)
    np.testing.assert_allclose(many[:, 1], augment.perturb_lateral(c, 0.5), atol=1e-6)


def test_lateral_same_on_2hz_and_10hz_grids():
    p10 = kinematic(6, np.random.default_rng(6), stationary_frac=0.0)
    a = augment.resample_10hz_to_2hz(augment.perturb_lateral(p10, 1.0))
    b = augment.perturb_lateral(augment.resample_10hz_to_2hz(p10), 1.0)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=1e-5)


def test_perturb_longitudinal():
    p = straight(8.0)
    np.testing.assert_allclose(augment.perturb_longitudinal(p, 1.0), p, atol=1e-9)
    np.testing.assert_allclose(augment.perturb_longitudinal(p, 0.5)[:, 0], 0.5 * p[:, 0], atol=1e-9)
    np.testing.assert_allclose(augment.perturb_longitudinal(p, 1.25)[:, 0], 1.25 * p[:, 0], atol=1e-9)  # extrapolated
    np.testing.assert_allclose(augment.perturb_longitudinal(p, 0.0), 0.0, atol=1e-12)

    # A circular arc re-timed slower stays on the circle, heading tangent to it.
    r, w = 20.0, 0.1
    t = np.arange(1, 41) * 0.1
    arc = np.stack([r * np.sin(w * t), r * (1 - np.cos(w * t)), w * t], -1)
    slow = augment.perturb_longitudinal(arc, 0.6)
    radius = np.hypot(slow[:, 0], slow[:, 1] - r)
    np.testing.assert_allclose(radius, r, atol=0.01)
    np.testing.assert_allclose(slow[:, 2], 0.6 * w * t, atol=1e-3)
    faster = augment.perturb_longitudinal(arc, 1.5)  # beyond the end: straight along the final heading
    step = np.diff(faster[-5:, :2], axis=0)
    np.testing.assert_allclose(np.arctan2(step[:, 1], step[:, 0]), arc[-1, 2], atol=1e-6)
    with pytest.raises(ValueError, match="scales must be >= 0"):
        augment.perturb_longitudinal(p, -1.0)


def test_perturb_heading_and_wrapping():
    p = straight(5.0)
    rot = augment.perturb_heading(p, np.pi / 2)
    np.testing.assert_allclose(rot[:, 0], 0, atol=1e-9)
    np.testing.assert_allclose(rot[:, 1], p[:, 0], atol=1e-9)
    np.testing.assert_allclose(rot[:, 2], np.pi / 2)
    assert np.all(augment.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi])) == -np.pi)


def test_resample_and_interpolate():
    p10 = kinematic(10, np.random.default_rng(7))
    p2 = augment.resample_10hz_to_2hz(p10)
    assert p2.shape == (10, 8, 3)
    np.testing.assert_array_equal(p2[:, 0], p10[:, 4])
    np.testing.assert_array_equal(p2[:, -1], p10[:, -1])
    up = augment.interpolate_2hz_to_10hz(p2)
    assert up.shape == (10, 40, 3) and up.dtype == np.float32
    np.testing.assert_allclose(augment.resample_10hz_to_2hz(up), p2, atol=1e-6)
    # Constant velocity on a straight line interpolates exactly, including 0.1 .. 0.4 s from the implied t0 pose.
    np.testing.assert_allclose(augment.interpolate_2hz_to_10hz(straight(7.0)), straight(7.0, 40, 0.1), atol=1e-9)
    # Yaw is interpolated the short way round across +-pi.
    turn = np.zeros((8, 3))
    turn[:, 2] = np.linspace(2.8, 3.4, 8)
    yaw10 = augment.interpolate_2hz_to_10hz(augment.mirror(augment.mirror(turn)))[:, 2]
    assert np.all(np.abs(np.diff(np.unwrap(yaw10[4:]))) < 0.05)
    with pytest.raises(ValueError, match="expected 40 poses"):
        augment.resample_10hz_to_2hz(p2)


def test_augment_experts_marks_copies():
    p10 = kinematic(5, np.random.default_rng(8))
    meta = make_meta(5)
    p2, p10_out, m = augment.augment_experts(p10, meta, mirrored=True, lateral_offsets_m=(-1.0, 1.0),
                                             longitudinal_scales=(0.8,), heading_offsets_rad=(0.05,))
    assert p2.shape == (30, 8, 3) and p10_out.shape == (30, 40, 3)
    np.testing.assert_array_equal(m["kind"], np.repeat([0, 1, 2, 2, 3, 4], 5))
    np.testing.assert_allclose(m["param"], np.repeat([0, 0, -1.0, 1.0, 0.8, 0.05], 5).astype(np.float32))
    np.testing.assert_array_equal(m["parent"], np.tile(np.arange(5), 6))
    np.testing.assert_array_equal(m["command"][5:10], schema.MIRRORED_COMMAND[meta["command"]])
    np.testing.assert_allclose(m["speed_mps"][20:25], 0.8 * meta["speed_mps"], rtol=1e-6)
    np.testing.assert_array_equal(m["scene_id"][25:], meta["scene_id"])
    np.testing.assert_allclose(p10_out[5:10], augment.mirror(p10))
    np.testing.assert_array_equal(p2, augment.resample_10hz_to_2hz(p10_out))
    assert int(SourceKind.LATERAL) == 2


# -------------------------------------------------------------------------------------------------------- retrieval


def numpy_distance(q: np.ndarray, b: np.ndarray, distance: str) -> np.ndarray:
    disp = np.linalg.norm(q[:, None, :, :2].astype(np.float64) - b[None, :, :, :2], axis=-1)
    return {"ade": disp.mean(-1), "fde": disp[..., -1], "max": disp.max(-1)}[distance]


def tied_bank(rng: np.random.Generator, n_unique: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A bank with exact duplicates (ties) scattered over the indices, and queries, some equal to bank rows."""
    uniq = kinematic(n_unique, rng, steps=8, dt_s=0.5, stationary_frac=0.2)  # the stationary ones are all zero
    bank = np.concatenate([uniq, uniq[rng.permutation(n_unique)[:150]], uniq[:50]])
    queries = np.concatenate([kinematic(30, rng, steps=8, dt_s=0.5), bank[rng.integers(0, len(bank), 10)]])
    return bank, queries


def test_pairwise_distance_matches_numpy():
    rng = np.random.default_rng(9)
    bank, queries = tied_bank(rng)
    for distance in DISTANCES:
        np.testing.assert_allclose(pairwise_distance(queries, bank, distance), numpy_distance(queries, bank, distance),
                                   rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="unknown distance"):
        pairwise_distance(queries, bank, "dtw")


@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize("block_size", [1, 8, 64])
def test_knn_and_radius_agree_with_brute_force(distance, block_size):
    rng = np.random.default_rng(10)
    bank, queries = tied_bank(rng)
    full = pairwise_distance(queries, bank, distance)  # same float32 arithmetic as the pruned search
    ref_order = np.lexsort((np.broadcast_to(np.arange(len(bank)), full.shape), full), axis=-1)
    ret = Retriever(bank, distance, block_size=block_size)

    for k in (1, 7, 40, len(bank)):
        d, i = ret.knn(queries, k)
        np.testing.assert_array_equal(i, ref_order[:, :k])
        np.testing.assert_array_equal(d, np.take_along_axis(full, ref_order[:, :k], axis=1))
    # Ties really occur and are broken by the lower index.
    d, i = ret.knn(queries, 40)
    tie = (np.diff(d, axis=1) == 0)
    assert tie.any()
    assert np.all(np.diff(i, axis=1)[tie] > 0)

    for r, cap in ((0.0, None), (1.0, None), (2.5, 5), (2.5, 10_000)):
        found = ret.radius(queries, r, max_results=cap)
        assert len(found) == len(queries)
        for q, (dq, iq) in enumerate(found):
            want = ref_order[q][full[q, ref_order[q]] <= r][:cap]
            np.testing.assert_array_equal(iq, want)
            np.testing.assert_array_equal(dq, full[q, want])
    # Queries equal to bank rows find themselves (and their duplicates) at distance 0.
    found = ret.radius(queries[30:], 0.0)
    assert all(len(dq) >= 1 and np.all(dq == 0) for dq, _ in found)

    per_query = rng.uniform(0.5, 3.0, len(queries)).astype(np.float32)
    for q, (dq, iq) in enumerate(ret.radius(queries, per_query)):
        np.testing.assert_array_equal(iq, ref_order[q][full[q, ref_order[q]] <= per_query[q]])


def test_retriever_t40_and_float_distances_match_numpy():
    rng = np.random.default_rng(11)
    bank = kinematic(300, rng, stationary_frac=0.0)  # no duplicates: the index maps straight to bank rows
    queries = kinematic(20, rng)
    ret = Retriever(bank, "ade", block_size=4)
    assert ret.num_unique == 300
    d, i = ret.knn(queries, 5)
    ref = numpy_distance(queries, bank, "ade")
    np.testing.assert_allclose(d, np.sort(ref, axis=1)[:, :5], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.take_along_axis(ref, i, axis=1), d, rtol=1e-5, atol=1e-4)
    full = pairwise_distance(queries, bank, "ade")
    for q, (dq, iq) in enumerate(ret.radius(queries, 3.0, max_results=4)):
        want = np.lexsort((np.arange(300), full[q]))
        want = want[full[q, want] <= 3.0][:4]
        np.testing.assert_array_equal(iq, want)


def test_retriever_errors():
    bank = kinematic(10, np.random.default_rng(12), steps=8, dt_s=0.5)
    ret = Retriever(bank)
    with pytest.raises(ValueError, match=r"k=11 must be in \[1, 10\]"):
        ret.knn(bank, 11)
    with pytest.raises(ValueError, match="expected 8 poses per trajectory"):
        ret.knn(np.zeros((2, 40, 3)), 1)
    with pytest.raises(ValueError, match=r"expected shape \(N, T, 3\)"):
        Retriever(np.zeros((10, 8)))
    with pytest.raises(ValueError, match="r must be finite"):
        ret.radius(bank, -1.0)
    with pytest.raises(ValueError, match="unknown distance"):
        Retriever(bank, "l2")


# ----------------------------------------------------------------------------------------------------------- kmeans


def blobs(rng: np.random.Generator, centers: int = 12, per: int = 60, dim: int = 6) -> np.ndarray:
    c = rng.uniform(-50, 50, (centers, dim))
    return (c[:, None] + rng.normal(0, 0.5, (centers, per, dim))).reshape(-1, dim).astype(np.float32)


def test_kmeans_deterministic_and_monotone():
    x = blobs(np.random.default_rng(13))
    a = kmeans.kmeans(x, 12, seed=5)
    b = kmeans.kmeans(torch.from_numpy(x), 12, seed=5)
    np.testing.assert_array_equal(a.centers, b.centers)
    np.testing.assert_array_equal(a.assign, b.assign)
    assert a.inertia_history == b.inertia_history
    h = np.array(a.inertia_history)
    assert np.all(np.diff(h) <= 1e-6 * h[:-1])
    assert a.centers.shape == (12, 6) and a.centers.dtype == np.float32 and a.assign.shape == (720,)
    # Assignments are the nearest centres.
    d = ((x[:, None] - a.centers[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(a.assign, d.argmin(1))
    c = kmeans.kmeans(x, 12, seed=6)
    assert not np.array_equal(a.centers, c.centers) or a.inertia_history != c.inertia_history


def test_kmeanspp_beats_random_init():
    rng = np.random.default_rng(14)
    x = blobs(rng, centers=20, per=30)
    pp = [kmeans.kmeans(x, 20, seed=s, iters=0).inertia_history[0] for s in range(8)]
    rnd = [kmeans.kmeans(x, 20, seed=s, iters=0, init="random").inertia_history[0] for s in range(8)]
    assert np.median(pp) < 0.5 * np.median(rnd)
    pp_final = [kmeans.kmeans(x, 20, seed=s).inertia_history[-1] for s in range(4)]
    rnd_final = [kmeans.kmeans(x, 20, seed=s, init="random").inertia_history[-1] for s in range(4)]
    assert np.mean(pp_final) < np.mean(rnd_final)


def test_kmeans_edge_cases():
    x = blobs(np.random.default_rng(15), centers=3, per=5)
    res = kmeans.kmeans(x, len(x), seed=0)
    np.testing.assert_array_equal(res.centers, x)
    np.testing.assert_array_equal(res.assign, np.arange(len(x)))
    with pytest.raises(ValueError, match=r"k=16 must be in \[1, N=15\]"):
        kmeans.kmeans(x, 16, seed=0)
    with pytest.raises(ValueError, match="expected points of shape"):
        kmeans.kmeans(x[0], 2, seed=0)
    # Fewer distinct points than clusters: finishes, every point sits on a centre, inertia 0.
    dup = np.repeat(x[:3], 4, axis=0)
    res = kmeans.kmeans(dup, 5, seed=1, iters=20)
    assert np.isfinite(res.centers).all() and res.inertia_history[-1] == 0.0
    # Empty clusters are re-seeded at the farthest point: a random init that picks both copies of a duplicated point
    # leaves one cluster empty (ties go to the lower centre); re-seeding still separates all three locations.
    pts = np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0], [12.0, 0.0]], np.float32)
    for seed in range(8):
        res = kmeans.kmeans(pts, 3, seed=seed, init="random")
        assert res.inertia_history[-1] == 0.0, seed
        assert len(np.unique(res.assign)) == 3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_kmeans_cuda_matches_cpu_quality():
    x = blobs(np.random.default_rng(16))
    cpu = kmeans.kmeans(x, 12, seed=0)
    gpu = kmeans.kmeans(x, 12, seed=0, device="cuda")
    assert gpu.inertia_history[-1] == pytest.approx(cpu.inertia_history[-1], rel=0.2)


def test_build_vocabulary_and_coverage():
    rng = np.random.default_rng(17)
    poses = augment.resample_10hz_to_2hz(kinematic(600, rng))
    vocab, res = build_vocabulary(poses, 32, seed=0, return_result=True)
    assert vocab.shape == (32, 8, 3) and vocab.dtype == np.float32
    assert np.all(np.abs(vocab[..., 2]) <= np.pi)
    np.testing.assert_array_equal(vocab, build_vocabulary(poses, 32, seed=0))
    # A centre is the mean of its members' poses.
    members = poses[res.assign == 0]
    np.testing.assert_allclose(vocab[0, :, :2], members[..., :2].mean(0), atol=1e-3)

    cov = coverage(poses, vocab)
    assert 0 < cov["p50"] <= cov["p90"] <= cov["p99"] <= cov["max"]
    assert cov["n"] == 600 and cov["k"] == 32
    assert sum(cov["hist_counts"]) + cov["hist_above"] == 600
    json.dumps(cov)
    big = coverage(poses, build_vocabulary(poses, 128, seed=0))
    assert big["mean"] < cov["mean"]
    exact = coverage(poses, poses)
    assert exact["max"] == 0.0 and exact["hist_counts"][0] == 600
    fde = coverage(poses, vocab, distance="fde")
    ade_d = pairwise_distance(poses, vocab, "fde").min(1)
    assert fde["max"] == pytest.approx(float(ade_d.max()))


def test_trajectory_features_unwrap_and_weight():
    p = np.zeros((1, 8, 3), np.float32)
    p[0, :, 2] = [3.0, 3.1, -3.1, -3.0, -2.9, -2.8, -2.7, -2.6]  # crosses +-pi
    f = kmeans.trajectory_features(p, yaw_weight_m=2.0).reshape(8, 3)
    assert np.all(np.diff(f[:, 2]) > 0) and f[2, 2] == pytest.approx(2 * (2 * np.pi - 3.1), rel=1e-5)


def test_distance_names():
    assert retrieval.DISTANCES == ("ade", "fde", "max")
