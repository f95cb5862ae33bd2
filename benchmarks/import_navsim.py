"""import-navsim throughput on the NAVSIM fixture: restricted vs plain unpickling, nuPlan map reads (whole map and
an R-tree window), one log -> LogSegment, and the MCAP write.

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
    from pipeline.sources.navsim.openscene import import_openscene_log
    from pipeline.sources.navsim.pickles import load_pickle

    fx = args.fixture
    pkl = fx / "navsim_logs" / "navfix1" / f"{LOG}.pkl"
    gpkg = map_path(fx / "maps", "us-nv-las-vegas-strip")
    data = pkl.read_bytes()
    res = import_openscene_log(pkl, maps_root=fx / "maps", sensor_blobs=fx / "sensor_blobs" / "navfix1")
    x, y = res.log.ego_xyz_m[0, :2]
    window = (x - 120.0, y - 120.0, x + 120.0, y + 120.0)
    rows = [
        ("restricted load_pickle", lambda: load_pickle(pkl)),
        ("map: open + read whole map", lambda: NuPlanMap(gpkg).read()),
        ("map: open + read 240 m window", lambda: NuPlanMap(gpkg).read(window)),
        ("import_openscene_log (map cached, with CAM_F0)",
         lambda: import_openscene_log(pkl, maps_root=fx / "maps", sensor_blobs=fx / "sensor_blobs" / "navfix1")),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        rows.append(("write_log (MCAP)", lambda: write_log(res.log, Path(tmp) / "a.mcap")))
        print(f"{len(data) / 1e3:.0f} kB pickle, {len(res.log.pose_time_ns)} frames, "
              f"{len(res.log.map.lanes)} lanes; median of {args.repeat}")
        for name, fn in rows:
            print(f"  {name:<50} {1e3 * _median_s(fn, args.repeat):8.2f} ms")


if __name__ == "__main__":
    main()
