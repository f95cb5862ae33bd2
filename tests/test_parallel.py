"""Pool workers of pipeline stages: how they start and how many threads each may run."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading

import pytest

from pipeline.stages.parallel import map_units, start_method

_IMPORTED_BY = os.getpid()  # a forked worker inherits this module as the parent imported it; spawn imports it anew


def _worker_facts(item: int) -> dict:
    import torch
    from threadpoolctl import threadpool_info

    return {"item": item, "pid": os.getpid(), "forked": _IMPORTED_BY == os.getppid(),
            "torch_threads": torch.get_num_threads(),
            "pool_threads": sorted({p["num_threads"] for p in threadpool_info()})}


def _fails(item: int) -> int:
    if item == 1:
        raise ValueError("bad unit")
    return item


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_pool_workers_run_one_thread_each_and_keep_input_order(method, monkeypatch):
    monkeypatch.setenv("DAWAM_START_METHOD", method)
    res = map_units(_worker_facts, list(range(6)), workers=2)
    assert [r.value["item"] for r in res] == list(range(6))
    assert all(r.value["pid"] != os.getpid() for r in res)
    assert {r.value["forked"] for r in res} == {method == "fork"}
    # --workers processes, not --workers x cores threads: torch and every BLAS/OpenMP pool limited to one thread
    assert {r.value["torch_threads"] for r in res} == {1}
    assert {t for r in res for t in r.value["pool_threads"]} == {1}


def test_fork_only_without_other_threads(monkeypatch):
    monkeypatch.delenv("DAWAM_START_METHOD", raising=False)
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("this platform has no fork")
    if threading.active_count() == 1:
        assert start_method() == "fork"
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert start_method() == "spawn"  # a thread could hold a lock the forked child would need
    finally:
        stop.set()
        t.join()
    monkeypatch.setenv("DAWAM_START_METHOD", "forkserver")
    with pytest.raises(ValueError, match="DAWAM_START_METHOD"):
        start_method()


def test_a_failing_unit_is_reported_and_the_others_finish():
    res = map_units(_fails, [0, 1, 2], workers=2)
    assert [r.ok for r in res] == [True, False, True]
    assert res[1].error == "ValueError: bad unit" and [res[0].value, res[2].value] == [0, 2]
