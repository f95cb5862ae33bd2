"""Hard-negative mining throughput on one core: scenes/s with a bank of >= 20,000 trajectories.

Run: ``python benchmarks/mine_throughput.py`` (``--scenes 24 --bank 20000 --max-retrieved 512``; ``--shards DIR``
mines an existing shard directory instead of synthetic scenes). Target: >= 20 scenes/s/core for up to 512 retrieved
neighbours per scene.

Scenes come from ``pipeline.synth`` logs (camera off; a 1-pixel placeholder JPEG per pose time lets ``cut_scenes``
keep them: mining never reads images). The bank holds every scene's expert plus a dense grid of lateral / progress /
heading perturbations of it, so that most scenes have hundreds of entries within ``eps_geo``. Everything runs through
``run_mine`` (workers=0); ``build_context``, ``score`` and retrieval are wrapped with timers to split the time.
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
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

import pipeline.pdm as pdm  # noqa: E402
from bank.augment import augment_experts  # noqa: E402
from bank.io import write_bank  # noqa: E402
from bank.retrieval import Retriever  # noqa: E402
from bank.schema import SourceKind  # noqa: E402
from dawam_core.manifest import write_manifest
from pipeline.formats.shard import iter_shard, list_shards, write_shard
from pipeline.mining import MineConfig
from pipeline.scenes import cut_scenes  # noqa: E402
from pipeline.stages.mine import run_mine

TIMES: dict[str, float] = defaultdict(float)


def _timed(name: str, fn):
    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            TIMES[name] += time.perf_counter() - t
    return wrapper


def synthetic_shards(root: Path, num_scenes: int) -> Path:
    from pipeline.sources.synth import SynthConfig, generate_log

    ok, buf = cv2.imencode(".jpg", np.zeros((1, 1, 3), np.uint8))
    jpeg = buf.tobytes()
    cfg = SynthConfig(camera=False, duration_s=20.0)
    entries, total, i = [], 0, 0
    while total < num_scenes:
        log = generate_log(0, i, cfg)
        log = log.replace(image_time_ns=log.pose_time_ns.copy(), image_jpeg=(jpeg,) * len(log.pose_time_ns))
        scenes, _ = cut_scenes(log)
        scenes = scenes[: num_scenes - total]
        rel = f"shards/train/{log.log_id}.tar"
        write_shard(root / rel, scenes)
        entries.append({"file": rel, "split": "train", "log_id": log.log_id, "num_scenes": len(scenes),
                        "scene_ids": [s.obs.scene_id for s in scenes]})
        total += len(scenes)
        i += 1
    write_manifest(root, stage="convert", config={}, inputs={}, counts={}, extra={"shards": entries})
    return root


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=24, help="synthetic scenes to mine")
    ap.add_argument("--bank", type=int, default=20000, help="minimum bank size")
    ap.add_argument("--max-retrieved", type=int, default=512)
    ap.add_argument("--shards", type=Path, default=None, help="mine this shard directory instead")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        shard_dir = args.shards or synthetic_shards(root / "shards", args.scenes)
        n_bank = dense_bank(shard_dir, root / "bank", args.bank)
        pdm.build_context = _timed("build_context", pdm.build_context)
        pdm.score = _timed("score", pdm.score)
        Retriever.radius = _timed("retrieval", Retriever.radius)
        cfg = MineConfig(max_retrieved=args.max_retrieved)
        t = time.perf_counter()
        man = run_mine(shard_dir, root / "bank", root / "neg", cfg)
        wall = time.perf_counter() - t
    c = man["counts"]
    n = c["scenes"]
    per_scene = {k: v / max(n, 1) for k, v in TIMES.items()}
    rest = wall / max(n, 1) - sum(per_scene.values())
    print(f"bank {n_bank} trajectories; {n} scenes; mean labelled per scene: "
          f"{c['bank_candidates'] / max(n, 1):.0f} bank + {c['perturb_candidates'] / max(n, 1):.0f} perturbed "
          f"(max_retrieved {args.max_retrieved})")
    print(f"negatives {c['negatives']} in {c['scenes_with_negatives']}/{n} scenes; per kind {c['per_kind']}")
    print(f"throughput: {n / wall:.2f} scenes/s/core end to end "
          f"({1000 * wall / max(n, 1):.1f} ms/scene)")
    for k in ("retrieval", "build_context", "score"):
        print(f"  {k:<14}{1000 * per_scene.get(k, 0.0):9.1f} ms/scene")
    print(f"  {'rest':<14}{1000 * rest:9.1f} ms/scene  (shard decode, perturbation, selection, writing)")
    no_ctx = wall - TIMES["build_context"]
    print(f"without build_context: {n / max(no_ctx, 1e-9):.2f} scenes/s/core (target >= 20)")


if __name__ == "__main__":
    main()
