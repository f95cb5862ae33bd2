"""Proposal module: scores every entry of a trajectory vocabulary (V, T, 3) from the scene and keeps the top N.

Hydra-style: each vocabulary entry is embedded by an MLP of its normalised poses, the ego token (status + command)
is added, and ``proposal_depth`` cross-attention blocks attend to the scene context tokens; a linear layer gives one
logit per entry. Trained by :func:`dawam.losses.proposal_loss` (imitation target softmax(-ADE / temperature)).
Selection uses the detached logits (top-k is not differentiable); the candidates are vocabulary poses.
"""

from __future__ import annotations

import torch
from torch import nn

from dawam.model.layers import CrossBlock, mlp
from dawam.model.trajectory import POSE_FEATURES, normalise_poses


class ProposalHead(nn.Module):
    def __init__(self, vocabulary: torch.Tensor, d: int, heads: int, mlp_ratio: float, depth: int,
                 x_scale_m: float, y_scale_m: float) -> None:
        super().__init__()
        if vocabulary.ndim != 3 or vocabulary.shape[-1] != 3:
            raise ValueError(f"vocabulary: expected (V, T, 3) poses, got {tuple(vocabulary.shape)}")
        self.register_buffer("vocabulary", vocabulary.to(torch.float32).clone())
        self.x_scale_m, self.y_scale_m = x_scale_m, y_scale_m
        self.embed = mlp([POSE_FEATURES * vocabulary.shape[1], d, d])
        self.blocks = nn.ModuleList(CrossBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)
        self.logit = nn.Linear(d, 1)

    @property
    def vocab_size(self) -> int:
        return int(self.vocabulary.shape[0])

    def forward(self, context: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """context (B, C, d), ego (B, d) -> logits (B, V)."""
        v = self.embed(normalise_poses(self.vocabulary, self.x_scale_m, self.y_scale_m).flatten(-2))  # (V, d)
        q = v[None] + ego[:, None]
        for blk in self.blocks:
            q = blk(q, context)
        return self.logit(self.norm(q)).squeeze(-1)

    def top_k(self, logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """logits (B, V) -> indices (B, k) (best first) and candidate poses (B, k, T, 3)."""
        if not 1 <= k <= self.vocab_size:
            raise ValueError(f"cannot keep top {k} of a vocabulary of {self.vocab_size}")
        idx = logits.detach().topk(k, dim=-1).indices
        return idx, self.vocabulary[idx]
