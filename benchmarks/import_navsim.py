"""import-navsim throughput on the NAVSIM fixture: restricted unpickling, nuPlan map reads (whole map and an R-tree
window), the metric-cache route of one scene, hashing the map file (what keys each log's unit), one log ->
LogSegment, the MCAP write, cutting NAVSIM's scenes and writing the shard; then scenes/s/core end to end
(import + write + convert of the log).

    python benchmarks/import_navsim.py [--fixture ../shared/data/navsim_fixture] [--repeat 20]

Single-threaded. Prints the median time of each step over ``--repeat`` runs (the map is re-opened each run, so the
map numbers include opening the GeoPackage and building the transformer).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("DAWAM_NO_PROGRESS", "1")

LOG = "2021.01.11.14.03.27_veh-41_01017_01240"


def _median_s(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixture", type=Path,
                    default=Path(__file__).resolve().parents[1].parent / "shared" / "data" / "navsim_fixture")
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()

    from pipeline.log import write_log
    from pipeline.sources.navsim.nuplan_map import NuPlanMap, map_path
    from pipeline.sources.navsim.openscene import import_openscene_log, read_scene_filter
    from pipeline.sources.navsim.pickles import load_pickle

    fx = args.fixture
    pkl = fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl"
    gpkg = map_path(fx / "maps", "us-nv-las-vegas-strip")
    data = pkl.read_bytes()
    flt = read_scene_filter(fx / "config" / "common" / "train_test_split" / "scene_filter" / "navfix1.yaml")
    res = import_openscene_log(pkl, maps_root=fx / "maps", sensor_blobs=fx / "sensor_blobs" / "navfix1",
                               scene_filter=flt)
    x, y = res.log.ego_xyz_m[0, :2]
    window = (x - 120.0, y - 120.0, x + 120.0, y + 120.0)
    rows = [
        ("restricted load_pickle", lambda: load_pickle(pkl)),
        ("map: open + read whole map", lambda: NuPlanMap(gpkg).read()),
        ("map: open + read 240 m window", lambda: NuPlanMap(gpkg).read(window)),
        ("import_openscene_log (map cached, with CAM_F0)",
         lambda: import_openscene_log(pkl, maps_root=fx / "maps", sensor_blobs=fx / "sensor_blobs" / "navfix1",
                                      scene_filter=flt)),
    ]
    from dawam_core.io import atomic_write_json, sha256_file
    from pipeline.formats.shard import write_shard
    from pipeline.scenes import cut_navsim_scenes
    from pipeline.sources.navsim.metric_cache import RouteGraph, plan_route
    from pipeline.sources.navsim.sidecar import read_navsim_sidecar

    graph = RouteGraph(NuPlanMap(gpkg).read(window))  # per log
    f0 = res.scenes[0].frame_idx
    pose0 = [res.log.ego_xyz_m[f0, 0], res.log.ego_xyz_m[f0, 1], res.log.ego_yaw_rad[f0]]
    rb = res.frames[f0]["roadblock_ids"]
    rows.insert(3, ("metric-cache route of one scene (plan_route)", lambda: plan_route(graph, pose0, rb)))
    rows.insert(4, (f"sha256 of map.gpkg ({gpkg.stat().st_size / 1e6:.1f} MB)", lambda: sha256_file(gpkg)))
    with tempfile.TemporaryDirectory() as tmp:
        mcap, side = Path(tmp) / "a.mcap", Path(tmp) / "a.navsim.json"
        write_log(res.log, mcap)
        atomic_write_json(side, res.sidecar())
        specs, _ = read_navsim_sidecar(side)
        scenes, _ = cut_navsim_scenes(res.log, specs)
        rows.append(("write_log (MCAP)", lambda: write_log(res.log, mcap)))
        rows.append((f"cut_navsim_scenes ({len(specs)} scenes)", lambda: cut_navsim_scenes(res.log, specs)))
        rows.append(("write_shard", lambda: write_shard(Path(tmp) / "s.tar", scenes)))
        print(f"{len(data) / 1e3:.0f} kB pickle, {len(res.log.pose_time_ns)} frames, "
              f"{len(res.log.map.lanes)} lanes, {len(res.scenes)} scenes; median of {args.repeat}")
        timed = {}
        for name, fn in rows:
            timed[name] = _median_s(fn, args.repeat)
            print(f"  {name:<50} {1e3 * timed[name]:8.2f} ms")
        # end to end per log: the import (map cached per process, as in a run), the MCAP, convert's read + cut +
        # shard; the map hash is paid once per run and process (the runner memoises it)
        from pipeline.log import read_log

        def end_to_end() -> None:
            r = import_openscene_log(pkl, maps_root=fx / "maps", sensor_blobs=fx / "sensor_blobs" / "navfix1",
                                     scene_filter=flt)
            write_log(r.log, mcap)
            sc, _ = cut_navsim_scenes(read_log(mcap), specs)
            write_shard(Path(tmp) / "s.tar", sc)

        t = _median_s(end_to_end, max(3, args.repeat // 4))
        print(f"  end to end per log (import, MCAP, read, cut, shard) {1e3 * t:8.2f} ms -> "
              f"{len(res.scenes) / t:.1f} scenes/s/core (fixture: {len(res.scenes)} scenes in a 40-frame log, "
              "64x32 camera frames)")


if __name__ == "__main__":
    main()
