"""Console output: progress bars on a terminal, messages on stderr."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it",
             enable: bool | None = None) -> Iterable[T]:
    """A tqdm progress bar on a terminal (stderr), nothing otherwise (or with ``DAWAM_NO_PROGRESS`` set)."""
    if enable is None:
        enable = sys.stderr.isatty() and not os.environ.get("DAWAM_NO_PROGRESS")
    if not enable:
        return items
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: a process with one thread can fork its pool workers
    return tqdm(items, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False)


def eprint(*args: Any) -> None:
    print(*args, file=sys.stderr, flush=True)
