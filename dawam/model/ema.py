"""EMA target-encoder update: theta_bar <- mu * theta_bar + (1 - mu) * theta, over the trainable weights only."""

from __future__ import annotations

import torch
from torch import nn


def ema_momentum(step: int, start: float, end: float, ramp_steps: int) -> float:
    """Momentum after ``step`` optimiser steps: linear from ``start`` to ``end`` over ``ramp_steps``, then ``end``.

    ``ramp_steps = 0`` means constant ``start`` (V-JEPA 2: 0.99925); past the ramp the value is clamped at ``end``
    as in V-JEPA 2.1.
    """
    if ramp_steps <= 0:
        return float(start)
    frac = min(max(step, 0) / ramp_steps, 1.0)
    return float(start + (end - start) * frac)


def ema_pairs(online: nn.Module, target: nn.Module) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """(target tensors, online tensors) for the online parameters with ``requires_grad`` (matched by name).

    Frozen base weights are skipped: under LoRA they are identical in both copies and an EMA would be a costly no-op.
    """
    tgt = dict(target.named_parameters())
    t_list, o_list = [], []
    for name, p in online.named_parameters():
        if not p.requires_grad:
            continue
        if name not in tgt:
            raise KeyError(f"EMA: target encoder has no parameter '{name}'")
        t_list.append(tgt[name])
        o_list.append(p)
    return t_list, o_list


@torch.no_grad()
def ema_update_(target_params: list[torch.Tensor], online_params: list[torch.Tensor], momentum: float) -> None:
    """In place: t = momentum * t + (1 - momentum) * o for each pair."""
    for t, o in zip(target_params, online_params, strict=True):
        t.lerp_(o.detach().to(t.dtype), 1.0 - momentum)
