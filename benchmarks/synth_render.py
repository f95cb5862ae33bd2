"""Synthetic-log and camera benchmark: frames/s for rendering + JPEG encoding on one core, and generate_log time.

Run: ``python benchmarks/synth_render.py [--logs 3] [--duration-s 20]`` (single process; pin to one core with
``taskset -c 0`` for a per-core figure).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.render.camera import FrontRenderer, default_camera, encode_jpeg
from pipeline.sources.synth import SynthConfig, generate_log, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=3, help="logs to simulate and render")
    ap.add_argument("--duration-s", type=float, default=20.0, help="log length")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=256)
    args = ap.parse_args()
    cfg = SynthConfig(duration_s=args.duration_s, camera=False, image_width=args.width, image_height=args.height)
    cam = default_camera(args.width, args.height)
    sim_s, render_s, jpeg_s, frames, jpeg_bytes = 0.0, 0.0, 0.0, 0, 0
    for i in range(args.logs):
        t = time.perf_counter()
        log, info = simulate(0, i, cfg)
        sim_s += time.perf_counter() - t
        r = FrontRenderer(cam, log.map)
        for k in range(len(log.pose_time_ns)):
            pose = np.array([log.ego_xyz_m[k, 0], log.ego_xyz_m[k, 1], log.ego_yaw_rad[k]])
            t = time.perf_counter()
            img = r.render(pose, 0.0, log.agents.frame(k))
            t1 = time.perf_counter()
            jpeg_bytes += len(encode_jpeg(img, 90))
            jpeg_s += time.perf_counter() - t1
            render_s += t1 - t
            frames += 1
        print(f"log {i} ({info['scenario']}): {info['agents']} agents, {len(log.pose_time_ns)} frames")
    t = time.perf_counter()
    generate_log(0, 0, SynthConfig(duration_s=args.duration_s, image_width=args.width, image_height=args.height))
    full_s = time.perf_counter() - t
    print(f"simulation: {sim_s / args.logs:.2f} s per {args.duration_s:g}-s log (no camera)")
    print(f"render {args.width}x{args.height}: {frames / render_s:.0f} frames/s; render + JPEG: "
          f"{frames / (render_s + jpeg_s):.0f} frames/s on one core; {jpeg_bytes / frames / 1024:.1f} KiB/frame")
    print(f"generate_log with camera: {full_s:.2f} s per {args.duration_s:g}-s log")


if __name__ == "__main__":
    main()
