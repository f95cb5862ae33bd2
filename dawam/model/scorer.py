"""Scorer S_psi and its heads.

Per candidate, a transformer runs over the token sequence ``[a_i ; context tokens ; Z_hat_i tokens]`` (each group
with a learned type embedding, futures with a position embedding); h_i is the output at the a_i slot, so every
future token interacts with the action and the scene at token level (no pooling of futures into one vector).
The context tokens (C pooled from Z_t by cross-attention plus one ego-status/command token) are computed once per
scene and shared by the N candidates, which keeps N = 32 dense futures affordable.

Heads: one linear layer gives the factor logits q_hat_i (one output per factor, i.e. dedicated linear heads); the
utility head is an MLP on ``[h_i ; sigmoid(q_hat_i)]`` giving the utility logit s_hat_i. Inference = argmax s_hat_i.
With ``imitation`` one more linear head gives an imitation logit (the candidate's closeness to the expert, trained
by :func:`dawam.losses.imitation_loss`) whose sigmoid joins the utility head's input. With
``utility="pdm_residual"`` the MLP's output is added to logit(PDM(sigmoid(q_hat_i))), the PDM score aggregated from
the predicted factors as NAVSIM aggregates labels, so s_hat_i starts from the factors' verdict and the MLP learns
what they miss. With ``prior`` the candidate's proposal log-probability / log V (given, detached) joins the utility
head's input too, so the utility learns how far to trust the imitation prior.
"""

from __future__ import annotations

import torch
from torch import nn

from dawam.model.layers import CrossBlock, SelfBlock, mlp
from pipeline.pdm.labels import PDMS_V1_MULTIPLIERS, PDMS_V1_WEIGHTS

# Ego-status normalisation (divide): vx, vy (m/s), ax, ay (m/s^2), yaw rate (rad/s).
EGO_STATUS_SCALE: tuple[float, ...] = (10.0, 2.0, 3.0, 3.0, 0.5)
NUM_COMMANDS = 4


class SceneContext(nn.Module):
    """C learned queries cross-attend to Z_t -> (B, C, d); plus an ego token from ego status and command."""

    def __init__(self, d: int, heads: int, mlp_ratio: float, num_tokens: int) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_tokens, d) * 0.02)
        self.pool = CrossBlock(d, heads, mlp_ratio)
        self.ego_mlp = mlp([len(EGO_STATUS_SCALE), d, d])
        self.command_embed = nn.Embedding(NUM_COMMANDS, d)
        self.register_buffer("ego_scale", torch.tensor(EGO_STATUS_SCALE), persistent=False)

    def ego_token(self, ego_status: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """(B, 5), (B,) -> (B, d)."""
        if not command.is_cuda and (command.min() < 0 or command.max() >= NUM_COMMANDS):  # no GPU sync
            raise ValueError(f"command values must be in 0..{NUM_COMMANDS - 1}")
        return self.ego_mlp(ego_status / self.ego_scale) + self.command_embed(command)

    def forward(self, scene: torch.Tensor, pos: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """scene (B, M, d), pos (M, d), ego (B, d) -> context (B, C + 1, d)."""
        q = self.queries.expand(scene.shape[0], -1, -1)
        return torch.cat([self.pool(q, scene + pos), ego[:, None]], dim=1)


class TrajectoryScorer(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float, depth: int, num_future_tokens: int,
                 factors: tuple[str, ...], imitation: bool = False, utility: str = "mlp", prior: bool = False
                 ) -> None:
        super().__init__()
        self.type_embed = nn.Parameter(torch.randn(3, d) * 0.02)  # action, context, future
        self.future_pos = nn.Parameter(torch.randn(num_future_tokens, d) * 0.02)
        self.blocks = nn.ModuleList(SelfBlock(d, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(d)
        num_factors = len(factors)
        self.factor_head = nn.Linear(d, num_factors)
        self.imitation_head = nn.Linear(d, 1) if imitation else None
        self.takes_log_prior = prior
        self.utility_head = mlp([d + num_factors + int(imitation) + int(prior), d, 1])
        self.pdm_residual = utility == "pdm_residual"
        if self.pdm_residual:
            self.register_buffer("multiplier_index", torch.tensor([factors.index(f) for f in PDMS_V1_MULTIPLIERS]),
                                 persistent=False)
            self.register_buffer("weighted_index", torch.tensor([factors.index(f) for f in PDMS_V1_WEIGHTS]),
                                 persistent=False)
            w = torch.tensor(list(PDMS_V1_WEIGHTS.values()))
            self.register_buffer("factor_weights", w / w.sum(), persistent=False)
        elif utility != "mlp":
            raise ValueError(f"unknown utility head {utility!r}")

    def forward(self, action: torch.Tensor, context: torch.Tensor, future: torch.Tensor | None,
                log_prior: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """action (B, N, d), context (B, C, d), future (B, N, Mf, d) or None, log_prior (B, N) (with ``prior``:
        the proposal log-probability already divided by log V) ->
        h (B, N, d), factor logits (B, N, F), utility logits (B, N), imitation logits (B, N) or None."""
        if self.takes_log_prior != (log_prior is not None):
            raise ValueError("TrajectoryScorer: log_prior must be given exactly when the scorer was built with prior")
        b, n, d = action.shape
        parts = [(action + self.type_embed[0])[:, :, None],
                 (context + self.type_embed[1])[:, None].expand(b, n, -1, -1)]
        if future is not None:
            parts.append(future.expand(b, n, -1, -1) + self.future_pos + self.type_embed[2])
        x = torch.cat(parts, dim=2)
        for blk in self.blocks:
            x = blk(x)
        h = self.norm(x[:, :, 0])
        factor_logits = self.factor_head(h)
        probs = torch.sigmoid(factor_logits)
        feats = [h, probs]
        imitation = None
        if self.imitation_head is not None:
            imitation = self.imitation_head(h).squeeze(-1)
            feats.append(torch.sigmoid(imitation)[..., None])
        if log_prior is not None:
            feats.append(log_prior.to(h.dtype)[..., None])
        utility = self.utility_head(torch.cat(feats, dim=-1)).squeeze(-1)
        if self.pdm_residual:
            pdm = (probs[..., self.multiplier_index].prod(-1)
                   * (probs[..., self.weighted_index] * self.factor_weights).sum(-1))
            # clamped so a confident veto stays a finite logit (about -9.2) the residual can still outweigh
            utility = utility + torch.logit(pdm.clamp(1e-4, 1.0 - 1e-4))
        return h, factor_logits, utility, imitation
