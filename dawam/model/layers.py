"""Small transformer pieces shared by the heads (pre-norm, SDPA)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class FeedForward(nn.Module):
    def __init__(self, dim: int, ratio: float) -> None:
        super().__init__()
        hidden = int(dim * ratio)
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class MultiHeadAttention(nn.Module):
    """Attention of queries (..., Lq, D) over keys/values (..., Lk, D); leading dims are flattened for SDPA."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor) -> torch.Tensor:
        """x_q (*lead_kv, *extra, Lq, D), x_kv (*lead_kv, Lk, D).

        Extra query dims (e.g. candidates) are folded into the query length, so keys/values shared by all
        candidates of a scene are projected once and never repeated (exactly equivalent: queries do not interact).
        """
        d, h = x_q.shape[-1], self.heads
        n_lead = x_kv.ndim - 2
        out_shape = x_q.shape
        q_in = x_q.reshape(*x_q.shape[:n_lead], -1, d)
        lq, lk = q_in.shape[-2], x_kv.shape[-2]
        q = self.q(q_in).reshape(-1, lq, h, d // h).transpose(1, 2)
        k, v = self.kv(x_kv).reshape(-1, lk, 2, h, d // h).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(q, k, v)
        return self.out(o.transpose(1, 2).reshape(out_shape))


class CrossBlock(nn.Module):
    """x <- x + CrossAttn(LN x, LN ctx); x <- x + FFN(x)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn = FeedForward(dim, mlp_ratio)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm_q(x), self.norm_kv(ctx))
        return x + self.ffn(x)


class SelfBlock(nn.Module):
    """Pre-norm transformer encoder block over (..., L, D)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn = FeedForward(dim, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm(x)
        x = x + self.attn(y, y)
        return x + self.ffn(x)


def mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)
