"""Atomic file writes, canonical JSON, content hashes, safe names and output-directory locks.

Every output of the toolkit is written to a hidden temporary file next to its final name and renamed into place, so
a reader never sees a half-written file and a killed run leaves only ``.<name>.<random>.tmp`` files, which
:func:`clean_stale_tmp` removes on the next run. JSON is written canonically (sorted keys, fixed indentation, no
wall-clock), so identical content gives identical bytes.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

TMP_SUFFIX = ".tmp"
LOCK_NAME = ".dawam.lock"


class ArtifactError(ValueError):
    """An artifact read from disk is malformed or does not match what it claims; the message names file and field."""


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.fchmod(fd, 0o644)  # mkstemp makes 0600 files; outputs are meant to be shared like any other file
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as f:  # the bytes reach the disk before the name does
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def json_default(o: Any) -> Any:
    """``json.dumps`` fallback for numpy scalars/arrays and paths."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def canonical_json(obj: Any) -> str:
    """Sorted keys, two-space indent, trailing newline: the one JSON text every output uses."""
    return json.dumps(obj, indent=2, sort_keys=True, default=json_default, allow_nan=True) + "\n"


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, canonical_json(obj))


def atomic_save_npy(path: str | Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr, allow_pickle=False)


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """Parse a JSON file; a missing, unreadable or invalid file is an :class:`ArtifactError` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ArtifactError(f"{path}: is a directory, expected a {what}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path}: not a valid {what} ({e})") from None


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_json(obj: Any) -> str:
    return sha256_bytes(canonical_json(obj).encode())


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+@-]*$")


def safe_name(name: Any, what: str) -> str:
    """``name`` if it can be used as one path component under an output directory, else an :class:`ArtifactError`.

    Names that come from data (splits, log ids, scene ids) become file names: no separators, no ``..``, nothing
    absolute or hidden, at most 200 characters.
    """
    if not isinstance(name, str) or not _SAFE_NAME.match(name) or ".." in name or len(name) > 200:
        raise ArtifactError(f"{what} {name!r} is not a safe file name (letters, digits and ._=+@- only; "
                            "no '/', no '..', not starting with '.')")
    return name


def inside(root: str | Path, rel: str | Path, what: str) -> Path:
    """``root/rel`` when it stays inside ``root`` (no absolute path, no ``..``), else an :class:`ArtifactError`."""
    rel_p = Path(rel)
    if rel_p.is_absolute() or ".." in rel_p.parts or str(rel_p) in ("", "."):
        raise ArtifactError(f"{what} {str(rel)!r} must be a relative path inside {root}")
    return Path(root) / rel_p


def clean_stale_tmp(directory: str | Path) -> int:
    """Remove temporary files a killed writer left under ``directory``; returns how many."""
    n = 0
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    for p in directory.rglob(f".*{TMP_SUFFIX}"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


class DirectoryLocked(RuntimeError):
    """Another process is writing to the same output directory."""


@contextmanager
def locked_dir(directory: str | Path, owner: str) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on ``directory/.dawam.lock`` for the block; a second writer gets
    :class:`DirectoryLocked` naming the holder (command, host, pid). The lock dies with the process, so a killed run
    never leaves a stale lock."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "output path exists and is not a directory", str(directory))
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            raise DirectoryLocked(f"{directory} is in use by {holder}; wait for it to finish or use another --out"
                                  ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{owner} (host {socket.gethostname()}, pid {os.getpid()})\n".encode(), 0)
        yield directory
    finally:
        os.close(fd)  # releases the lock; the file stays (deleting it would race with a waiting writer)


def npz_bytes(arrays: dict[str, np.ndarray], compresslevel: int | None = None) -> bytes:
    """An ``.npz`` (zip of ``.npy`` members, no pickle) that ``np.load`` reads, byte-identical for identical arrays.

    ``np.savez`` stamps members with the current time; here every member carries a fixed timestamp and mode, in the
    order given. ``compresslevel`` None stores members; 1..9 deflates them (zlib output is deterministic).
    """
    import io as _io
    import zipfile

    buf = _io.BytesIO()
    method = zipfile.ZIP_STORED if compresslevel is None else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(buf, "w", compression=method, compresslevel=compresslevel) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            member = _io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, member.getvalue(), compresslevel=compresslevel)
    return buf.getvalue()


def atomic_save_npz(path: str | Path, arrays: dict[str, np.ndarray], compresslevel: int | None = None) -> None:
    atomic_write_bytes(path, npz_bytes(arrays, compresslevel))
