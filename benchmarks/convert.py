"""Convert throughput (scenes/s per core, MB per scene) and synth rendering (frames/s per core at 512×256).

    python benchmarks/convert.py [--logs 4] [--duration-s 20]

Runs single-threaded (one core). Targets: convert ≥ 100 scenes/s/core, rendering ≥ 50 frames/s/core.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("DAWAM_NO_PROGRESS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--duration-s", type=float, default=20.0)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from pipeline.formats.shard import write_shard
    from pipeline.log import read_log, write_log
    from pipeline.render.camera import render_log_camera
    from pipeline.scenes import cut_scenes
    from pipeline.sources.synth import SynthConfig
    from pipeline.sources.synth.generate import simulate

    cfg = SynthConfig(duration_s=args.duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_p = Path(tmp)
        render_s = frames = 0.0
        sim_s = 0.0
        paths = []
        for i in range(args.logs):
            t0 = time.perf_counter()
            log, _ = simulate(0, i, cfg)
            sim_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            log = render_log_camera(log, jpeg_quality=cfg.jpeg_quality)
            render_s += time.perf_counter() - t0
            frames += len(log.image_jpeg)
            p = tmp_p / f"log_{i}.mcap"
            write_log(log, p)
            paths.append(p)
        read_s = cut_s = write_s = 0.0
        scenes = 0
        nbytes = 0
        for p in paths:
            t0 = time.perf_counter()
            log = read_log(p)
            t1 = time.perf_counter()
            sc, _ = cut_scenes(log)
            t2 = time.perf_counter()
            out = tmp_p / f"{p.stem}.tar"
            write_shard(out, sc)
            t3 = time.perf_counter()
            read_s += t1 - t0
            cut_s += t2 - t1
            write_s += t3 - t2
            scenes += len(sc)
            nbytes += out.stat().st_size
        total = read_s + cut_s + write_s
        print(f"synth: {args.logs} logs × {args.duration_s:.0f} s, simulation {sim_s / args.logs:.2f} s/log")
        print(f"render: {frames:.0f} frames 512×256 (render + JPEG) in {render_s:.2f} s = "
              f"{frames / render_s:.1f} frames/s/core (target ≥ 50)")
        print(f"convert: {scenes} scenes in {total:.2f} s = {scenes / total:.1f} scenes/s/core (target ≥ 100); "
              f"read {read_s:.2f} s, cut {cut_s:.2f} s, write {write_s:.2f} s")
        print(f"shards: {nbytes / scenes / 1e6:.3f} MB per scene")


if __name__ == "__main__":
    main()
