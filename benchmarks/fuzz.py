"""Fuzz the readers of logs, scene shards and shard indexes (the engine of tests/test_fuzz.py, at scale).

    python benchmarks/fuzz.py [--mutations 20000] [--seed 20240601] [--kinds log,shard,index]

Kinds: ``log`` (bytes of a 2 s MCAP log through read_log), ``shard`` (bytes of a two-scene shard tar through
load_index, iter_shard with and without scene ids, and SceneDataset), ``index`` (the shard's .idx.npy: bad entries,
rows, dtypes, shapes, formats and byte damage), and the two content kinds ``log-payload`` and ``shard-payload``
(invalid content rewritten with valid CRCs; see tests/test_fuzz.py). Prints per kind: mutations, rejected with the
expected error, accepted identical, accepted different (must be 0), invalid accepted (must be 0), unhandled
exceptions (must be 0) and throughput; exits 1 when a must-be-0 count is not.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("DAWAM_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.test_fuzz and tests.conftest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mutations", type=int, default=20000, help="mutations per artefact kind (default 20000)")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: the test suite's)")
    ap.add_argument("--kinds", default="log,shard,index",
                    help="comma-separated kinds: log, shard, index, log-payload, shard-payload, or 'all' "
                         "(default log,shard,index)")
    ap.add_argument("--examples", type=int, default=5, help="failing mutations to print per kind")
    args = ap.parse_args(argv)

    from tests.test_fuzz import KINDS, SEED, run_kind

    kinds = list(KINDS) if args.kinds == "all" else [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or args.mutations < 1:
        ap.error(f"unknown kinds {unknown} (choose from {', '.join(KINDS)})" if unknown else "--mutations must be >= 1")
    seed = SEED if args.seed is None else args.seed
    print(f"seed {seed}, {args.mutations} mutations per kind")
    failed = False
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dawam-fuzz-") as tmp:
        for kind in kinds:
            c = run_kind(kind, args.mutations, seed, Path(tmp))
            print(c.line(), flush=True)
            bad = c.unhandled or c.different or c.invalid or (kind == "shard-payload" and c.rejected != c.mutations)
            if bad:
                failed = True
                for e in c.examples[:args.examples]:
                    print(f"    {e}")
    print(f"total {time.perf_counter() - t0:.1f} s: {'FAILED' if failed else 'ok'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
