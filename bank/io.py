"""Reading and writing a trajectory bank directory and its vocabularies.

A bank directory holds (``bank.schema`` has the names):

* ``bank.npy``       (N, 8, 3) float32 poses at 2 Hz, memory-mapped on load;
* ``bank_10hz.npy``  (N, 40, 3) float32 poses at 10 Hz, memory-mapped on load;
* ``bank_meta.npz``  one (N,) array per metadata field (strings as fixed-width unicode arrays; no pickle);
* ``bank.json``      version, entry count, shapes, dtypes and sha256 of the three files, plus free-form build info;
* ``vocab_{K}.npy``  optional (K, 8, 3) float32 k-means vocabularies.

Every file is written to a temporary name and renamed into place; ``bank.json`` is written last, so a directory with a
``bank.json`` whose hashes match is complete. The bytes are a pure function of the inputs (no timestamps).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bank.schema import (
    BANK_VERSION,
    INFO_FILE,
    META_FIELDS,
    META_FILE,
    POSES_2HZ,
    POSES_10HZ,
    POSES_10HZ_FILE,
    POSES_FILE,
    vocab_filename,
)
from dawam_core.io import atomic_path, atomic_write_json, json_default, npz_bytes, sha256_file


class BankFormatError(ValueError):
    """A bank file is missing, corrupt, or does not match the bank layout; the message names the file."""


@dataclass(frozen=True)
class TrajectoryBank:
    """A loaded bank.

    Attributes:
        poses: (N, 8, 3) float32 at 0.5 .. 4.0 s, t0 rear-axle frame, columns ``TrajCol`` (read-only memmap by
            default).
        poses_10hz: (N, 40, 3) float32 at 0.1 .. 4.0 s, same frame (read-only memmap by default).
        meta: field name -> (N,) array; at least ``META_FIELDS`` (log_id, scene_id, speed_mps, command, kind, param).
        info: the parsed ``bank.json`` (``info["info"]`` is the free-form build info given to :func:`write_bank`).
        path: the bank directory.
    """

    poses: np.ndarray
    poses_10hz: np.ndarray
    meta: dict[str, np.ndarray]
    info: dict[str, Any]
    path: Path | None = field(default=None)

    def __len__(self) -> int:
        return int(self.poses.shape[0])


# ------------------------------------------------------------------------------------------------- writing helpers


def _atomic_write(path: Path, write: Callable[[Any], None]) -> str:
    """Write through ``write(file_object)`` atomically (:func:`dawam_core.io.atomic_path`); return the sha256."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            write(f)
        digest = sha256_file(tmp)
    return digest


def _check_poses(name: str, poses: Any, steps: int) -> np.ndarray:
    arr = np.asarray(poses)
    if arr.ndim != 3 or arr.shape[1:] != (steps, 3):
        raise ValueError(f"{name}: expected shape (N, {steps}, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name}: expected a float array, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0])
        raise ValueError(f"{name}: non-finite pose in entry {bad}")
    return arr


def _normalise_meta(meta: Mapping[str, Any], n: int, where: str) -> dict[str, np.ndarray]:
    missing = [k for k in META_FIELDS if k not in meta]
    if missing:
        raise ValueError(f"{where}: missing metadata field(s) {missing}; required: {list(META_FIELDS)}")
    out: dict[str, np.ndarray] = {}
    for name in sorted(meta):
        arr = np.asarray(meta[name])
        if arr.shape != (n,):
            raise ValueError(f"{where}: metadata field {name!r} has shape {arr.shape}, expected ({n},)")
        if name in META_FIELDS:
            kind, dtype = META_FIELDS[name]
            if kind == "U":
                if arr.dtype.kind not in "US" and not (arr.dtype == object and all(isinstance(v, str) for v in arr)):
                    raise ValueError(f"{where}: metadata field {name!r} must hold strings, got dtype {arr.dtype}")
                arr = arr.astype(str)
            else:
                if arr.dtype.kind not in "biuf":
                    raise ValueError(f"{where}: metadata field {name!r} must be numeric, got dtype {arr.dtype}")
                if kind == "i" and arr.dtype.kind == "f" and not np.all(arr == np.round(arr)):
                    raise ValueError(f"{where}: metadata field {name!r} must hold integers")
                arr = arr.astype(dtype)
        else:
            if arr.dtype == object:
                arr = arr.astype(str)
            if arr.dtype.kind not in "biufUS":
                raise ValueError(f"{where}: metadata field {name!r} has unsupported dtype {arr.dtype}")
            if arr.dtype.kind == "S":
                arr = arr.astype(str)
        out[name] = np.ascontiguousarray(arr)
    return out


# ------------------------------------------------------------------------------------------------------- public API


def write_bank(out_dir: str | Path, poses: np.ndarray, poses_10hz: np.ndarray, meta: Mapping[str, Any],
               info: Mapping[str, Any] | None = None) -> None:
    """Write a bank directory (overwriting the bank files there, leaving other files alone).

    Args:
        out_dir: directory to write (created if needed).
        poses: (N, 8, 3) poses at 0.5 .. 4.0 s in the t0 rear-axle frame; stored as float32.
        poses_10hz: (N, 40, 3) poses at 0.1 .. 4.0 s, same frame; stored as float32.
        meta: field -> (N,) array; must contain every field of ``bank.schema.META_FIELDS``; extra numeric or string
            fields are kept. Strings are stored as fixed-width unicode arrays.
        info: JSON-serialisable build information (config, inputs, seed, ...), stored under ``"info"`` in
            ``bank.json``. Must not contain wall-clock times if identical runs should give identical bytes.

    Raises:
        ValueError: shapes, dtypes or metadata do not match the layout.
    """
    out = Path(out_dir)
    p2 = _check_poses("poses", poses, POSES_2HZ)
    p10 = _check_poses("poses_10hz", poses_10hz, POSES_10HZ)
    n = p2.shape[0]
    if p10.shape[0] != n:
        raise ValueError(f"poses has {n} entries but poses_10hz has {p10.shape[0]}")
    m = _normalise_meta(meta, n, "write_bank")
    info_text = json.dumps(dict(info or {}), sort_keys=True, default=json_default)  # fail before writing anything

    digests = {
        POSES_FILE: _atomic_write(out / POSES_FILE, lambda f: np.lib.format.write_array(f, p2, allow_pickle=False)),
        POSES_10HZ_FILE: _atomic_write(out / POSES_10HZ_FILE,
                                       lambda f: np.lib.format.write_array(f, p10, allow_pickle=False)),
        META_FILE: _atomic_write(out / META_FILE, lambda f: f.write(npz_bytes(dict(sorted(m.items()))))),
    }
    doc = {
        "bank_version": BANK_VERSION,
        "num_entries": n,
        "files": {
            POSES_FILE: {"shape": list(p2.shape), "dtype": "float32", "sha256": digests[POSES_FILE]},
            POSES_10HZ_FILE: {"shape": list(p10.shape), "dtype": "float32", "sha256": digests[POSES_10HZ_FILE]},
            META_FILE: {"fields": {k: str(v.dtype) for k, v in m.items()}, "sha256": digests[META_FILE]},
        },
        "info": json.loads(info_text),
    }
    atomic_write_json(out / INFO_FILE, doc)


def _load_npy(path: Path, mmap: bool, shape: tuple[int, ...]) -> np.ndarray:
    if not path.is_file():
        raise BankFormatError(f"{path}: missing bank file")
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise BankFormatError(f"{path}: not a readable .npy file ({e})") from e
    if arr.dtype != np.float32:
        raise BankFormatError(f"{path}: expected dtype float32, got {arr.dtype}")
    if tuple(arr.shape) != shape:
        raise BankFormatError(f"{path}: expected shape {shape}, got {tuple(arr.shape)}")
    return arr


def load_bank(bank_dir: str | Path, mmap: bool = True, verify: bool = True) -> TrajectoryBank:
    """Load a bank directory written by :func:`write_bank`.

    Args:
        bank_dir: the directory.
        mmap: memory-map the pose arrays read-only (shared page cache across workers) instead of reading them.
        verify: check the sha256 of every file against ``bank.json`` (reads every byte once; on by default so a
            file that changed behind its description is caught).

    Raises:
        BankFormatError: a file is missing, corrupt, has another version, shape or dtype, or fails verification;
            the message names the file.
    """
    root = Path(bank_dir)
    info_path = root / INFO_FILE
    if not info_path.is_file():
        raise BankFormatError(f"{info_path}: missing (is {root} a bank directory written by build-bank?)")
    try:
        doc = json.loads(info_path.read_text())
        version = doc["bank_version"]
        n = int(doc["num_entries"])
        files = doc["files"]
    except (ValueError, KeyError, TypeError) as e:
        raise BankFormatError(f"{info_path}: not a valid bank description ({type(e).__name__}: {e})") from e
    if version != BANK_VERSION:
        raise BankFormatError(f"{info_path}: bank_version {version} is not supported (this code reads {BANK_VERSION})")

    if verify:
        for name in (POSES_FILE, POSES_10HZ_FILE, META_FILE):
            path = root / name
            if not path.is_file():
                raise BankFormatError(f"{path}: missing bank file")
            want = files.get(name, {}).get("sha256")
            if want != sha256_file(path):
                raise BankFormatError(f"{path}: sha256 does not match {INFO_FILE} (file changed or corrupt)")

    poses = _load_npy(root / POSES_FILE, mmap, (n, POSES_2HZ, 3))
    poses_10hz = _load_npy(root / POSES_10HZ_FILE, mmap, (n, POSES_10HZ, 3))

    meta_path = root / META_FILE
    if not meta_path.is_file():
        raise BankFormatError(f"{meta_path}: missing bank file")
    try:
        with np.load(meta_path, allow_pickle=False) as z:
            meta = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise BankFormatError(f"{meta_path}: not a readable .npz file ({e})") from e
    missing = [k for k in META_FIELDS if k not in meta]
    if missing:
        raise BankFormatError(f"{meta_path}: missing metadata field(s) {missing}")
    for k, v in meta.items():
        if v.shape != (n,):
            raise BankFormatError(f"{meta_path}: field {k!r} has shape {v.shape}, expected ({n},)")
    return TrajectoryBank(poses=poses, poses_10hz=poses_10hz, meta=meta, info=doc, path=root)


def write_vocab(bank_dir: str | Path, vocab: np.ndarray) -> Path:
    """Write a (K, 8, 3) vocabulary as ``bank_dir/vocab_{K}.npy`` (float32, atomic); return the path."""
    v = _check_poses("vocab", vocab, POSES_2HZ)
    path = Path(bank_dir) / vocab_filename(v.shape[0])
    _atomic_write(path, lambda f: np.lib.format.write_array(f, v, allow_pickle=False))
    return path


def load_vocab(path: str | Path, k: int | None = None, mmap: bool = False) -> np.ndarray:
    """Load a vocabulary: ``path`` is a ``vocab_{K}.npy`` file, or a bank directory together with ``k``.

    Returns:
        (K, 8, 3) float32.

    Raises:
        BankFormatError: missing, corrupt or wrongly shaped file (named in the message).
    """
    p = Path(path)
    if p.is_dir():
        if k is None:
            raise ValueError(f"{p}: is a directory; pass k to choose vocab_{{K}}.npy")
        p = p / vocab_filename(k)
    if not p.is_file():
        raise BankFormatError(f"{p}: missing vocabulary file")
    try:
        v = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise BankFormatError(f"{p}: not a readable .npy file ({e})") from e
    if v.dtype != np.float32 or v.ndim != 3 or v.shape[1:] != (POSES_2HZ, 3):
        raise BankFormatError(f"{p}: expected (K, {POSES_2HZ}, 3) float32, got {v.shape} {v.dtype}")
    if k is not None and v.shape[0] != k:
        raise BankFormatError(f"{p}: expected {k} entries, got {v.shape[0]}")
    return v
