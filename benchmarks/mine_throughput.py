"""Hard-negative mining throughput on one core: scenes/s with a bank of >= 20,000 trajectories, and worker scaling.

Run: ``python benchmarks/mine_throughput.py`` (``--scenes 48 --bank 20000 --max-retrieved 512 --repeat 3``;
``--workers`` adds the 1- vs 2-worker comparison, ``--shards DIR`` mines an existing shard directory instead of
synthetic scenes). Target: >= 30 scenes/s/core with up to 512 retrieved neighbours labelled per scene.

Scenes come from ``pipeline.sources.synth`` logs of every scenario (camera off; a 1-pixel placeholder JPEG per pose
time lets ``cut_scenes`` keep them: mining never reads images). The bank holds every scene's expert plus a dense grid
of lateral / progress / heading perturbations of it, so that most scenes have hundreds of entries within ``eps_geo``.
Everything runs through the real stage, ``pipeline.stages.mine.run_mine``; retrieval, ``build_context`` and
``score`` are wrapped with CPU timers to split the time (``score``'s own stage split is scaled to its CPU time).
Times are process CPU seconds with one BLAS/OpenMP/torch thread, medians of ``--repeat`` runs; the worker
comparison is wall time (it needs both cores), on a larger set of shards (``--workers-scenes``).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core, before numpy loads its BLAS
os.environ.setdefault("DAWAM_NO_PROGRESS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

torch.set_num_threads(1)

from label_throughput import compare_workers, synth_scenes  # noqa: E402

import pipeline.pdm as pdm  # noqa: E402
from bank.augment import augment_experts  # noqa: E402
from bank.io import write_bank  # noqa: E402
from bank.retrieval import Retriever  # noqa: E402
from bank.schema import SourceKind  # noqa: E402
from pipeline.formats.shard import iter_shard, list_shards, stored_world, write_shard_dir  # noqa: E402
from pipeline.mining import MineConfig  # noqa: E402
from pipeline.pdm.score import with_reference  # noqa: E402
from pipeline.stages.mine import run_mine  # noqa: E402

SCENARIOS = ("straight", "lane_change", "curve", "turn_left", "turn_right", "junction_straight", "stop_behind",
             "ped_crossing")
SPLIT = ("retrieval", "context", "simulation", "map", "collision", "ttc", "aggregation", "rest")


def synthetic_shards(root: Path, num_scenes: int, per_shard: int = 8, pdm_reference: bool = True) -> Path:
    """A shard directory of ``num_scenes`` synthetic scenes, ``per_shard`` per shard (one log each); with
    ``pdm_reference`` each scene's PDM-Closed reference is stored as ``convert`` stores it."""
    groups, total, i = [], 0, 0
    while total < num_scenes:
        sc = synth_scenes(SCENARIOS[i % len(SCENARIOS)], index=i)[:min(per_shard, num_scenes - total)]
        if pdm_reference:
            sc = [dataclasses.replace(s, world=with_reference(stored_world(s.world), s.ego_spec)) for s in sc]
        groups.append(("train", f"synth_{i:04d}", sc))
        total += len(sc)
        i += 1
    return write_shard_dir(root, groups)


def dense_bank(shard_dir: Path, out: Path, min_size: int) -> int:
    scenes = [s for e in list_shards(shard_dir) for s in iter_shard(e.path)]
    p10 = np.stack([s.expert_future_10hz for s in scenes]).astype(np.float64)
    meta = {"log_id": np.array([s.obs.log_id for s in scenes]), "scene_id": np.array([s.scene_id for s in scenes]),
            "speed_mps": np.array([float(s.obs.ego_status[0]) for s in scenes], np.float32),
            "command": np.array([s.obs.driving_command for s in scenes], np.int8),
            "kind": np.full(len(scenes), int(SourceKind.EXPERT), np.int8),
            "param": np.zeros(len(scenes), np.float32)}
    per = max(3, int(np.ceil(min_size / len(scenes))) - 1)  # copies per expert
    n_rest = max(1, per // 4)
    n_lat = per - 2 * n_rest
    p2, p10a, meta_a = augment_experts(
        p10, meta, mirrored=False, lateral_offsets_m=np.linspace(-1.8, 1.8, n_lat).tolist(),
        longitudinal_scales=np.linspace(0.8, 1.2, n_rest).tolist(),
        heading_offsets_rad=np.linspace(-0.06, 0.06, n_rest).tolist())
    write_bank(out, p2, p10a, meta_a)
    return len(p2)


class _Timers:
    """CPU-time wrappers around retrieval, ``build_context`` and ``score`` (installed once)."""

    def __init__(self) -> None:
        self.t: dict[str, float] = defaultdict(float)
        self.candidates = 0
        build, score, radius = pdm.build_context, pdm.score, Retriever.radius

        def build_w(*a, **k):
            c = time.process_time()
            try:
                return build(*a, **k)
            finally:
                self.t["context"] += time.process_time() - c

        def score_w(ctx, cands, *a, **k):
            c = time.process_time()
            lab = score(ctx, cands, *a, **k)
            cpu = time.process_time() - c
            tm = lab.timings_s
            wall = {s: float(tm.get(s, 0.0)) for s in ("simulation", "map", "collision", "ttc")}
            f = cpu / tm["total"] if tm.get("total") else 1.0
            for s, v in wall.items():
                self.t[s] += v * f
            self.t["aggregation"] += cpu - sum(wall.values()) * f
            self.candidates += len(lab)
            return lab

        def radius_w(*a, **k):
            c = time.process_time()
            try:
                return radius(*a, **k)
            finally:
                self.t["retrieval"] += time.process_time() - c

        pdm.build_context, pdm.score, Retriever.radius = build_w, score_w, radius_w

    def reset(self) -> None:
        self.t.clear()
        self.candidates = 0


def mine_once(shard_dir: Path, bank_dir: Path, out: Path, cfg: MineConfig, timers: _Timers) -> dict:
    timers.reset()
    c0, w0 = time.process_time(), time.perf_counter()
    man = run_mine(shard_dir, bank_dir, out, cfg)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    n = man["counts"]["scenes"]
    row = {k: timers.t.get(k, 0.0) / n for k in SPLIT if k != "rest"}
    row["rest"] = cpu / n - sum(row.values())
    row.update(total=cpu / n, wall=wall / n, scenes=n, candidates=timers.candidates / n, counts=man["counts"])
    return row


def worker_scaling(root: Path, num_scenes: int, bank_min: int, max_retrieved: int) -> None:
    """``run_mine`` inline vs 2 process workers (vs Ray on a local 2-CPU instance), wall time."""
    shard_dir = synthetic_shards(root / "wshards", num_scenes)
    bank_dir = root / "wbank"
    dense_bank(shard_dir, bank_dir, bank_min)
    n_shards = len(list_shards(shard_dir))
    print(f"mine stage, {num_scenes} scenes in {n_shards} shards, bank >= {bank_min}, wall time:")
    compare_workers(num_scenes, lambda j, kw: run_mine(shard_dir, bank_dir, root / f"wneg{j}",
                                                       MineConfig(max_retrieved=max_retrieved, force=True, **kw)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=48, help="synthetic scenes to mine")
    ap.add_argument("--bank", type=int, default=20000, help="minimum bank size")
    ap.add_argument("--max-retrieved", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--shards", type=Path, default=None, help="mine this shard directory instead")
    ap.add_argument("--workers", action="store_true", help="also compare 1 vs 2 workers (wall time)")
    ap.add_argument("--workers-only", action="store_true")
    ap.add_argument("--workers-scenes", type=int, default=960)
    ap.add_argument("--no-pdm-reference", action="store_true",
                    help="shards without the PDM-Closed reference convert stores (mining then plans it per scene)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if not args.workers_only:
            shard_dir = args.shards or synthetic_shards(root / "shards", args.scenes,
                                                        pdm_reference=not args.no_pdm_reference)
            print(f"PDM-Closed reference: {'planned by mining' if args.no_pdm_reference else 'stored by convert'}")
            n_bank = dense_bank(shard_dir, root / "bank", args.bank)
            timers = _Timers()
            cfg = MineConfig(max_retrieved=args.max_retrieved, force=True)
            mine_once(shard_dir, root / "bank", root / "warm", cfg, timers)  # imports, bank load, caches
            rows = [mine_once(shard_dir, root / "bank", root / f"neg{r}", cfg, timers) for r in range(args.repeat)]
            med = {k: float(np.median([r[k] for r in rows])) for k in (*SPLIT, "total", "wall", "candidates")}
            tracemalloc.start()
            mine_once(shard_dir, root / "bank", root / "negmem", cfg, timers)
            peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            c = rows[0]["counts"]
            n = rows[0]["scenes"]
            print(f"bank {n_bank} trajectories; {n} scenes; labelled per scene: "
                  f"{c['bank_candidates'] / n:.0f} bank + {c['perturb_candidates'] / n:.0f} perturbed + expert "
                  f"(max_retrieved {args.max_retrieved}); negatives {c['negatives']} in "
                  f"{c['scenes_with_negatives']}/{n} scenes, per kind {c['per_kind']}")
            print(f"ms per scene (CPU, one core, median of {args.repeat}): "
                  + ", ".join(f"{k} {1000 * med[k]:.1f}" for k in SPLIT))
            labelling = med["total"] - med["retrieval"] - med["rest"]
            print(f"throughput: {1 / med['total']:.1f} scenes/s/core ({1000 * med['total']:.1f} CPU ms/scene, "
                  f"{1000 * med['wall']:.1f} ms wall), {med['candidates'] / labelling:,.0f} candidates/s in context + "
                  f"scoring; peak traced memory {peak:.1f} MB (target >= 30 scenes/s/core)")
        if args.workers or args.workers_only:
            worker_scaling(root, args.workers_scenes, args.bank, args.max_retrieved)


if __name__ == "__main__":
    main()
