"""Step-numbered checkpoints: ``ckpt/step_{n:07d}/{model.pt, optim.pt, meta.json}`` with retention.

``model.pt`` holds the model state dict (tensors only), ``optim.pt`` the optimiser, scheduler and RNG states, and
``meta.json`` the step, the resolved config and metrics. Everything loads with ``torch.load(weights_only=True)``.
A checkpoint folder is written under a temporary name and renamed, so a crash never leaves a half checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

CKPT_DIR = "ckpt"


def step_dir(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / CKPT_DIR / f"step_{step:07d}"


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    root = Path(run_dir) / CKPT_DIR
    if not root.exists():
        return []
    out = []
    for d in root.iterdir():
        if d.is_dir() and d.name.startswith("step_") and (d / "meta.json").exists():
            try:
                out.append((int(d.name[5:]), d))
            except ValueError:
                continue
    return sorted(out)


def save_checkpoint(run_dir: Path, step: int, model_state: dict[str, Any], train_state: dict[str, Any],
                    meta: dict[str, Any], keep_last: int = 3, protect: tuple[Path, ...] = ()) -> Path:
    final = step_dir(run_dir, step)
    tmp = final.with_name(final.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    torch.save(model_state, tmp / "model.pt")
    torch.save(train_state, tmp / "optim.pt")
    (tmp / "meta.json").write_text(json.dumps(meta | {"step": step}, indent=2, sort_keys=True))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    if keep_last > 0:
        ckpts = list_checkpoints(run_dir)
        keep = {p for _, p in ckpts[-keep_last:]} | {Path(p) for p in protect}
        for _, p in ckpts:
            if p not in keep:
                shutil.rmtree(p, ignore_errors=True)
    return final


def resolve(run_dir: Path, which: str = "latest") -> Path:
    """``latest``, ``best`` (the run's best.json), a step number, or a checkpoint path."""
    run_dir = Path(run_dir)
    if which == "best":
        best = run_dir / "best.json"
        if best.exists():
            return Path(json.loads(best.read_text())["path"])
        which = "latest"
    if which == "latest":
        ckpts = list_checkpoints(run_dir)
        if not ckpts:
            raise FileNotFoundError(f"{run_dir}: no checkpoints under {CKPT_DIR}/")
        return ckpts[-1][1]
    if which.isdigit():
        p = step_dir(run_dir, int(which))
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such checkpoint")
        return p
    return Path(which)


def load_checkpoint(path: Path, *, with_train_state: bool = True) -> tuple[dict[str, Any], dict[str, Any] | None,
                                                                           dict[str, Any]]:
    path = Path(path)
    if not (path / "model.pt").exists():
        raise FileNotFoundError(f"{path}: not a checkpoint folder (no model.pt)")
    model_state = torch.load(path / "model.pt", map_location="cpu", weights_only=True)
    train_state = torch.load(path / "optim.pt", map_location="cpu", weights_only=True) if with_train_state else None
    meta = json.loads((path / "meta.json").read_text())
    return model_state, train_state, meta
