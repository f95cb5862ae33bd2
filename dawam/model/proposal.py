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
                 x_scale_m: float, y_scale_m: float, num_label_columns: int = 0) -> None:
        super().__init__()
        if vocabulary.ndim != 3 or vocabulary.shape[-1] != 3:
            raise ValueError(f"vocabulary: expected (V, T, 3) poses, got {tuple(vocabulary.shape)}")
        self.register_buffer("vocabulary", vocabulary.to(torch.float32).clone())
        self.x_scale_m, self.y_scale_m = x_scale_m, y_scale_m
        self.embed = mlp([POSE_FEATURES * vocabulary.shape[1], d, d])
        self.blocks = nn.ModuleList(CrossBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)
        self.logit = nn.Linear(d, 1)
        self.label_head = nn.Linear(d, num_label_columns) if num_label_columns else None

    @property
    def vocab_size(self) -> int:
        return int(self.vocabulary.shape[0])

    def forward(self, context: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """context (B, C, d), ego (B, d) -> logits (B, V)."""
        return self.forward_with_labels(context, ego)[0]

    def forward_with_labels(self, context: torch.Tensor, ego: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """context (B, C, d), ego (B, d) -> logits (B, V) and label logits (B, V, F + 1) (None without the head)."""
        v = self.embed(normalise_poses(self.vocabulary, self.x_scale_m, self.y_scale_m).flatten(-2))  # (V, d)
        h = self._features(v[None] + ego[:, None], context)
        return self.logit(h).squeeze(-1), None if self.label_head is None else self.label_head(h)

    def _features(self, q: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Queries (B, Q, d) -> features (B, Q, d). Queries attend only to the context, never to each other, so a
        query's features do not depend on which other queries share the call."""
        for blk in self.blocks:
            q = blk(q, context)
        return self.norm(q)

    def log_prob(self, context: torch.Tensor, ego: torch.Tensor, poses: torch.Tensor,
                 vocab_logits: torch.Tensor | None = None) -> torch.Tensor:
        """log p_proposal of any trajectories (B, N, T, 3) -> (B, N): each one's logit minus the log-sum-exp of the
        vocabulary's logits, so a vocabulary entry gets its log-softmax value and a trajectory off the vocabulary
        (a hard negative) is measured against the same normaliser. ``vocab_logits`` (B, V): this scene's
        vocabulary logits when :meth:`forward` already computed them (else they are computed here)."""
        v = 0 if vocab_logits is not None else self.vocab_size
        if v:
            poses = torch.cat([self.vocabulary[None].expand(poses.shape[0], -1, -1, -1), poses], 1)
        feats = normalise_poses(poses, self.x_scale_m, self.y_scale_m).flatten(-2)
        logits = self.logit(self._features(self.embed(feats) + ego[:, None], context)).squeeze(-1).float()
        if vocab_logits is None:
            vocab_logits = logits[:, :v]
        return logits[:, v:] - torch.logsumexp(vocab_logits.float(), dim=-1, keepdim=True)

    def top_k(self, logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """logits (B, V) -> indices (B, k) (best first) and candidate poses (B, k, T, 3)."""
        if not 1 <= k <= self.vocab_size:
            raise ValueError(f"cannot keep top {k} of a vocabulary of {self.vocab_size}")
        idx = logits.detach().topk(k, dim=-1).indices
        return idx, self.vocabulary[idx]
