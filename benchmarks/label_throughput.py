"""PDM label throughput on one core, per scene kind and K, with the per-stage split, peak memory and worker scaling.

Run: ``python benchmarks/label_throughput.py`` (a few minutes). For every scene kind -- ``straight`` (synthetic
6-lane road, 32 agents), ``curve`` (polygon-heavy curved road: 5 drivable polygons with ~1,600 vertices, 32 agents),
``intersection`` (``pipeline.sources.synth`` 4-way junction), and each real Argoverse 2 log in ``../shared/data/av2``
(3 scenes each) -- and every K (default 512, 4096, 16384; one vocabulary of constant-curvature/acceleration
trajectories for every scene, as the label stage) it prints seconds per scene split into context (``build_context``:
map, agents, centerline, PDM-Closed reference planning; the reference's own simulation and scoring ride along
with the first ``score`` call) / simulation / map / collision (NC) / TTC / aggregation (comfort, progress
normalisation, everything else), the total, candidates/s and the peak traced memory (tracemalloc, context +
scoring). A 3 s untimed warm-up comes first (kernel loading, the core's clock). Times are process CPU seconds with
one BLAS/OpenMP thread (robust on a shared machine), medians over ``--repeat`` runs; the stage split is measured in
wall time inside ``score`` and scaled to the CPU total. ``--workers`` then labels a synthetic shard directory with
the real label stage (``pipeline.stages.label.run_label``) inline and with 2 process workers (and the Ray backend
on a local 2-CPU instance, on fresh and then on warm workers, when ``import ray`` works) and reports the scaling.

Options: ``--k 512,4096,16384 --repeat 5 --kinds straight,curve,intersection,av2 --av2 DIR --workers
--workers-scenes 144 --workers-k 4096`` (the worker comparison needs enough shards that the workers' start-up --
spawn, imports -- is small next to the work).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core, before numpy loads its BLAS
os.environ.setdefault("DAWAM_NO_PROGRESS", "1")

import argparse
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.formats.shard import stored_world  # noqa: E402
from pipeline.pdm import build_context, score  # noqa: E402
from pipeline.pdm.score import with_reference  # noqa: E402
from pipeline.types import PACIFICA, EgoSpec, PlainScene  # noqa: E402

AV2_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "av2"
STAGES = ("context", "simulation", "map", "collision", "ttc", "aggregation")

# ---------------------------------------------------------------------------------------------------- scenes

LANE_W = 3.5
ONE_PIXEL_JPEG: bytes | None = None


def synthetic_scene(num_agents: int, rng: np.random.Generator, ego_v: float = 10.0) -> PlainScene:
    """Straight 4-lane eastbound road (ego in lane 1) + 2 westbound lanes, traffic, parked cars and cones."""
    x0, x1 = -100.0, 250.0
    lanes_y = [(-1.75 + i * LANE_W) for i in range(-1, 5)]  # lane lower edges: 2 east below/at ego, ...
    polys = [("ROADBLOCK", "rb_e", [[x0, -5.25], [x1, -5.25], [x1, 8.75], [x0, 8.75]]),
             ("ROADBLOCK", "rb_w", [[x0, 8.75], [x1, 8.75], [x1, 15.75], [x0, 15.75]]),
             ("CARPARK_AREA", "cp", [[20, -12], [60, -12], [60, -5.25], [20, -5.25]]),
             ("INTERSECTION", "ix", [[120, -5.25], [140, -5.25], [140, 15.75], [120, 15.75]])]
    lane_ids = []
    for i, lo in enumerate(lanes_y):
        lid = f"lane_{i}"
        lane_ids.append(lid)
        polys.append(("LANE", lid, [[x0, lo], [x1, lo], [x1, lo + LANE_W], [x0, lo + LANE_W]]))
    route = lane_ids[:4]  # eastbound lanes
    frames = 51
    t = np.arange(frames) * 0.1
    states = np.zeros((frames, num_agents, 7))
    types = []
    for n in range(num_agents):
        kind = rng.random()
        lane = int(rng.integers(0, 6))
        y = lanes_y[lane] + LANE_W / 2
        east = lane < 4
        x = rng.uniform(-40, 120)
        if kind < 0.15:  # static objects at the road edge
            types.append("traffic_cone")
            st = (x, -5.0 + rng.uniform(0, 0.5), 0.0, 0.5, 0.5, 0.0, 0.0)
        elif kind < 0.3:  # parked
            types.append("vehicle")
            st = (x, y, 0.0, 4.6, 1.9, 0.0, 0.0)
        else:
            types.append("vehicle" if kind < 0.9 else "pedestrian")
            v = rng.uniform(4, 16) * (1 if east else -1)
            st = (x, y, 0.0 if east else np.pi, 4.7, 1.9, v, 0.0)
        cx, cy, yaw, length, width, vx, vy = st
        states[:, n] = np.stack(np.broadcast_arrays(cx + vx * t, cy + 0 * t, yaw, length, width, vx, vy), -1)
    # Keep the ego's own footprint free at t0.
    near = (np.abs(states[0, :, 0] - 1.5) < 8) & (np.abs(states[0, :, 1]) < 2.5)
    states[:, near, 0] += 30.0
    ring = [np.array(p[2], float) for p in polys]
    off = np.concatenate([[0], np.cumsum([len(r) for r in ring])])
    cl_x = np.linspace(x0, x1, 351)
    return PlainScene(
        ego=np.array([0.0, 0.0, 0.0, ego_v, 0.0, 0.0, 0.0]),
        agent_tokens=np.array([f"a{n}" for n in range(num_agents)]),
        agent_types=np.array(types, dtype="<U16"), agent_states=states, agent_valid=np.ones((frames, num_agents), bool),
        map_poly_xy=np.concatenate(ring), map_poly_offsets=off, map_poly_layer=np.array([p[0] for p in polys]),
        map_poly_id=np.array([p[1] for p in polys]), route_lane_ids=np.array(route),
        centerline=np.stack([cl_x, np.zeros_like(cl_x), np.zeros_like(cl_x)], -1))


def _offset_line(xy: np.ndarray, off: float) -> np.ndarray:
    d = np.diff(xy, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]], axis=0)
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    return xy + off * np.stack([-t[:, 1], t[:, 0]], axis=1)


def _curve_ref(ds: float) -> np.ndarray:
    """Ego-lane centre: 60 m along +x up to the ego, a 180-degree left arc of radius 50 m, 60 m back along -x."""
    a = np.stack([np.arange(-60.0, 0.0, ds), np.zeros(len(np.arange(-60.0, 0.0, ds)))], -1)
    r = 50.0
    th = np.linspace(0.0, np.pi, int(np.ceil(np.pi * r / ds)) + 1)
    b = np.stack([r * np.sin(th), r - r * np.cos(th)], -1)
    xs = -np.arange(ds, 60.0 + 1e-9, ds)
    return np.concatenate([a, b, np.stack([xs, np.full(len(xs), 2 * r)], -1)])


def curve_scene(num_agents: int, rng: np.random.Generator, ego_v: float = 10.0, drivable_ds_m: float = 0.35,
                lane_ds_m: float = 2.0) -> PlainScene:
    """A polygon-heavy curved road: 5 drivable polygons with dense vertices (~1,600 in all, as real HD maps sample
    curves), 4 lanes of 5 pieces each, traffic along the lanes, parked cars and cones on the shoulder."""
    offs = (0.0, LANE_W, 2 * LANE_W, 3 * LANE_W)  # lane centres: ego lane, left fwd lane, 2 oncoming lanes
    lo_edge, hi_edge = -LANE_W / 2 - 2.5, 3 * LANE_W + LANE_W / 2  # shoulder on the right

    def pieces(ref, off_lo, off_hi, n_pieces, layer, prefix):
        lo, hi = _offset_line(ref, off_lo), _offset_line(ref, off_hi)
        cut = np.linspace(0, len(ref) - 1, n_pieces + 1).round().astype(int)
        return [(layer, f"{prefix}_{p}", np.concatenate([lo[cut[p]:cut[p + 1] + 1], hi[cut[p]:cut[p + 1] + 1][::-1]]))
                for p in range(n_pieces)]

    dense, coarse = _curve_ref(drivable_ds_m), _curve_ref(lane_ds_m)
    polys = pieces(dense, lo_edge, hi_edge, 5, "ROADBLOCK", "rb")
    route = []
    for i, o in enumerate(offs):
        lane = pieces(coarse, o - LANE_W / 2, o + LANE_W / 2, 5, "LANE", f"lane{i}")
        polys += lane
        if i < 2:
            route += [p[1] for p in lane]
    fine = _curve_ref(0.5)
    s_fine = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(fine, axis=0).T))])
    s_ego = 60.0
    frames = 51
    t = np.arange(frames) * 0.1
    states = np.zeros((frames, num_agents, 7))
    types = []
    for n in range(num_agents):
        kind = rng.random()
        if kind < 0.15:
            typ, off, s0, v, size = "traffic_cone", lo_edge + 0.4, rng.uniform(20, 250), 0.0, (0.5, 0.5)
        elif kind < 0.3:
            typ, off, s0, v, size = "vehicle", -LANE_W / 2 - 1.25, rng.uniform(0, 270), 0.0, (4.6, 1.9)
        else:
            lane = int(rng.integers(0, 4))
            typ, off, s0 = ("vehicle" if kind < 0.9 else "bicycle"), offs[lane], rng.uniform(0, 270)
            v, size = rng.uniform(4, 14) * (1 if lane < 2 else -1), (4.7, 1.9)
            if lane < 2 and abs(off) < 1 and abs(s0 - s_ego) < 12:
                s0 += 25.0  # keep the ego's own footprint free at t0
        s = np.clip(s0 + v * t, 0, s_fine[-1])
        line = _offset_line(fine, off)
        x, y = np.interp(s, s_fine, line[:, 0]), np.interp(s, s_fine, line[:, 1])
        hd = np.unwrap(np.arctan2(*np.gradient(line, axis=0)[:, ::-1].T))
        yaw = np.interp(s, s_fine, hd) + (np.pi if v < 0 else 0.0)
        speed = np.abs(v) * (s > 0) * (s < s_fine[-1])
        states[:, n] = np.stack([x, y, yaw, np.full(frames, size[0]), np.full(frames, size[1]),
                                 speed * np.cos(yaw), speed * np.sin(yaw)], -1)
        types.append(typ)
    rings = [p[2] for p in polys]
    off_arr = np.concatenate([[0], np.cumsum([len(r) for r in rings])])
    hd = np.unwrap(np.arctan2(*np.gradient(fine, axis=0)[:, ::-1].T))
    return PlainScene(
        ego=np.array([0.0, 0.0, 0.0, ego_v, 0.0, 0.0, 0.0]),
        agent_tokens=np.array([f"a{n}" for n in range(num_agents)]), agent_types=np.array(types, dtype="<U16"),
        agent_states=states, agent_valid=np.ones((frames, num_agents), bool),
        map_poly_xy=np.concatenate(rings), map_poly_offsets=off_arr, map_poly_layer=np.array([p[0] for p in polys]),
        map_poly_id=np.array([p[1] for p in polys]), route_lane_ids=np.array(route),
        centerline=np.concatenate([fine, hd[:, None]], axis=1))


def _placeholder_camera(log):
    """Give a camera-less log a 1-pixel JPEG per pose time, so ``cut_scenes`` keeps its scenes (labels never read
    images)."""
    global ONE_PIXEL_JPEG
    if ONE_PIXEL_JPEG is None:
        import cv2

        ONE_PIXEL_JPEG = cv2.imencode(".jpg", np.zeros((1, 1, 3), np.uint8))[1].tobytes()
    return log.replace(image_time_ns=log.pose_time_ns.copy(), image_jpeg=(ONE_PIXEL_JPEG,) * len(log.pose_time_ns))


def synth_scenes(scenario: str, index: int = 0, duration_s: float = 12.0):
    """Scenes (``pipeline.types.Scene``) of one ``pipeline.sources.synth`` log of the given scenario."""
    from pipeline.scenes import cut_scenes
    from pipeline.sources.synth import SynthConfig, generate_log

    log = generate_log(0, index, SynthConfig(camera=False, duration_s=duration_s, scenarios=(scenario,)))
    return cut_scenes(_placeholder_camera(log))[0]


def av2_scenes(root: Path, every: int = 6) -> dict[str, list]:
    """Scenes of each Argoverse 2 log under ``root`` (every ``every``-th t0), keyed by city; {} when absent."""
    try:
        from pipeline.scenes import cut_scenes
        from pipeline.sources.av2 import import_av2_log
    except ImportError:
        return {}
    out: dict[str, list] = {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()) if root.exists() else []:
        try:
            log = import_av2_log(d, render_camera=False)
        except ImportError:  # pyarrow missing
            return {}
        city = log.map_name.split("_")[0] if log.map_name else d.name[:8]
        out[f"av2_{city}_{d.name[:4]}"] = cut_scenes(_placeholder_camera(log))[0][::every]
    return out


def vocabulary(k: int, rng: np.random.Generator, v0: float = 10.0) -> np.ndarray:
    """K constant-curvature/constant-acceleration trajectories (K, 8, 3) at 0.5 s, rear-axle frame."""
    from bank.augment import constant_curvature_trajectories

    kappa = rng.uniform(-0.06, 0.06, k)
    acc = rng.uniform(-6.0, 3.0, k)
    return constant_curvature_trajectories(kappa, acc, v0)[:, 4::5]


def scene_kinds(kinds: tuple[str, ...], av2_root: Path) -> dict[str, list[tuple[PlainScene, EgoSpec]]]:
    """Scenes per kind: ``straight``, ``curve``, ``intersection`` and one ``av2_*`` kind per Argoverse 2 log."""
    out: dict[str, list[tuple[PlainScene, EgoSpec]]] = {}
    if "straight" in kinds:
        out["straight"] = [(synthetic_scene(32, np.random.default_rng(0)), PACIFICA)]
    if "curve" in kinds:
        out["curve"] = [(curve_scene(32, np.random.default_rng(0)), PACIFICA)]
    if "intersection" in kinds:
        sc = synth_scenes("junction_straight")
        out["intersection"] = [(s.world, s.ego_spec) for s in sc[2::4]]
    if "av2" in kinds:
        for name, sc in av2_scenes(av2_root).items():
            out[name] = [(s.world, s.ego_spec) for s in sc]
        if not any(k.startswith("av2") for k in out):
            print(f"AV2: no logs under {av2_root} (or pyarrow missing): skipped")
    return out


def measure(scene: PlainScene, ego: EgoSpec, cands: np.ndarray, repeat: int) -> dict[str, float]:
    """Median CPU seconds per stage (context + score) over ``repeat`` runs, and the traced peak memory (MB)."""
    build_context(scene, ego=ego)  # warm the caches (savgol / LQR operators, FCL)
    rows = []
    for _ in range(repeat):
        c0 = time.process_time()
        ctx = build_context(scene, ego=ego)
        c1 = time.process_time()
        lab = score(ctx, cands)
        c2 = time.process_time()
        tm = lab.timings_s
        wall = {k: float(tm.get(k, 0.0)) for k in ("simulation", "map", "collision", "ttc")}
        total_w = float(tm.get("total", sum(wall.values())))
        f = (c2 - c1) / total_w if total_w > 0 else 1.0
        row = {"context": c1 - c0} | {k: v * f for k, v in wall.items()}
        row["aggregation"] = (c2 - c1) - sum(row[k] for k in wall)
        row["total"] = c2 - c0
        rows.append(row)
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    # The context of the same scene as read from a shard written by convert, whose PDM-Closed reference is stored
    # (planned once per scene at convert time): what label, mine and eval pay per scene.
    stored = with_reference(stored_world(scene), ego)
    build_context(stored, ego=ego)
    cached = []
    for _ in range(repeat):
        c0 = time.process_time()
        build_context(stored, ego=ego)
        cached.append(time.process_time() - c0)
    med["context_cached"] = float(np.median(cached))
    med["total_cached"] = med["total"] - med["context"] + med["context_cached"]
    tracemalloc.start()
    lab = score(build_context(scene, ego=ego), cands)
    med["peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    med["fcl_calls"] = float(lab.timings_s.get("fcl_calls", 0))
    return med


WARM_UP_S = 3.0


def warm_up(kinds: dict[str, list[tuple[PlainScene, EgoSpec]]], seconds: float = WARM_UP_S) -> None:
    """Label the first scene of every kind for ``seconds`` before measuring: the compiled kernels are loaded (or
    compiled, on the first run after an install) and the core has reached its steady clock, so the first rows are
    not slower than the rest (they were, by up to 40 %)."""
    cands = vocabulary(1024, np.random.default_rng(0))
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        for scenes in kinds.values():
            scene, ego = scenes[0]
            score(build_context(scene, ego=ego), cands)


def label_table(kinds: dict[str, list[tuple[PlainScene, EgoSpec]]], ks: list[int], repeat: int) -> None:
    warm_up(kinds)
    print(f"seconds per scene (CPU, one core, median of {repeat}); split: " + " / ".join(STAGES))
    print("ctx(conv) / s/sc(conv): the context and total with the PDM-Closed reference stored by convert (the label, "
          "mine and eval stages on convert's shards)")
    head = f"{'kind':<18}{'K':>6} " + "".join(f"{s[:7]:>9}" for s in STAGES) + f"{'s/scene':>9}{'cand/s':>9}" \
        f"{'peak MB':>9}{'FCL':>7}{'ctx(conv)':>10}{'s/sc(conv)':>11}"
    print(head)
    for name, scenes in kinds.items():
        for k in ks:
            per = []
            cands = vocabulary(k, np.random.default_rng(k))  # one vocabulary for every scene, as the label stage
            for scene, ego in scenes:
                per.append(measure(scene, ego, cands, repeat if k <= 4096 else max(1, (repeat + 1) // 2)))
            m = {key: float(np.mean([p[key] for p in per])) for key in per[0]}
            print(f"{name:<18}{k:>6} " + "".join(f"{m[s]:9.4f}" for s in STAGES)
                  + f"{m['total']:9.4f}{k / m['total']:9.0f}{m['peak_mb']:9.1f}{m['fcl_calls']:7.0f}"
                  + f"{m['context_cached']:10.4f}{m['total_cached']:11.4f}", flush=True)


def worker_scaling(num_scenes: int, k: int) -> None:
    """The label stage (``run_label``) on a synthetic shard directory: inline vs 2 process workers (vs Ray)."""
    from pipeline.formats.shard import write_shard_dir
    from pipeline.stages.label import LabelStageConfig, run_label

    per_shard = 8
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        groups, i = [], 0
        while sum(len(g[2]) for g in groups) < num_scenes:
            sc = synth_scenes(("straight", "curve", "junction_straight", "turn_left")[i % 4], index=i)[:per_shard]
            groups.append(("train", f"log{i:03d}", sc))
            i += 1
        write_shard_dir(root / "shards", groups)
        n = sum(len(g[2]) for g in groups)
        v = vocabulary(k, np.random.default_rng(0))
        np.save(root / "vocab.npy", v)
        print(f"label stage, {n} scenes in {len(groups)} shards, K={k} (+ expert), wall time:")
        compare_workers(n, lambda j, kw: run_label(root / "shards", root / "vocab.npy", root / f"labels{j}",
                                                   LabelStageConfig(force=True, **kw)))


def compare_workers(n: int, run: Callable[[int, dict], object]) -> None:
    """Time ``run(j, kwargs)`` (a stage run into its own output ``j``) inline, with 2 process workers and, when Ray is
    installed, 2 Ray workers on a local 2-CPU instance, twice: first on fresh Ray workers (each imports the stage's
    modules, torch included for ``mine``, and loads the kernels in its first task: what one CLI stage run pays),
    then on the same, warm workers (what every later stage of one Ray driver pays); one line per run
    (:func:`_report_run`)."""
    runs = [("1 worker (inline)", {}), ("2 workers (process)", dict(workers=2))]
    try:
        import ray

        runs += [("2 workers (ray, fresh)", dict(workers=2, backend="ray")),
                 ("2 workers (ray, warm)", dict(workers=2, backend="ray"))]
    except ImportError:
        ray = None
    base = None
    for j, (label, kw) in enumerate(runs):
        if kw.get("backend") == "ray" and not ray.is_initialized():
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        cpu0 = _cpu_s()
        t = time.perf_counter()
        run(j, kw)
        wall = time.perf_counter() - t
        base = _report_run(label, j, n, wall, _cpu_s() - cpu0, base, kw.get("backend") == "ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (pool workers)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _report_run(label: str, j: int, n: int, wall: float, cpu: float, base: tuple[float, float] | None,
                ray_run: bool) -> tuple[float, float]:
    """One line of the worker comparison; ``base`` = (scenes/s, CPU s) of the one-worker run.

    Besides the wall-clock ratio, the CPU ratio (one-worker CPU / all CPU of the run, parent + workers) says how much
    work parallelism adds (start-up, imports, per-worker caches): on two otherwise idle cores the two-worker
    speed-up is at most 2 x that ratio, less any load imbalance. Ray's workers are not children of this process, so
    their CPU is not seen."""
    rate = n / wall
    base = base or (rate, cpu)
    note = ""
    if j:
        note = f"  = {rate / (2 * base[0]):.0%} of 2x one worker"
        if not ray_run:
            note += f"; CPU {cpu:.2f} s = {base[1] / cpu:.0%} useful"
    print(f"  {label:<24}{wall:8.2f} s  {rate:7.2f} scenes/s  (CPU {cpu:.2f} s){note}", flush=True)
    return base


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", default="512,4096,16384", help="comma-separated candidate counts")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--kinds", default="straight,curve,intersection,av2")
    ap.add_argument("--av2", type=Path, default=AV2_DEFAULT, help="Argoverse 2 logs (default ../shared/data/av2)")
    ap.add_argument("--workers", action="store_true", help="also measure the label stage with 1 vs 2 workers")
    ap.add_argument("--workers-only", action="store_true", help="only the worker scaling")
    ap.add_argument("--workers-scenes", type=int, default=144)
    ap.add_argument("--workers-k", type=int, default=4096)
    a = ap.parse_args(argv)
    if not a.workers_only:
        kinds = scene_kinds(tuple(a.kinds.split(",")), a.av2)
        for name, scenes in kinds.items():
            s = scenes[0][0]
            nv = int(np.diff(s.map_poly_offsets).sum())
            print(f"{name}: {len(scenes)} scene(s); first: {int(s.agent_valid.any(0).sum())} agents, "
                  f"{len(s.map_poly_layer)} polygons / {nv} vertices")
        label_table(kinds, [int(x) for x in a.k.split(",")], a.repeat)
    if a.workers or a.workers_only:
        worker_scaling(a.workers_scenes, a.workers_k)


if __name__ == "__main__":
    main()
