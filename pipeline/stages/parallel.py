"""Run one function over independent work units (logs, shards) serially, in processes, or as Ray tasks.

Results come back in input order whatever the backend, so outputs do not depend on ``workers``. A unit that raises
is reported as a failure for that unit only; the others proceed.

Process workers are forked from the stage's process when it runs no other Python thread (Linux), so they start at
once with every module, compiled kernel and per-process cache (e.g. the mining bank) the stage already loaded;
spawned otherwise (``DAWAM_START_METHOD=spawn`` forces it), which costs each worker its imports (about 1 s for
``mine``, which needs torch). Each worker runs one BLAS, OpenMP and torch thread (torch's DataLoader workers do
the same): ``--workers`` processes, not ``--workers`` x cores threads, and a forked child never enters the parent's
OpenMP team.
"""

from __future__ import annotations

import os
import sys
import threading
import traceback
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

from dawam_core.console import eprint, progress

T = TypeVar("T")
R = TypeVar("R")

Backend = Literal["serial", "process", "ray"]


@dataclass(frozen=True)
class UnitResult(Generic[R]):
    """Outcome of one unit: ``value`` when ``ok``, otherwise ``error`` (a one-line reason) and ``trace``."""

    index: int
    ok: bool
    value: R | None = None
    error: str = ""
    trace: str = ""


def _run_one(fn: Callable[[T], R], index: int, item: T) -> UnitResult[R]:
    try:
        return UnitResult(index=index, ok=True, value=fn(item))
    except Exception as e:  # noqa: BLE001 - one bad unit must never abort the run
        return UnitResult(index=index, ok=False, error=f"{type(e).__name__}: {e}", trace=traceback.format_exc())


def _exit_now() -> None:
    """A pool worker's last exit handler (registered first, so it runs after those of the libraries it imported):
    flush stdio and leave without tearing the interpreter down, which costs 0.3-0.4 s of wall time per worker once
    torch and the compiled kernels are loaded, paid at the end of every parallel stage. Workers hold no open output
    (units write atomically and close their files); a worker that dies before its results are in is still reported
    by the pool whatever its exit code."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    os._exit(0)


def start_method() -> str:
    """``fork`` when this process runs no other Python thread and the platform has it, else ``spawn``; the
    ``DAWAM_START_METHOD`` environment variable (``fork`` or ``spawn``) overrides."""
    import multiprocessing as mp

    forced = os.environ.get("DAWAM_START_METHOD", "")
    if forced:
        if forced not in ("fork", "spawn"):
            raise ValueError(f"DAWAM_START_METHOD={forced!r}: choose fork or spawn")
        return forced
    # a thread of the parent may hold a lock (stdio, logging) at the fork, which the child would wait on forever
    return "fork" if "fork" in mp.get_all_start_methods() and threading.active_count() == 1 else "spawn"


def _worker_init(parent_pid: int) -> None:
    """Pool-worker initializer: ask Linux to SIGKILL this worker when its parent dies (``prctl(PR_SET_PDEATHSIG)``),
    so a killed ``dawam-pipeline`` never leaves ``--workers`` processes running (elsewhere a watcher thread exits
    the worker once the parent is gone); one BLAS/OpenMP/torch thread per worker; make the worker's normal exit
    immediate (:func:`_exit_now`; a forked worker leaves through ``os._exit`` anyway)."""
    import atexit
    import signal

    from threadpoolctl import threadpool_limits

    os.environ["OMP_NUM_THREADS"] = "1"  # for torch and BLAS loaded later in a spawned worker
    # BLAS and OpenMP pools already loaded (a forked worker has all of the parent's): two workers each spinning a
    # two-thread OpenBLAS pool made mining 3x slower per unit on 2 cores
    threadpool_limits(1)
    if "torch" in sys.modules:  # before any op, so a forked worker never enters the parent's OpenMP team
        sys.modules["torch"].set_num_threads(1)
    atexit.register(_exit_now)

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # 1 = PR_SET_PDEATHSIG
            raise OSError(ctypes.get_errno(), "prctl failed")
    except (OSError, AttributeError):
        import threading
        import time

        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)


def map_units(fn: Callable[[T], R], items: Sequence[T], *, workers: int = 0, backend: Backend | None = None,
              desc: str = "", unit: str = "unit") -> list[UnitResult[R]]:
    """Apply ``fn`` to every item; ``workers=0`` (or 1) runs inline, which is what tests and debugging use.

    ``fn`` must be a module-level function (picklable) for the process and Ray backends.
    """
    if backend is None:
        backend = "process" if workers > 1 else "serial"
    n = len(items)
    results: list[UnitResult[R] | None] = [None] * n
    if backend == "serial" or n <= 1 and backend != "ray":
        for i, item in enumerate(progress(items, total=n, desc=desc, unit=unit)):
            results[i] = _run_one(fn, i, item)
    elif backend == "process":
        import multiprocessing as mp

        ctx = mp.get_context(start_method())
        ex = ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, initializer=_worker_init,
                                 initargs=(os.getpid(),))
        try:
            with warnings.catch_warnings():
                # Python >= 3.12 warns on any fork while native threads exist (numpy's BLAS pool always does);
                # start_method() forks only when no other Python thread could hold a lock the child needs
                warnings.filterwarnings("ignore", r"This process .* is multi-threaded, use of fork\(\)",
                                        DeprecationWarning)
                futs = {ex.submit(_run_one, fn, i, item): i for i, item in enumerate(items)}
            for fut in progress(as_completed(futs), total=n, desc=desc, unit=unit):
                i = futs[fut]
                try:
                    results[i] = fut.result()
                except Exception as e:  # noqa: BLE001 - a crashed worker process
                    results[i] = UnitResult(index=i, ok=False, error=f"worker crashed: {e}")
        except BaseException:  # Ctrl-C or an error in the parent: stop the workers now, not after the queue drains
            ex.shutdown(wait=False, cancel_futures=True)
            for proc in list((getattr(ex, "_processes", None) or {}).values()):
                proc.terminate()
            raise
        ex.shutdown(wait=True)
    elif backend == "ray":
        try:
            import ray
        except ImportError:
            raise RuntimeError("--backend ray needs the 'ray' extra: pip install -e '.[ray]' in the checkout") from None
        if not ray.is_initialized():
            if os.environ.get("RAY_ADDRESS"):  # an existing cluster: it decides the resources
                ray.init(log_to_driver=False)
            else:  # a local instance with `workers` CPUs
                ray.init(num_cpus=max(1, workers) if workers else None, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(_run_one)
        refs = [remote.remote(fn, i, item) for i, item in enumerate(items)]
        pending = list(refs)
        bar = progress(range(n), total=n, desc=desc, unit=unit)
        it = iter(bar)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                r = ray.get(ref)
                results[r.index] = r
                next(it, None)
    else:
        raise ValueError(f"unknown backend {backend!r}; choose serial, process or ray")
    return [r for r in results if r is not None]


def collect(results: Sequence[UnitResult[Any]], names: Sequence[Any], stage: str
            ) -> tuple[list[Any], list[dict[str, str]], int]:
    """Split unit results into (values of the good units, ``rejected`` manifest entries, units resumed).

    A value that is a dict with ``"resumed": True`` counts as resumed (the flag is dropped from the value). Failures
    are reported on stderr as they are collected.
    """
    values, rejected, resumed = [], [], 0
    for r in results:
        if r.ok and r.value is not None:
            v = r.value
            if isinstance(v, dict):
                resumed += bool(v.get("resumed"))
                v = {k: x for k, x in v.items() if k != "resumed"}
            values.append(v)
        else:
            rejected.append({"input": str(names[r.index]), "reason": r.error})
            eprint(f"{stage}: failed {names[r.index]}: {r.error}")
    return values, rejected, resumed
