"""Step-numbered checkpoints: ``ckpt/step_{n:07d}/{model.pt, optim.pt, meta.json}`` with retention.

``model.pt`` holds the model state dict (tensors only), ``optim.pt`` the optimiser, scheduler, data position and RNG
states, and ``meta.json`` the step, the resolved config, metrics and the run's vocabulary (``vocab.npy`` in the run
directory, with its sha256). Everything loads with ``torch.load(weights_only=True)``.

Writes are atomic: a checkpoint is written into a hidden ``ckpt/.step_{n:07d}.tmp`` folder, every file is fsynced,
and the folder is renamed into place; a failed write (full disk, permissions) removes the temporary folder and
raises one ``OSError`` naming the checkpoint. Folders a killed writer left behind (``.tmp``, ``.trash``) are removed
by :func:`clean_stale` when a run starts. Paths inside a run (``best.json``) are relative to the run directory, so a
run folder can be moved.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from dawam_core.io import ArtifactError, atomic_write_json, canonical_json, clean_stale_tmp, read_json

CKPT_DIR = "ckpt"
BEST_FILE = "best.json"
_TMP, _TRASH = ".tmp", ".trash"


def step_dir(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / CKPT_DIR / f"step_{step:07d}"


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, oldest first (a folder counts once its ``meta.json`` exists)."""
    root = Path(run_dir) / CKPT_DIR
    if not root.is_dir():
        return []
    out = []
    for d in root.iterdir():
        if d.is_dir() and d.name.startswith("step_") and d.name[5:].isdigit() and (d / "meta.json").exists():
            out.append((int(d.name[5:]), d))
    return sorted(out)


def clean_stale(run_dir: Path) -> int:
    """Remove what a killed run left behind: temporary and half-deleted checkpoint folders, temporary files."""
    n = clean_stale_tmp(run_dir)
    root = Path(run_dir) / CKPT_DIR
    if root.is_dir():
        for d in root.iterdir():
            if d.is_dir() and (d.name.endswith(_TMP) or d.name.endswith(_TRASH)):
                shutil.rmtree(d, ignore_errors=True)
                n += 1
    return n


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: Path, write: Any) -> None:
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _remove(d: Path) -> None:
    """Delete a checkpoint folder: rename it out of the listing first, so a kill never leaves half a checkpoint."""
    trash = d.with_name(f".{d.name}{_TRASH}")
    shutil.rmtree(trash, ignore_errors=True)
    os.replace(d, trash)
    shutil.rmtree(trash, ignore_errors=True)


def save_checkpoint(run_dir: Path, step: int, model_state: dict[str, Any], train_state: dict[str, Any],
                    meta: dict[str, Any], keep_last: int = 3, protect: tuple[Path, ...] = ()) -> Path:
    """Write checkpoint ``step`` atomically, then keep the newest ``keep_last`` (and ``protect``)."""
    final = step_dir(run_dir, step)
    tmp = final.with_name(f".{final.name}{_TMP}")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        # torch.save to an open file: the archive's inner name is fixed ("archive"), whatever the file is called
        _write(tmp / "model.pt", lambda f: torch.save(model_state, f))
        _write(tmp / "optim.pt", lambda f: torch.save(train_state, f))
        _write(tmp / "meta.json", lambda f: f.write(canonical_json(meta | {"step": step}).encode()))
        _fsync_dir(tmp)
        if final.exists():  # the same step saved again: swap, never leaving the step without a checkpoint folder
            _remove(final)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    except (OSError, RuntimeError) as e:  # torch reports a full disk as RuntimeError("... unexpected pos ...")
        shutil.rmtree(tmp, ignore_errors=True)
        reason = (e.strerror if isinstance(e, OSError) and e.strerror else str(e).strip().splitlines()[0]
                  if str(e).strip() else type(e).__name__)
        code = e.errno if isinstance(e, OSError) and e.errno else errno.EIO
        raise OSError(code, f"checkpoint of step {step} not written ({reason}); no partial checkpoint was left",
                      str(final)) from None
    if keep_last > 0:
        ckpts = list_checkpoints(run_dir)
        keep = {p for _, p in ckpts[-keep_last:]} | {Path(p) for p in protect}
        for _, p in ckpts:
            if p not in keep:
                _remove(p)
    return final


def write_best(run_dir: Path, step: int | None, val_pdms: float | None) -> None:
    """``best.json``: the best checkpoint's path relative to the run directory (the run folder stays movable)."""
    path = step_dir(Path("."), step).as_posix() if step is not None else None
    atomic_write_json(Path(run_dir) / BEST_FILE, {"path": path, "step": step, "val_PDMS": val_pdms})


def resolve(run_dir: Path, which: str = "latest") -> Path:
    """``latest``, ``best`` (the run's best.json), a step number, or a checkpoint path."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(errno.ENOENT, "no such run directory", str(run_dir))
    if which == "best":
        best = run_dir / BEST_FILE
        if best.exists():
            rec = read_json(best, "best-checkpoint record")
            if not isinstance(rec, dict) or not isinstance(rec.get("path"), str):
                raise ArtifactError(f"{best}: expected {{\"path\": \"ckpt/step_N\", ...}}")
            p = Path(rec["path"])
            if p.is_absolute():  # runs written before paths became relative: find the folder inside this run
                p = p if p.exists() else run_dir / CKPT_DIR / p.name
            else:
                p = run_dir / p
            if not p.exists():
                raise FileNotFoundError(errno.ENOENT, f"best checkpoint listed in {best} is missing", str(p))
            return p
        which = "latest"
    if which == "latest":
        ckpts = list_checkpoints(run_dir)
        if not ckpts:
            raise FileNotFoundError(f"{run_dir}: no checkpoints under {CKPT_DIR}/ (is this a `dawam train` run?)")
        return ckpts[-1][1]
    if which.isdigit():
        p = step_dir(run_dir, int(which))
        if not p.exists():
            raise FileNotFoundError(errno.ENOENT, "no such checkpoint", str(p))
        return p
    return Path(which)


def load_checkpoint(path: Path, *, with_train_state: bool = True) -> tuple[dict[str, Any], dict[str, Any] | None,
                                                                           dict[str, Any]]:
    path = Path(path)
    if not (path / "model.pt").exists():
        raise FileNotFoundError(f"{path}: not a checkpoint folder (no model.pt)")

    def load(name: str) -> Any:
        try:
            return torch.load(path / name, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise FileNotFoundError(errno.ENOENT, "checkpoint file missing", str(path / name)) from None
        except Exception as e:  # noqa: BLE001 - a damaged file is named, not raised raw
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ArtifactError(f"{path / name}: unreadable checkpoint file ({first})") from None

    model_state = load("model.pt")
    train_state = load("optim.pt") if with_train_state else None
    meta = read_json(path / "meta.json", "checkpoint meta file")
    if not isinstance(meta, dict) or "config" not in meta:
        raise ArtifactError(f"{path / 'meta.json'}: expected an object with 'config'")
    return model_state, train_state, meta
