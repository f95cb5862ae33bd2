"""Benchmark bank retrieval and k-means on synthetic kinematic trajectories, one CPU thread.

    python benchmarks/retrieval.py [--queries 2000] [--banks 20000,100000] [--ks 256,1024,4096,8192]
                                   [--kmeans-iters 10] [--device cpu] [--quick]

Prints queries/s for ``knn(k=16)`` and ``radius(r=1.0 m, max_results=512)`` under each distance, and the k-means
time (k-means++ init plus capped Lloyd iterations) for each K on a 20k bank, with the coverage reached.
The trajectories: initial speed U(0, 15) m/s (10 % standing still, all-zero futures, as in real logs), acceleration
N(0, 1) m/s^2, yaw rate N(0, 0.15) rad/s, integrated at 10 Hz and sampled at 2 Hz. Queries are fresh draws.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bank.augment import resample_10hz_to_2hz  # noqa: E402
from bank.kmeans import build_vocabulary, coverage  # noqa: E402
from bank.retrieval import DISTANCES, Retriever  # noqa: E402


def synthetic_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 8, 3) float32 rear-axle futures at 0.5 .. 4.0 s."""
    v0 = rng.uniform(0, 15, n) * (rng.random(n) >= 0.1)
    acc = rng.normal(0, 1, n) * (v0 > 0)
    w = rng.normal(0, 0.15, n) * (v0 > 0)
    t = np.arange(1, 41) * 0.1
    speed = np.maximum(v0[:, None] + acc[:, None] * t, 0.0)
    yaw = w[:, None] * t
    x = np.cumsum(speed * np.cos(yaw) * 0.1, axis=1)
    y = np.cumsum(speed * np.sin(yaw) * 0.1, axis=1)
    return resample_10hz_to_2hz(np.stack([x, y, yaw], axis=-1)).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--banks", default="20000,100000", help="bank sizes for retrieval")
    ap.add_argument("--ks", default="256,1024,4096,8192", help="vocabulary sizes for k-means (on a 20k bank)")
    ap.add_argument("--kmeans-iters", type=int, default=10, help="Lloyd iteration cap for the benchmark")
    ap.add_argument("--device", default="cpu", help="k-means device (retrieval is CPU)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    banks = [int(b) for b in args.banks.split(",")]
    ks = [int(k) for k in args.ks.split(",")]
    nq = args.queries
    if args.quick:
        banks, ks, nq = [5000], [64, 256], 300

    print(f"torch {torch.__version__}, 1 thread, {nq} queries")
    print(f"{'bank':>8} {'distance':>8} {'build s':>8} {'knn16 q/s':>10} {'radius q/s':>11} {'mean hits':>10}")
    for n in banks:
        bank = synthetic_poses(n, rng)
        queries = synthetic_poses(nq, rng)
        for distance in DISTANCES:
            t0 = time.perf_counter()
            ret = Retriever(bank, distance)
            t1 = time.perf_counter()
            ret.knn(queries, 16)
            t2 = time.perf_counter()
            found = ret.radius(queries, 1.0, max_results=512)
            t3 = time.perf_counter()
            hits = np.mean([len(d) for d, _ in found])
            print(f"{n:>8} {distance:>8} {t1 - t0:>8.2f} {nq / (t2 - t1):>10.0f} {nq / (t3 - t2):>11.0f} {hits:>10.1f}")

    n = 20000 if not args.quick else 5000
    bank = synthetic_poses(n, rng)
    print(f"\nk-means on {n} trajectories (flattened 8x3), device {args.device}, <= {args.kmeans_iters} Lloyd iters")
    print(f"{'K':>6} {'total s':>8} {'iters':>6} {'s/iter':>7} {'ADE p50':>8} {'ADE p90':>8} {'ADE max':>8}")
    for k in ks:
        if k > n:
            continue
        t0 = time.perf_counter()
        vocab, res = build_vocabulary(bank, k, seed=args.seed, iters=args.kmeans_iters, device=args.device,
                                      return_result=True)
        total = time.perf_counter() - t0
        cov = coverage(bank, vocab)
        per = total / max(res.iterations, 1)
        print(f"{k:>6} {total:>8.2f} {res.iterations:>6} {per:>7.2f} {cov['p50']:>8.3f} {cov['p90']:>8.3f} "
              f"{cov['max']:>8.3f}")


if __name__ == "__main__":
    main()
