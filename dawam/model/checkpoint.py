"""Load official V-JEPA 2.1 or 2.0 encoder weights from a local ``.pt`` file (no downloads), strictly.

Official files are dicts with sub-dicts ``ema_encoder`` (2.1 ViT-B/L), ``target_encoder`` (2.1 ViT-g/G, 2.0) and
``encoder``; parameter names carry DDP/wrapper prefixes ``module.`` and ``backbone.`` (docs/model_reference.md §1.2).
tests/test_vjepa_golden.py loads the official 2.1 and 2.0 key sets through here and compares the outputs.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

ENCODER_KEYS: tuple[str, ...] = ("ema_encoder", "target_encoder", "encoder")
STRIP_PREFIXES: tuple[str, ...] = ("module.", "backbone.")
# Names owned by our adapters, never present in an official checkpoint.
ADAPTER_MARKERS: tuple[str, ...] = ("lora_A", "lora_B")


class CheckpointError(ValueError):
    """A checkpoint file does not fit the encoder; the message names the file and the offending keys."""


def clean_key(key: str) -> str:
    """Strip every ``module.`` / ``backbone.`` occurrence (the official loaders strip these substrings)."""
    for p in STRIP_PREFIXES:
        key = key.replace(p, "")
    return key


def select_encoder_state(ckpt: Mapping[str, object], source: str = "<checkpoint>", key: str | None = None
                         ) -> tuple[str, dict[str, torch.Tensor]]:
    """Pick the encoder sub-dict (``ema_encoder`` > ``target_encoder`` > ``encoder``, or ``key``) and clean names."""
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"{source}: expected a dict checkpoint, got {type(ckpt).__name__}")
    order = (key,) if key else ENCODER_KEYS
    chosen = next((k for k in order if k in ckpt), None)
    if chosen is None:
        raise CheckpointError(f"{source}: none of the encoder keys {list(order)} found; top-level keys: "
                              f"{sorted(map(str, ckpt.keys()))[:20]}")
    sub = ckpt[chosen]
    if not isinstance(sub, Mapping):
        raise CheckpointError(f"{source}: '{chosen}' is not a state dict")
    state: dict[str, torch.Tensor] = {}
    for k, v in sub.items():
        ck = clean_key(str(k))
        if ck in state:
            raise CheckpointError(f"{source}: keys collide after prefix stripping: '{k}' -> '{ck}'")
        state[ck] = v
    return chosen, state


def load_encoder_state(encoder: nn.Module, state: Mapping[str, torch.Tensor], source: str = "<state>") -> None:
    """Strictly copy ``state`` into ``encoder``; LoRA adapter tensors of the model are not expected in ``state``.

    The only keys skipped are the encoder's ``unused_checkpoint_keys`` when present (2.0: a leftover ``pos_embed``
    the RoPE model has no use for). Raises CheckpointError listing missing keys, unexpected keys and shape mismatches.
    """
    skip = set(getattr(encoder, "unused_checkpoint_keys", ()))
    state = {k: v for k, v in state.items() if k not in skip}
    own = {k: v for k, v in encoder.state_dict().items() if not any(m in k for m in ADAPTER_MARKERS)}
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shape_bad = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                       for k in set(own) & set(state) if tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or shape_bad:
        lines = [f"{source}: checkpoint does not match the encoder (strict)"]
        if missing:
            lines.append(f"  missing keys ({len(missing)}): {missing}")
        if unexpected:
            lines.append(f"  unexpected keys ({len(unexpected)}): {unexpected}")
        if shape_bad:
            lines.append(f"  shape mismatches ({len(shape_bad)}): {shape_bad}")
        raise CheckpointError("\n".join(lines))
    result = encoder.load_state_dict(state, strict=False)
    leftover = [k for k in result.missing_keys if not any(m in k for m in ADAPTER_MARKERS)]
    if leftover or result.unexpected_keys:  # cannot happen after the checks above; kept as a guard
        raise CheckpointError(f"{source}: load failed, missing {leftover}, unexpected {result.unexpected_keys}")


def load_vjepa_checkpoint(encoder: nn.Module, path: str | Path, key: str | None = None) -> str:
    """Load a local official V-JEPA checkpoint into ``encoder`` (of the same version); returns the sub-dict key used.

    ``torch.load(weights_only=True)`` (no pickled code runs), then :func:`select_encoder_state` and
    :func:`load_encoder_state`.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise CheckpointError(f"{path}: cannot read checkpoint: {e}") from e
    chosen, state = select_encoder_state(ckpt, str(path), key)
    load_encoder_state(encoder, state, f"{path}[{chosen}]")
    return chosen
