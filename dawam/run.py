"""A training run directory and loading a trained planner from it (``dawam eval``, ``dawam plan``, the report).

Layout (``dawam train --out RUN``)::

    RUN/config.json  metrics.jsonl  best.json  manifest.json  vocab.npy  .dawam.lock
    RUN/ckpt/step_{n:07d}/{model.pt, optim.pt, meta.json}

A run is self-contained and relocatable: it holds a copy of the vocabulary it was trained with (``vocab.npy``, whose
sha256 every checkpoint's ``meta.json`` records), ``best.json`` names its checkpoint relative to the run, and the
data paths in the stored config are absolute. Move or copy the folder anywhere and ``dawam eval --run`` works from
any working directory (pass ``--shards`` when the data moved too).
"""

from __future__ import annotations

import dataclasses
import errno
from pathlib import Path
from typing import Any

from dawam_core.io import ArtifactError, sha256_file

RUN_VOCAB = "vocab.npy"


def run_vocab_path(run_dir: str | Path, meta: dict[str, Any]) -> Path:
    """The vocabulary a run was trained with: the run's own copy, checked against the checkpoint's sha256."""
    run_dir = Path(run_dir)
    p = run_dir / RUN_VOCAB
    want = meta.get("vocab_sha256")
    if p.exists():
        if want and sha256_file(p) != want:
            raise ArtifactError(f"{p}: sha256 differs from the vocabulary the checkpoint was trained with "
                                f"({str(want)[:12]}…); the run folder was altered")
        return p
    legacy = Path(str(meta.get("vocab") or meta.get("config", {}).get("data", {}).get("vocab", "")))
    if str(legacy) in ("", ".") or not legacy.exists():  # runs written before the vocabulary was copied in
        raise FileNotFoundError(errno.ENOENT, f"run has no {RUN_VOCAB} and the vocabulary it names is missing",
                                str(p))
    return legacy


def load_run(run_dir: str | Path, which: str = "best", device: str = "cpu") -> tuple[Any, Any, Any]:
    """(model, TrainConfig, vocab) of a run's checkpoint (``best``, ``latest``, a step or a checkpoint path).

    The returned config's ``data.vocab`` is the run's own copy of the vocabulary.
    """
    from bank.io import load_vocab
    from dawam.checkpoint import load_checkpoint, resolve
    from dawam.config import TrainConfig
    from dawam.dist import resolve_device
    from dawam.model.dawam import DAWAM
    from dawam_core.config import from_dict

    dev = resolve_device(device)
    path = resolve(Path(run_dir), which)
    state, _, meta = load_checkpoint(path, with_train_state=False)
    cfg = from_dict(TrainConfig, meta["config"])
    vocab_file = run_vocab_path(run_dir, meta)
    vocab = load_vocab(vocab_file)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, vocab=str(vocab_file)))
    model = DAWAM(cfg.model, vocab)
    model.load_inference_state_dict(state)
    model.to(dev).eval()
    return model, cfg, vocab
