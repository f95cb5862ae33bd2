"""Future predictors P_phi: cross-attention with queries from the action a_i and K = V = Z_t.

* :class:`DensePredictor` (paper): M = Hp*Wp query tokens per candidate, ``query_m = pos_m + a_i`` (optionally
  ``+ Z_t[m]``), cross-attending to ``Z_t + pos``; all N candidates in one batched pass (candidates are folded into
  the query length, so K/V are computed once per scene). ``action=None`` gives the proposal-invariant shared future.
* :class:`CompactPredictor` (authors' code): 8 tokens per candidate, one per waypoint (pose token + a_i), each block
  self-attention over the 8 then cross-attention to Z_t. :class:`DenseDecoder` turns one candidate's 8 tokens into the
  dense M-token map for L_pred (training, expert-matched candidate only).
"""

from __future__ import annotations

import torch
from torch import nn

from dawam.model.layers import CrossBlock, SelfBlock


class DensePredictor(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float, depth: int, query: str = "action") -> None:
        super().__init__()
        self.query = query
        self.blocks = nn.ModuleList(CrossBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)

    def forward(self, scene: torch.Tensor, pos: torch.Tensor, action: torch.Tensor | None) -> torch.Tensor:
        """scene (B, M, d), pos (M, d), action (B, N, d) or None -> Z_hat (B, N, M, d) (N = 1 without action)."""
        q = pos.expand(scene.shape[0], 1, *pos.shape)
        if action is not None:
            q = q + action[:, :, None, :]
        if self.query == "action_plus_current":
            q = q + scene[:, None]
        kv = scene + pos
        for blk in self.blocks:
            q = blk(q, kv)
        return self.norm(q)


class CompactPredictor(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float, depth: int) -> None:
        super().__init__()
        self.self_blocks = nn.ModuleList(SelfBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.cross_blocks = nn.ModuleList(CrossBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)

    def forward(self, scene: torch.Tensor, pos: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """scene (B, M, d), pos (M, d), queries (B, N, T, d) -> (B, N, T, d)."""
        kv = scene + pos
        q = queries
        for sb, cb in zip(self.self_blocks, self.cross_blocks, strict=True):
            q = cb(sb(q), kv)
        return self.norm(q)


class DenseDecoder(nn.Module):
    """Dense future map from compact tokens: queries = current tokens + pos (residual on Z_t), K = V = the 8 tokens."""

    def __init__(self, d: int, heads: int, mlp_ratio: float, depth: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(CrossBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)

    def forward(self, scene: torch.Tensor, pos: torch.Tensor, compact: torch.Tensor) -> torch.Tensor:
        """scene (B, M, d), pos (M, d), compact (B, T, d) -> (B, M, d)."""
        q = scene + pos
        for blk in self.blocks:
            q = blk(q, compact)
        return self.norm(q)
