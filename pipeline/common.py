"""Small utilities every stage uses: atomic writes, content hashes, manifests, progress bars, summaries."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

MANIFEST_NAME = "manifest.json"


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o644)  # mkstemp makes 0600 files; outputs are meant to be shared like any other file
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: Any, sort_keys: bool = True) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=sort_keys, default=_json_default) + "\n")


def atomic_save_npy(path: str | Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr, allow_pickle=False)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def code_version() -> str:
    """Package version plus git commit when run from a checkout."""
    from importlib import metadata

    try:
        ver = metadata.version("dawam")
    except metadata.PackageNotFoundError:
        ver = "0+unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{ver}+g{sha}" if sha else ver


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "dawam": code_version()}
    for pkg in ("numpy", "torch", "mcap", "python-fcl", "trimesh", "opencv-python-headless", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_manifest(out_dir: str | Path, *, stage: str, config: dict[str, Any], inputs: dict[str, str],
                   counts: dict[str, Any], rejected: list[dict[str, str]] | None = None,
                   extra: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/manifest.json`` atomically.

    Args:
        inputs: input path → sha256 of its content.
        counts: numbers a user checks (scenes, shards, candidates, ...).
        rejected: ``[{"input": path, "reason": message}]`` for inputs that were skipped.

    The manifest deliberately carries no wall-clock time so that identical runs write identical manifests.
    """
    manifest = {
        "stage": stage,
        "config": config,
        "inputs": dict(sorted(inputs.items())),
        "counts": counts,
        "rejected": rejected or [],
        "versions": versions(),
    }
    if extra:
        manifest.update(extra)
    path = Path(out_dir) / MANIFEST_NAME
    atomic_write_json(path, manifest, sort_keys=False)
    return path


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    path = Path(out_dir) / MANIFEST_NAME
    if not path.exists():
        raise FileNotFoundError(f"{out_dir}: no {MANIFEST_NAME} (is this an output directory of a dawam stage?)")
    return json.loads(path.read_text())


def progress(items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it",
             enable: bool | None = None) -> Iterable[T]:
    """A tqdm progress bar on a terminal (stderr), nothing otherwise."""
    if enable is None:
        enable = sys.stderr.isatty() and not os.environ.get("DAWAM_NO_PROGRESS")
    if not enable:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False)


def eprint(*args: Any) -> None:
    print(*args, file=sys.stderr, flush=True)
