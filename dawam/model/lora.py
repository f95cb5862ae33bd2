"""Hand-rolled LoRA for ``nn.Linear`` layers selected by a regex on module names.

:class:`LoRALinear` *is* an ``nn.Linear`` (same ``weight``/``bias`` names, so official checkpoints still load
strictly) plus ``lora_A`` (r, in) and ``lora_B`` (out, r): y = W x + b + (alpha / r) * B A x. A is Kaiming-uniform,
B zero, so an injected model starts identical to the base. Why not peft: it is not installed and pulls in
transformers/accelerate; the low-level peft route also needs hand-written save/load (docs/model.md).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

LORA_MARK = "lora_"


class LoRALinear(nn.Linear):
    """Linear layer with a low-rank update; ``out_mask`` (out,) optionally restricts the update to some rows."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float, out_mask: torch.Tensor | None = None) -> None:
        nn.Module.__init__(self)
        self.in_features, self.out_features = base.in_features, base.out_features
        self.weight = base.weight  # share the Parameter objects: no copy, names unchanged
        self.bias = base.bias
        dev, dt = base.weight.device, base.weight.dtype
        self.lora_A = nn.Parameter(torch.empty(rank, self.in_features, device=dev, dtype=dt))
        self.lora_B = nn.Parameter(torch.zeros(self.out_features, rank, device=dev, dtype=dt))
        if dev.type != "meta":
            nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.scale = alpha / rank
        self.register_buffer("out_mask", out_mask, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        delta = F.linear(F.linear(x, self.lora_A), self.lora_B) * self.scale
        if self.out_mask is not None:
            delta = delta * self.out_mask.to(delta.dtype)
        return F.linear(x, self.weight, self.bias) + delta


def inject_lora(model: nn.Module, pattern: str, rank: int, alpha: float, qkv_parts: str = "qkv") -> list[str]:
    """Replace every ``nn.Linear`` whose full name matches ``pattern`` with a :class:`LoRALinear`, in place.

    ``qkv_parts="qv"`` restricts the update of fused ``*.qkv`` layers to the q and v thirds. Returns the names of
    the adapted modules (sorted); raises ValueError when nothing matches (a wrong regex must not pass silently).
    """
    regex = re.compile(pattern)
    names = [n for n, m in model.named_modules()
             if regex.fullmatch(n) and isinstance(m, nn.Linear) and not isinstance(m, LoRALinear)]
    if not names:
        raise ValueError(f"LoRA pattern {pattern!r} matched no nn.Linear module")
    for name in names:
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        base = getattr(parent, child)
        mask = None
        if qkv_parts == "qv" and child == "qkv":
            d = base.out_features // 3
            mask = torch.ones(base.out_features, device=base.weight.device)
            mask[d:2 * d] = 0.0  # leave k untouched
        setattr(parent, child, LoRALinear(base, rank, alpha, mask))
    return sorted(names)


def lora_parameters(model: nn.Module) -> list[tuple[str, nn.Parameter]]:
    return [(n, p) for n, p in model.named_parameters() if LORA_MARK in n.rsplit(".", 1)[-1]]


def mark_only_lora_trainable(model: nn.Module) -> int:
    """Freeze everything but the adapters; returns the number of trainable parameters."""
    for n, p in model.named_parameters():
        p.requires_grad_(LORA_MARK in n.rsplit(".", 1)[-1])
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def lora_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The adapter tensors only (names relative to ``model``), detached copies on CPU."""
    return {n: p.detach().cpu().clone() for n, p in lora_parameters(model)}


def load_lora_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Load adapters saved by :func:`lora_state_dict`; strict on the adapter names and shapes."""
    own = dict(lora_parameters(model))
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    bad = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or bad:
        raise ValueError(f"LoRA state does not match: missing {missing}, unexpected {unexpected}, bad shapes {bad}")
    with torch.no_grad():
        for k, p in own.items():
            p.copy_(state[k].to(p.device, p.dtype))
