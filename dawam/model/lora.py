"""Hand-rolled LoRA: separate adapters on the q and v projections of the fused ``attn.qkv`` (the paper's placement),
optionally on other ``nn.Linear`` layers selected by a regex on module names.

:class:`LoRALinear` *is* an ``nn.Linear`` (same ``weight``/``bias`` names, so official checkpoints still load
strictly) plus low-rank updates scaled by alpha / r. On a whole layer: ``lora_A`` (r, in) and ``lora_B`` (out, r),
y = W x + b + (alpha / r) B A x. On parts of a fused qkv layer (out = 3·D): one ``lora_A_<p>`` (r, in) and
``lora_B_<p>`` (D, r) per adapted projection p in q, k, v, each adding to its own third only, so q and v get rank r
each and nothing is spent on k. A is Kaiming-uniform and B zero, so an injected model starts identical to the base.
Why not peft: it is not installed and pulls in transformers/accelerate; the low-level peft route also needs
hand-written save/load (docs/model.md).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

LORA_MARK = "lora_"
QKV = "qkv"
# Every choice of projections of a fused qkv layer that get their own adapter ("" = none), in q, k, v order.
QKV_PARTS: tuple[str, ...] = ("", "q", "k", "v", "qk", "qv", "kv", "qkv")
# The fused q/k/v projection of every ViT block (the official module name).
QKV_PATTERN = r"blocks\.\d+\.attn\.qkv"


class LoRALinear(nn.Linear):
    """Linear layer with low-rank updates: one on the whole output (``parts=""``), or one per listed third of a fused
    qkv output (``parts`` a subsequence of "qkv"). ``dropout`` applies to the adapters' input only, in training
    passes that record gradients: the stop-gradient target branch (EMA, frozen, shared) stays deterministic."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float, parts: str = "", dropout: float = 0.0) -> None:
        nn.Module.__init__(self)
        self.in_features, self.out_features = base.in_features, base.out_features
        self.weight = base.weight  # share the Parameter objects: no copy, names unchanged
        self.bias = base.bias
        if parts not in QKV_PARTS:
            raise ValueError(f"parts must be one of {QKV_PARTS}, got {parts!r}")
        if parts and self.out_features % 3:
            raise ValueError(f"q/k/v adapters need a fused qkv layer (out divisible by 3), got {self.out_features}")
        self.parts, self.scale, self.dropout = parts, alpha / rank, dropout
        out = self.out_features // 3 if parts else self.out_features
        like = {"device": base.weight.device, "dtype": base.weight.dtype}
        for suffix in [f"_{p}" for p in parts] or [""]:
            a = nn.Parameter(torch.empty(rank, self.in_features, **like))
            if a.device.type != "meta":
                nn.init.kaiming_uniform_(a, a=math.sqrt(5))
            self.register_parameter(f"lora_A{suffix}", a)
            self.register_parameter(f"lora_B{suffix}", nn.Parameter(torch.zeros(out, rank, **like)))

    def _delta(self, h: torch.Tensor, suffix: str = "") -> torch.Tensor:
        return F.linear(F.linear(h, getattr(self, f"lora_A{suffix}")), getattr(self, f"lora_B{suffix}")) * self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.linear(x, self.weight, self.bias)
        h = F.dropout(x, self.dropout) if self.dropout and self.training and torch.is_grad_enabled() else x
        if not self.parts:
            return y + self._delta(h)
        thirds = list(y.chunk(3, dim=-1))
        for p in self.parts:
            thirds[QKV.index(p)] = thirds[QKV.index(p)] + self._delta(h, f"_{p}")
        return torch.cat(thirds, dim=-1)


def inject_lora(model: nn.Module, *, rank: int, alpha: float, qkv_parts: str = "qv", targets: str = "",
                dropout: float = 0.0) -> list[str]:
    """Add adapters in place: separate ones on the ``qkv_parts`` projections of every fused ``blocks.N.attn.qkv``,
    and one on the whole output of every other ``nn.Linear`` whose full name matches the regex ``targets``.

    Returns the names of the adapted modules (sorted). Raises ValueError when nothing would be adapted, when
    ``targets`` matches no ``nn.Linear`` (a wrong regex must not pass silently) or when it also catches a qkv layer
    that ``qkv_parts`` already adapts.
    """
    if qkv_parts not in QKV_PARTS:
        raise ValueError(f"qkv_parts must be one of {QKV_PARTS}, got {qkv_parts!r}")
    linears = {n: m for n, m in model.named_modules() if isinstance(m, nn.Linear) and not isinstance(m, LoRALinear)}
    plan: dict[str, str] = {}
    if qkv_parts:
        plan = {n: qkv_parts for n in linears if re.fullmatch(QKV_PATTERN, n)}
        if not plan:
            raise ValueError(f"qkv_parts={qkv_parts!r}: no fused qkv layer ({QKV_PATTERN}) in the model")
    if targets:
        regex = re.compile(targets)
        extra = [n for n in linears if regex.fullmatch(n)]
        if not extra:
            raise ValueError(f"LoRA pattern {targets!r} matched no nn.Linear module")
        twice = sorted(set(extra) & set(plan))
        if twice:
            raise ValueError(f"LoRA pattern {targets!r} also matches {twice[:3]}, already adapted by qkv_parts="
                             f"{qkv_parts!r}; set qkv_parts='' for one joint adapter on the fused qkv")
        plan.update(dict.fromkeys(extra, ""))
    if not plan:
        raise ValueError("LoRA adapts nothing: set qkv_parts and/or targets")
    for name, parts in plan.items():
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, LoRALinear(linears[name], rank, alpha, parts, dropout))
    return sorted(plan)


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
