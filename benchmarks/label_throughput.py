"""PDM label throughput on one core: a synthetic multi-lane scene with traffic and a K-trajectory vocabulary.

Run: ``python benchmarks/label_throughput.py`` (about a minute). Prints candidates/s and seconds per scene split into
simulation, map, collision (NC) and TTC time, then how the time grows with K and with the number of agents.
Options: ``--k 8192 --agents 32 --repeat 3 --quick`` (``--quick``: skip the growth sweeps).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core, before numpy loads its BLAS

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.pdm import build_context, score  # noqa: E402
from pipeline.types import PlainScene  # noqa: E402

LANE_W = 3.5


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


def vocabulary(k: int, rng: np.random.Generator, v0: float = 10.0) -> np.ndarray:
    """K constant-curvature/constant-acceleration trajectories (K, 8, 3) at 0.5 s, rear-axle frame."""
    kappa = rng.uniform(-0.06, 0.06, k)
    acc = rng.uniform(-6.0, 3.0, k)
    t = np.arange(1, 41) * 0.1
    v = np.maximum(v0 + acc[:, None] * t, 0.0)
    s = np.cumsum(v * 0.1, axis=1)
    th = kappa[:, None] * s
    x = np.cumsum(v * 0.1 * np.cos(th - kappa[:, None] * v * 0.05), axis=1)
    y = np.cumsum(v * 0.1 * np.sin(th - kappa[:, None] * v * 0.05), axis=1)
    return np.stack([x, y, th], -1)[:, 4::5]


def timed(ctx, cands, repeat: int) -> tuple[float, dict]:
    """Best of ``repeat`` runs by process CPU time (robust to a shared machine); wall time kept alongside."""
    best, best_t = np.inf, {}
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        lab = score(ctx, cands)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        if cpu < best:
            best, best_t = cpu, dict(lab.timings_s)
            best_t["labels"], best_t["wall"] = lab, wall
    return best, best_t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=8192)
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="skip the K and agent-count sweeps")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    scene = synthetic_scene(a.agents, rng)
    t0 = time.perf_counter()
    ctx = build_context(scene)
    t_ctx = time.perf_counter() - t0
    cands = vocabulary(a.k, rng)
    score(ctx, cands[:64])  # warm caches (savgol operators, LQR operator)
    sec, tm = timed(ctx, cands, a.repeat)
    lab = tm.pop("labels")
    wall = tm.pop("wall")
    print(f"scene: {a.agents} agents, {ctx.polys.num} map polygons; context build {t_ctx:.3f} s "
          f"(incl. PDM-Closed-style reference)")
    print(f"K={a.k}: {sec:.3f} CPU s/scene ({wall:.3f} s wall), {a.k / sec:,.0f} candidates/s/core")
    print("  split (wall): " + ", ".join(f"{k} {v:.3f} s" for k, v in tm.items() if k not in ("total", "fcl_calls"))
          + f"; FCL narrowphase calls {tm['fcl_calls']}")
    print(f"  label stats: NC<1 {np.mean(lab.nc < 1):.2f}, DAC=0 {np.mean(lab.dac == 0):.2f}, "
          f"TTC=0 {np.mean(lab.ttc == 0):.2f}, C=0 {np.mean(lab.c == 0):.2f}, mean PDMS {lab.pdms.mean():.3f}")
    av2_benchmark(cands, a.repeat)
    if a.quick:
        return
    print("growth with K (agents fixed; stage split in wall seconds):")
    for k in (256, 1024, 4096, 8192, 16384):
        s, t = timed(ctx, vocabulary(k, np.random.default_rng(k)), 1 if k > 8192 else 2)
        print(f"  K={k:6d}: {s:.3f} CPU s  ({k / s:,.0f} cand/s)  sim {t['simulation']:.3f} map {t['map']:.3f} "
              f"nc {t['collision']:.3f} ttc {t['ttc']:.3f}")
    print(f"growth with agents (K={a.k}):")
    for n in (0, 8, 32, 64, 128):
        c = build_context(synthetic_scene(n, np.random.default_rng(n)))
        s, t = timed(c, cands, 1)
        print(f"  N={n:4d}: {s:.3f} CPU s  ({a.k / s:,.0f} cand/s)  nc {t['collision']:.3f} ttc {t['ttc']:.3f} "
              f"fcl {t['fcl_calls']}")


def av2_benchmark(cands: np.ndarray, repeat: int) -> None:
    """The same vocabulary on the real Argoverse 2 scenes (../shared/data/av2), when present."""
    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "av2"
    try:
        from pipeline.scenes import cut_scenes
        from pipeline.sources.av2 import import_av2_log
    except ImportError:
        return
    logs = sorted(p for p in root.iterdir() if p.is_dir()) if root.exists() else []
    if not logs:
        print("AV2: ../shared/data/av2 not found, skipped")
        return
    try:
        scenes = [s for d in logs for s in cut_scenes(import_av2_log(d))[0][::6]]
    except ImportError as e:  # pyarrow missing
        print(f"AV2: skipped ({e})")
        return
    ctx_s, score_s, n_agents = [], [], []
    for sc in scenes:
        c0 = time.process_time()
        ctx = build_context(sc.world, ego=sc.ego_spec)
        ctx_s.append(time.process_time() - c0)
        sec, _ = timed(ctx, cands, max(1, repeat - 1))
        score_s.append(sec)
        n_agents.append(int(sc.world.agent_valid.any(0).sum()))
    k = len(cands)
    print(f"AV2: {len(scenes)} scenes ({np.mean(n_agents):.0f} agents on average): context {np.mean(ctx_s):.3f} CPU s, "
          f"K={k} {np.mean(score_s):.3f} CPU s/scene = {k / np.mean(score_s):,.0f} candidates/s/core")


if __name__ == "__main__":
    main()
