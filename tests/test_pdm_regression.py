"""The PDM labeler's outputs stay bit-identical to frozen ones, on frozen copies of real and synthetic scenes.

Each ``tests/data/pdm_regression/<case>.npz`` holds one scene as plain arrays (the :class:`PlainScene` keys, the ego
dimensions, optional EP reference), its candidates (a few hundred 2 Hz trajectories: the expert, perturbations of it
that leave the road or collide, and a random constant-curvature/acceleration vocabulary; plus a few 10 Hz ones) and
what the labeler produced for them when the file was frozen: ``score(...).matrix(float64)``, the step/agent arrays,
and the EP reference (states, progress, own labels), per label mode. The test re-labels the frozen scene and compares
with ``np.array_equal(..., equal_nan=True)``: every bit, NaN positions included. It reads only the frozen files, so it
runs where ``../shared`` is absent.

Cases: the NAVSIM golden scene (given reference), three Argoverse 2 scenes (two logs), the synthetic curve and
intersection scenes of ``pipeline.sources.synth``, and the benchmark's straight and polygon-heavy curve scenes.

Rebuild (only to freeze a deliberate label change; it overwrites the files with what the current code produces):
``python -m tests.test_pdm_regression --build`` from the repository root (needs ``../shared/data``).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.pdm import build_context, score
from pipeline.types import EgoSpec, PlainScene

FIXTURES = Path(__file__).resolve().parent / "data" / "pdm_regression"
CASES = sorted(FIXTURES.glob("*.npz"))
EGO_FIELDS = ("length_m", "width_m", "height_m", "rear_axle_to_center_m", "wheel_base_m")
OUT = "out__"  # prefix of frozen outputs: out__<mode>__<set>__<name>


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def compute(case: dict[str, np.ndarray], reference_first: bool = False) -> dict[str, np.ndarray]:
    """Everything frozen for a case, recomputed by the current labeler (keys as stored).

    ``reference_first``: read ``ctx.reference`` before scoring (the reference is then simulated and scored on its
    own) instead of after (the first ``score`` call does it together with its candidates).
    """
    scene = PlainScene.from_arrays(case)
    ego = EgoSpec(**{f: float(v) for f, v in zip(EGO_FIELDS, case["ego_spec"])})
    ref = dict(reference_poses=case["ref_poses"], reference_times_s=case["ref_times"]) if "ref_poses" in case else {}
    out: dict[str, np.ndarray] = {}
    for mode in case["modes"].tolist():
        ctx = build_context(scene, ego=ego, mode=mode, **ref)
        if reference_first:
            assert ctx.reference is not None
        for name, cands, dt in (("cand", case["candidates"], 0.5), ("dense", case["dense_candidates"], 0.1)):
            lab = score(ctx, cands, dt_s=dt)
            pre = f"{OUT}{mode}__{name}__"
            out[pre + "matrix"] = lab.matrix(np.float64)
            for k in ("progress_raw_m", "collision_step", "ttc_step", "collision_agent", "dac_step", "epdms"):
                out[pre + k] = np.asarray(getattr(lab, k))
        r = ctx.reference
        pre = f"{OUT}{mode}__ref__"
        out[pre + "states"] = r.states
        out[pre + "progress"] = np.array([r.raw_progress_m, r.masked_progress_m])
        names = sorted(r.labels)
        out[pre + "label_names"] = np.array(names)
        out[pre + "label_values"] = np.array([r.labels[k] for k in names], np.float64)
    return out


@pytest.mark.skipif(not CASES, reason=f"no frozen cases in {FIXTURES}")
@pytest.mark.parametrize("reference_first", [False, True], ids=["reference_with_candidates", "reference_alone"])
@pytest.mark.parametrize("path", CASES, ids=[p.stem for p in CASES])
def test_labels_bit_identical(path: Path, reference_first: bool) -> None:
    case = _load(path)
    got = compute(case, reference_first)
    want = {k: v for k, v in case.items() if k.startswith(OUT)}
    assert sorted(got) == sorted(want), f"{path.name}: output keys differ"
    bad = []
    for k, w in want.items():
        g = got[k]
        same = g.shape == w.shape and (np.array_equal(g, w) if w.dtype.kind in "US" else
                                       np.array_equal(g, w, equal_nan=True))
        if not same:
            n = int(np.sum(g != w)) if g.shape == w.shape and w.dtype.kind not in "US" else -1
            bad.append(f"{k} ({n} differing entries)")
    assert not bad, f"{path.name}: not bit-identical: {bad}"


@pytest.mark.skipif(not CASES, reason=f"no frozen cases in {FIXTURES}")
@pytest.mark.parametrize("path", CASES[::3], ids=[p.stem for p in CASES[::3]])
def test_small_blocks_bit_identical(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every blocking of the work (score chunks, simulation and evaluation blocks, profile-fit passes) at its
    smallest setting still gives the frozen values."""
    import importlib

    evaluate, score_mod, simulate = (importlib.import_module(f"pipeline.pdm.{m}")  # (pipeline.pdm.score is
                                     for m in ("evaluate", "score", "simulate"))  # a function)

    monkeypatch.setattr(score_mod, "SCORE_CHUNK", 64)
    monkeypatch.setattr(evaluate, "EVAL_BLOCK", 64)
    monkeypatch.setattr(simulate, "SIM_BLOCK", 64)
    monkeypatch.setattr(simulate, "SETUP_BLOCK", 64)
    case = _load(path)
    got = compute(case)
    bad = [k for k, w in case.items() if k.startswith(OUT) and not (
        np.array_equal(got[k], w) if w.dtype.kind in "US" else np.array_equal(got[k], w, equal_nan=True))]
    assert not bad, f"{path.name}: not bit-identical with small blocks: {bad}"


def test_grid_matches_point_in_polygon_on_degenerate_polygons() -> None:
    """The lazily classified grid and the y-slab edge index answer exactly as a full scan of every edge, also for
    points on vertices and edges (rounded), collinear and horizontal edges, self-intersecting rings, repeated
    queries (incremental classification) and several subsets."""
    from pipeline.geometry import points_in_polygon
    from pipeline.pdm.geometry import PolygonGrid, PolygonSet

    rng = np.random.default_rng(7)
    for trial in range(12):
        rings = []
        for _ in range(int(rng.integers(2, 7))):
            kind = int(rng.integers(0, 4))
            if kind == 0:  # star
                n = int(rng.integers(3, 60))
                ang = np.sort(rng.uniform(0, 2 * np.pi, n))
                r = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(1, 10, (n, 1)) + rng.uniform(-5, 5, 2)
            elif kind == 1:  # axis-aligned with collinear vertices on horizontal edges
                x0, y0 = rng.integers(-10, 5, 2) * 0.5
                w, h = rng.integers(1, 20, 2) * 0.5
                xs = np.linspace(x0, x0 + w, int(rng.integers(2, 10)))
                r = np.concatenate([np.stack([xs, np.full_like(xs, y0)], -1), [[x0 + w, y0 + h]],
                                    np.stack([xs[::-1], np.full_like(xs, y0 + h)], -1)[:-1], [[x0, y0 + h]]])
            elif kind == 2:  # random, self-intersecting
                r = rng.uniform(-8, 8, (int(rng.integers(3, 12)), 2))
            else:  # on a half-metre lattice: many equal heights
                r = rng.integers(-16, 16, (int(rng.integers(3, 15)), 2)) * 0.5
            rings.append(r)
        grid = PolygonGrid(PolygonSet.from_rings(rings), cell_m=float(rng.choice([0.25, 0.5, 0.7, 1.0])))
        allv = np.concatenate(rings)
        subsets = [np.eye(len(rings), dtype=bool)[m] for m in range(len(rings))] + [rng.random(len(rings)) < 0.6]
        for rep in range(2):
            p = rng.uniform(-15, 15, (3000, 2))
            p[:300] = allv[rng.integers(0, len(allv), 300)]
            e = rng.integers(0, len(allv), 300)
            p[300:600] = allv[e] + (allv[(e + 1) % len(allv)] - allv[e]) * (rng.integers(0, 5, 300) / 4)[:, None]
            p[600:900] = rng.integers(-30, 30, (300, 2)) * 0.5
            for sub in subsets:
                want = np.zeros(len(p), bool)
                for m in np.flatnonzero(sub):
                    want |= points_in_polygon(p, rings[m])
                assert np.array_equal(grid.in_any(p[:, 0], p[:, 1], sub), want), (trial, rep)
                pt, _ = grid.memberships(p[:, 0], p[:, 1], sub)
                assert np.array_equal(np.isin(np.arange(len(p)), pt), want), (trial, rep)


def test_cases_present() -> None:
    """The frozen cases are part of the repository (the test must not silently test nothing)."""
    assert len(CASES) >= 8, f"expected >= 8 frozen cases in {FIXTURES}, found {len(CASES)}"
    total = sum(p.stat().st_size for p in CASES)
    assert total < 3 * 1024 * 1024, f"frozen cases take {total / 1e6:.1f} MB (keep them < 3 MB)"


def test_batch_split_does_not_change_labels() -> None:
    """Candidates are labelled independently: scoring in two uneven halves gives the rows of the full batch."""
    case = _load(CASES[0]) if CASES else pytest.skip("no frozen cases")
    scene = PlainScene.from_arrays(case)
    ego = EgoSpec(**{f: float(v) for f, v in zip(EGO_FIELDS, case["ego_spec"])})
    ref = dict(reference_poses=case["ref_poses"], reference_times_s=case["ref_times"]) if "ref_poses" in case else {}
    ctx = build_context(scene, ego=ego, **ref)
    cands = case["candidates"]
    full = score(ctx, cands).matrix(np.float64)
    cut = len(cands) // 3
    parts = np.concatenate([score(ctx, cands[:cut]).matrix(np.float64), score(ctx, cands[cut:]).matrix(np.float64)])
    assert np.array_equal(full, parts, equal_nan=True)


# ------------------------------------------------------------------------------------------------ fixture builder


PLANNER_FROZEN = FIXTURES / "pdm_closed_random.json"


def _planner_case(rng: np.random.Generator):
    """A random PDM-Closed input: a wavy centerline (sometimes with a repeated point), up to 24 objects of every
    type around it, moving or not, up to 3 red-light polygons near the path (sometimes one holding the ego), and a
    speed limit that may be missing or 0, with a random starting speed."""
    import types

    from pipeline.pdm.context import PACIFICA
    from pipeline.pdm.reference import PlannerInputs

    length = rng.uniform(20, 120)
    n_pts = rng.integers(3, 80)
    s = np.sort(rng.uniform(-10, length, n_pts))
    curvature = rng.normal(0, 0.02)
    x, y = s * np.cos(curvature * s), s * np.sin(curvature * s) + rng.normal(0, 0.5)
    if rng.random() < 0.1:
        i = rng.integers(0, n_pts - 1)
        x[i + 1], y[i + 1] = x[i], y[i]
    centerline = np.column_stack([x, y, np.arctan2(np.gradient(y), np.gradient(x))])
    k = rng.integers(0, 25)
    kinds = rng.choice(["vehicle", "pedestrian", "bicycle", "static_object", "barrier"], k)
    xy = np.column_stack([rng.uniform(-5, length, k), rng.normal(0, 3, k)])
    yaw = rng.uniform(-np.pi, np.pi, k)
    speed = rng.uniform(0, 12, k) * (rng.random(k) < 0.7)
    vxy = np.column_stack([np.cos(yaw + rng.normal(0, 0.3, k)) * speed, np.sin(yaw) * speed])
    rings = []
    for _ in range(rng.integers(0, 3) if rng.random() < 0.4 else 0):
        cx, cy, r = rng.uniform(0, length), rng.normal(0, 2), rng.uniform(1, 4)
        a = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 8)))
        rings.append(np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]))
    if rng.random() < 0.1:
        rings.append(np.array([[-3, -3], [6, -3], [6, 3], [-3, 3.0]]))
    limit = None if rng.random() < 0.2 else float(
        rng.choice([0.0, 5.0, 13.4, 22.0]) if rng.random() < 0.1 else rng.uniform(5, 25))
    inp = PlannerInputs(centerline=centerline, speed_limit_mps=limit, object_xy=xy, object_yaw=yaw,
                        object_length=rng.uniform(0.5, 6, k), object_width=rng.uniform(0.5, 2.5, k), object_vxy=vxy,
                        object_type=kinds, red_light_rings=tuple(rings))
    v0 = rng.uniform(0, 20) * (rng.random() > 0.1)
    ctx = types.SimpleNamespace(ego=PACIFICA, init_state=np.array([0, 0, 0, v0, 0, 0, 0, 0.0]))
    return ctx, inp


def planner_hashes(n: int = 400, seed: int = 7) -> list[str]:
    """sha256 of PDM-Closed's 15 proposals (float64 bytes) for ``n`` random inputs (:func:`_planner_case`)."""
    import hashlib

    from pipeline.pdm.reference import proposal_poses

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ctx, inp = _planner_case(rng)
        poses = np.ascontiguousarray(proposal_poses(ctx, inp)[0], np.float64)
        out.append(hashlib.sha256(poses.tobytes()).hexdigest()[:24])
    return out


@pytest.mark.skipif(not PLANNER_FROZEN.exists(), reason=f"no {PLANNER_FROZEN}")
def test_pdm_closed_proposals_bit_identical() -> None:
    """PDM-Closed's proposals on 400 random inputs (leading objects, red lights, zero-length path segments, zero or
    missing speed limits) hash to what the numpy implementation produced before the unroll was compiled
    (frozen at commit af1fd14)."""
    import json

    frozen = json.loads(PLANNER_FROZEN.read_text())
    got = planner_hashes(len(frozen["sha256"]), frozen["seed"])
    bad = [i for i, (a, b) in enumerate(zip(got, frozen["sha256"])) if a != b]
    assert not bad, f"{len(bad)} of {len(got)} random planner inputs changed, first: {bad[:5]}"


def _vocabulary(k: int, rng: np.random.Generator, v0: float, dt: float) -> np.ndarray:
    """Constant-curvature / constant-acceleration trajectories at ``dt`` spacing up to 4 s, (k, 4/dt, 3)."""
    from bank.augment import constant_curvature_trajectories

    kappa = rng.uniform(-0.08, 0.08, k)
    acc = rng.uniform(-7.0, 4.0, k)
    step = int(round(dt / 0.1))
    return constant_curvature_trajectories(kappa, acc, v0)[:, step - 1::step]


def _candidates(expert_10hz: np.ndarray, rng: np.random.Generator, v0: float, n_vocab: int) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
    """(K, 8, 3) 2 Hz candidates and (D, 40, 3) 10 Hz ones around an expert (40, 3)."""
    from bank.augment import perturb_lateral, resample_10hz_to_2hz
    from pipeline.mining import perturb_expert

    e = np.asarray(expert_10hz, np.float64)
    lat = [-5.0, -3.5, -2.0, -1.0, -0.5, 0.5, 1.0, 2.0, 3.5, 5.0]
    params = ([(o, 1.0, 0.0) for o in lat] + [(0.0, s, 0.0) for s in (0.3, 0.6, 0.8, 1.2, 1.5, 2.0)]
              + [(0.0, 1.0, h) for h in (-0.3, -0.15, -0.05, 0.05, 0.15, 0.3)] + [(1.5, 1.3, 0.1), (-1.5, 0.7, -0.1)])
    pert = perturb_expert(e, np.array(params))
    cands = np.concatenate([resample_10hz_to_2hz(e[None]), pert, _vocabulary(n_vocab, rng, v0, 0.5)])
    dense = np.concatenate([e[None], perturb_lateral(np.repeat(e[None], 6, 0), np.array([-4, -2, -1, 1, 2, 4.0])),
                            _vocabulary(17, rng, v0, 0.1)])
    return cands, dense


def _lane_expert(scene: PlainScene, v: float) -> np.ndarray:
    """A 10 Hz expert that follows the scene's centerline from the ego at speed ``v`` (40, 3)."""
    cl = scene.centerline
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(cl[:, :2], axis=0).T))])
    s0 = s[np.argmin(np.hypot(cl[:, 0] - scene.ego[0], cl[:, 1] - scene.ego[1]))]
    q = s0 + v * np.arange(1, 41) * 0.1
    return np.stack([np.interp(q, s, cl[:, 0]) - scene.ego[0], np.interp(q, s, cl[:, 1]) - scene.ego[1],
                     np.interp(q, s, np.unwrap(cl[:, 2])) - scene.ego[2]], -1)


def _bench_module():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "label_throughput.py"
    spec = importlib.util.spec_from_file_location("_label_throughput", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build(out_dir: Path = FIXTURES) -> list[Path]:
    """Freeze scenes, candidates and the current labeler's outputs into ``out_dir`` (see the module doc)."""
    from tests.conftest import SHARED_DATA

    bench = _bench_module()
    rng = np.random.default_rng(20240611)
    cases: dict[str, dict] = {}

    def add(name, scene, ego, expert_10hz, modes, n_vocab=240, extra=None):
        v0 = float(np.hypot(scene.ego[3], scene.ego[4]))
        cands, dense = _candidates(expert_10hz, rng, v0, n_vocab)
        arr = dict(scene.to_arrays())
        arr.update(ego_spec=np.array([getattr(ego, f) for f in EGO_FIELDS], np.float64), candidates=cands,
                   dense_candidates=dense, modes=np.array(modes))
        arr.update(extra or {})
        cases[name] = arr

    with np.load(SHARED_DATA / "navsim_golden" / "straight_scene.npz", allow_pickle=False) as z:
        g = {k: z[k] for k in z.files}
    gs = PlainScene.from_arrays(g)
    golden_expert = _lane_expert(gs, 10.0)
    add("navsim_golden", gs, EgoSpec(), golden_expert, ["v1"], n_vocab=16,
        extra=dict(ref_poses=g["ref_poses"], ref_times=g["ref_times"]))
    cases["navsim_golden"]["candidates"] = np.concatenate([g["candidates"], cases["navsim_golden"]["candidates"]])

    av2 = bench.av2_scenes(SHARED_DATA / "av2", every=1)
    picks = [(name, i) for name in sorted(av2) for i in (4, 11)][:3]
    for j, (name, i) in enumerate(picks):
        sc = av2[name][i]
        add(f"av2_{j}_{name.split('_')[-1]}_{i}", sc.world, sc.ego_spec, sc.expert_future_10hz,
            ["v1", "v2"] if j == 0 else ["v1"])
    for scen, idx, modes in (("curve", 5, ["v1"]), ("turn_left", 6, ["v1", "v2"])):
        sc = bench.synth_scenes(scen)[idx]
        add(f"synth_{scen}", sc.world, sc.ego_spec, sc.expert_future_10hz, modes)
    st = bench.synthetic_scene(32, np.random.default_rng(0))
    add("bench_straight", st, EgoSpec(), _lane_expert(st, 10.0), ["v1"])
    cv = bench.curve_scene(32, np.random.default_rng(0))
    add("bench_curve_dense", cv, EgoSpec(), _lane_expert(cv, 10.0), ["v1", "v2"])

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, arr in cases.items():
        arr.update(compute(arr))
        p = out_dir / f"{name}.npz"
        np.savez_compressed(p, **arr)
        written.append(p)
    return written


if __name__ == "__main__":
    if sys.argv[1:] != ["--build"]:
        raise SystemExit("usage: python -m tests.test_pdm_regression --build")
    for p in build():
        print(f"{p} {p.stat().st_size / 1e3:.0f} kB")
