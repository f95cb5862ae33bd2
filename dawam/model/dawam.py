"""The DA-WAM planner: encoder E_theta, target encoder (training only), E_tau, P_phi, S_psi and the proposal module.

Typical use::

    model = DAWAM(cfg, vocabulary)                       # vocabulary (V, 8, 3) from the bank
    out = model(inp, candidates, valid, future_frame=f, expert_index=i_exp)     # training
    plan = model.plan(inp)                               # inference: proposals -> scores -> argmax

Training with the model's own proposals, one encoder pass::

    enc = model.encode(inp)
    prop = model.propose(enc, cfg.num_candidates)        # indices into the vocabulary, for label look-up
    out = model.score(enc, candidates, valid, future_frame=f, expert_index=i_exp)

Training (proposals, labels, negatives, expert matching, losses) is :func:`dawam.trainer.forward_losses`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dawam.batch import ModelInput
from dawam.model.checkpoint import load_vjepa_checkpoint
from dawam.model.config import ModelConfig
from dawam.model.ema import ema_momentum, ema_pairs, ema_update_
from dawam.model.layers import CrossBlock
from dawam.model.lora import inject_lora, mark_only_lora_trainable
from dawam.model.predictor import CompactPredictor, DenseDecoder, DensePredictor
from dawam.model.proposal import ProposalHead
from dawam.model.scorer import SceneContext, TrajectoryScorer
from dawam.model.trajectory import TrajectoryEncoder
from dawam.model.vit import VisionTransformer

TARGET_PREFIX = "target_encoder."


@dataclass
class SceneEncoding:
    """One encoder pass, reused by the proposal module and the scorer.

    Attributes:
        scene: (B, M, d) projected scene tokens Z_t.
        context: (B, C + 1, d) pooled context tokens + ego token.
        ego: (B, d) ego-status/command token.
        frames: (B, 2, 3, H, W) the input frames (the ``pair`` target clip needs X_t).
    """

    scene: torch.Tensor
    context: torch.Tensor
    ego: torch.Tensor
    frames: torch.Tensor


@dataclass
class Proposals:
    """indices (B, k) into the vocabulary (best first); candidates (B, k, T, 3); logits (B, V); label_logits
    (B, V, F + 1) every entry's predicted label columns (``proposal_factors``), else None."""

    indices: torch.Tensor
    candidates: torch.Tensor
    logits: torch.Tensor
    label_logits: torch.Tensor | None = None


@dataclass
class ModelOutput:
    """Per-candidate outputs of :meth:`DAWAM.score`.

    Attributes:
        scores: (B, N) utility logits s_hat (argmax over valid candidates = the plan).
        factor_logits: (B, N, F) factor logits q_hat (``factor_probs`` = sigmoid).
        action_queries: (B, N, d) a_i.
        scene_latent: (B, M, d) projected Z_t.
        pred_future: (B, N, Mf, d) the futures the scorer saw, or None (future = none).
        pred_target: (B, M, Dt) prediction in target space for L_pred (expert-matched candidate, or the shared
            future), or None when not requested / not applicable.
        target_future: (B, M, Dt) layer-normed target Z_{t+0.5 s} (training only), or None.
        proposal_logits: (B, V) vocabulary logits (when the model has a vocabulary).
        imitation_logits: (B, N) the scorer's imitation logits (``scorer_imitation``), else None.
        vocab_label_logits: (B, V, F + 1) the proposal module's label logits of every vocabulary entry
            (``proposal_factors``; training), else None.
    """

    scores: torch.Tensor
    factor_logits: torch.Tensor
    action_queries: torch.Tensor
    scene_latent: torch.Tensor
    pred_future: torch.Tensor | None = None
    pred_target: torch.Tensor | None = None
    target_future: torch.Tensor | None = None
    proposal_logits: torch.Tensor | None = None
    imitation_logits: torch.Tensor | None = None
    vocab_label_logits: torch.Tensor | None = None

    @property
    def factor_probs(self) -> torch.Tensor:
        return torch.sigmoid(self.factor_logits)


def selection_scores(utility: torch.Tensor, log_prior: torch.Tensor | None, prior_weight: float,
                     candidate_valid: torch.Tensor | None) -> torch.Tensor:
    """(B, N) plan-selection scores: the utility logits s_hat, plus ``prior_weight`` x the proposal log-probability
    when the candidates were proposed and the weight is > 0; invalid candidates -inf."""
    scores = utility
    if log_prior is not None and prior_weight > 0:
        scores = scores.float() + prior_weight * log_prior
    if candidate_valid is not None:
        scores = scores.masked_fill(~candidate_valid, float("-inf"))
    return scores


@dataclass
class PlanOutput:
    """trajectory (B, T, 3) chosen; index (B,) into candidates; candidates (B, N, T, 3); scores (B, N) the
    selection scores (:func:`selection_scores`); utility (B, N) the scorer's utility logits s_hat; factors (B, N, F)
    probabilities; proposal_indices (B, N) vocabulary indices (None for given candidates); log_prior (B, N) the
    proposal module's log-probabilities of proposed candidates (None for given ones); candidate_valid as given."""

    trajectory: torch.Tensor
    index: torch.Tensor
    candidates: torch.Tensor
    scores: torch.Tensor
    factors: torch.Tensor
    proposal_indices: torch.Tensor | None
    utility: torch.Tensor | None = None
    log_prior: torch.Tensor | None = None
    candidate_valid: torch.Tensor | None = None

    def reselect(self, prior_weight: float) -> PlanOutput:
        """The plan another selection rule (``plan_prior_weight``) picks from the same candidates and scores: what
        :meth:`DAWAM.plan` with that weight returns, without running the model again."""
        scores = selection_scores(self.utility, self.log_prior, prior_weight, self.candidate_valid)
        trajectory, best = _best(self.candidates, scores)
        return dataclasses.replace(self, trajectory=trajectory, index=best, scores=scores)


def _best(candidates: torch.Tensor, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The highest-scoring candidate of every scene: (B, T, 3) poses and (B,) indices."""
    best = scores.argmax(dim=1)
    return candidates[torch.arange(candidates.shape[0], device=candidates.device), best], best


def _as_vocab(vocabulary: torch.Tensor | np.ndarray | None) -> torch.Tensor | None:
    if vocabulary is None:
        return None
    return torch.as_tensor(np.asarray(vocabulary) if not isinstance(vocabulary, torch.Tensor) else vocabulary,
                           dtype=torch.float32)


class DAWAM(nn.Module):
    def __init__(self, cfg: ModelConfig, vocabulary: torch.Tensor | np.ndarray | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.register_buffer("pixel_mean", torch.tensor(cfg.pixel_mean).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg.pixel_std).view(1, 3, 1, 1, 1), persistent=False)

        # Online encoder; pretrained weights go in before adapters and before the target copy, so all line up.
        self.encoder = VisionTransformer(
            embed_dim=cfg.vit_embed_dim, depth=cfg.vit_depth, heads=cfg.vit_heads, mlp_ratio=cfg.vit_mlp_ratio,
            patch_size=cfg.patch_size, tubelet_size=cfg.tubelet_size, version=cfg.encoder_version,
            levels=cfg.num_hier_levels, rope_ref_grid=cfg.rope_ref_grid if cfg.rope_interpolate else None,
            modality_embed=cfg.vit_modality_embed, image_patch_embed=cfg.vit_image_patch_embed)
        if cfg.pretrained:
            load_vjepa_checkpoint(self.encoder, cfg.pretrained)
        self.lora_modules: list[str] = []
        if cfg.encoder == "lora":
            self.lora_modules = inject_lora(self.encoder, rank=cfg.lora_rank, alpha=cfg.lora_alpha,
                                            qkv_parts=cfg.lora_qkv_parts, targets=cfg.lora_targets,
                                            dropout=cfg.lora_dropout)
            mark_only_lora_trainable(self.encoder)
        elif cfg.encoder == "frozen":
            self.encoder.requires_grad_(False)

        # Target encoder: only for variants with L_pred; "shared" reuses the online encoder under stop-grad.
        self.target_encoder: VisionTransformer | None = None
        if cfg.uses_target and cfg.target in ("ema", "frozen", "separate"):
            self.target_encoder = copy.deepcopy(self.encoder)
            if cfg.target in ("ema", "frozen"):
                self.target_encoder.requires_grad_(False)

        # Heads.
        m = cfg.num_scene_tokens
        self.scene_proj = nn.Sequential(nn.Linear(cfg.encoder_out_dim, d), nn.LayerNorm(d))
        self.scene_pos = nn.Parameter(torch.randn(m, d) * 0.02)
        self.context = SceneContext(d, cfg.head_heads, cfg.head_mlp_ratio, cfg.context_tokens)
        self.traj_encoder = TrajectoryEncoder(d, cfg.num_poses, cfg.traj_x_scale_m, cfg.traj_y_scale_m)
        ratio, heads = cfg.head_mlp_ratio, cfg.head_heads
        self.predictor: nn.Module | None = None
        self.dense_decoder: DenseDecoder | None = None
        self.current_pool: CrossBlock | None = None
        if cfg.future in ("shared_global", "action_conditioned"):
            if cfg.future_tokens == "dense":
                self.predictor = DensePredictor(d, heads, ratio, cfg.predictor_depth, cfg.predictor_query)
            else:
                self.predictor = CompactPredictor(d, heads, ratio, cfg.predictor_depth)
                self.dense_decoder = DenseDecoder(d, heads, ratio, cfg.predictor_depth)
                self.shared_queries = nn.Parameter(torch.randn(cfg.num_poses, d) * 0.02)
            self.target_head = nn.Linear(d, cfg.encoder_out_dim)
        elif cfg.future == "current_latent" and cfg.future_tokens == "compact":
            self.current_queries = nn.Parameter(torch.randn(cfg.num_poses, d) * 0.02)
            self.current_pool = CrossBlock(d, heads, ratio)
        self.scorer = TrajectoryScorer(d, heads, ratio, cfg.scorer_depth, cfg.num_future_tokens, cfg.factors,
                                       imitation=cfg.scorer_imitation, utility=cfg.scorer_utility,
                                       prior=cfg.scorer_prior)
        vocab = _as_vocab(vocabulary)
        if cfg.scorer_prior and vocab is None:
            raise ValueError("model.scorer_prior needs the proposal module, i.e. a vocabulary")
        self.proposal = (ProposalHead(vocab, d, heads, ratio, cfg.proposal_depth, cfg.traj_x_scale_m,
                                      cfg.traj_y_scale_m, len(cfg.factors) + 1 if cfg.proposal_factors else 0)
                         if vocab is not None else None)

    # ------------------------------------------------------------------ encoders
    def _normalise(self, x_bcthw: torch.Tensor) -> torch.Tensor:
        return (x_bcthw - self.pixel_mean.to(x_bcthw.dtype)) / self.pixel_std.to(x_bcthw.dtype)

    def _run_encoder(self, enc: nn.Module, clip_bcthw: torch.Tensor) -> torch.Tensor:
        return enc(self._normalise(clip_bcthw), hierarchical=self.cfg.encoder_features == "hierarchical")

    def encode(self, inp: ModelInput) -> SceneEncoding:
        """Online path: frames -> Z_t (B, M, d), context tokens and the ego token."""
        inp.validate()
        if tuple(inp.frames.shape[-2:]) != self.cfg.image_hw:
            raise ValueError(f"ModelInput.frames: expected H, W = {self.cfg.image_hw}, got "
                             f"{tuple(inp.frames.shape[-2:])}")
        clip = inp.frames.transpose(1, 2)  # (B, 3, 2, H, W)
        if self.cfg.encoder == "frozen":
            with torch.no_grad():
                z = self._run_encoder(self.encoder, clip)
        else:
            z = self._run_encoder(self.encoder, clip)
        scene = self.scene_proj(z)
        ego = self.context.ego_token(inp.ego_status.to(self.scene_pos.dtype), inp.command.long())
        return SceneEncoding(scene=scene, context=self.context(scene, self.scene_pos, ego), ego=ego,
                             frames=inp.frames)

    def target_features(self, future_frame: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Z_{t+0.5 s}: target encoder on the future frame (B, 3, H, W), layer-normed per level -> (B, M, Dt).

        Stop-gradient except for target = "separate" (its own trainable copy).
        """
        mode = self.cfg.target_clip
        if mode == "repeat":
            clip = torch.stack([future_frame, future_frame], dim=2)
        elif mode == "pair":
            clip = torch.stack([frames[:, 1], future_frame], dim=2)
        else:
            clip = future_frame[:, :, None]
        enc = self.encoder if self.target_encoder is None else self.target_encoder
        if self.cfg.target == "separate":
            z = self._run_encoder(enc, clip)
        else:
            with torch.no_grad():
                z = self._run_encoder(enc, clip)
        d = self.cfg.vit_embed_dim
        z = F.layer_norm(z.unflatten(-1, (-1, d)), (d,)).flatten(-2)  # each hierarchical level separately
        return z if self.cfg.target == "separate" else z.detach()

    # ------------------------------------------------------------------ heads
    def propose(self, enc: SceneEncoding | ModelInput, k: int | None = None) -> Proposals:
        """Score the vocabulary and keep the top ``k`` (default ``cfg.num_candidates``)."""
        if self.proposal is None:
            raise RuntimeError("DAWAM was built without a vocabulary; pass vocabulary= to use proposals")
        if isinstance(enc, ModelInput):
            enc = self.encode(enc)
        logits, label_logits = self.proposal.forward_with_labels(enc.context, enc.ego)
        idx, cand = self.proposal.top_k(logits, k or self.cfg.num_candidates)
        return Proposals(indices=idx, candidates=cand, logits=logits, label_logits=label_logits)

    def _futures(self, enc: SceneEncoding, action: torch.Tensor, pose_tokens: torch.Tensor,
                 expert_index: torch.Tensor | None, want_target: bool
                 ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Scorer-side futures (B, N or 1, Mf, d) and the target-space prediction (B, M, Dt) or None."""
        cfg, scene, pos = self.cfg, enc.scene, self.scene_pos
        b = scene.shape[0]
        if cfg.future == "none":
            return None, None
        if cfg.future == "current_latent":
            if self.current_pool is None:
                return scene[:, None], None
            q = self.current_queries.expand(b, -1, -1)
            return self.current_pool(q, scene + pos)[:, None], None
        shared = cfg.future == "shared_global"
        if cfg.future_tokens == "dense":
            fut = self.predictor(scene, pos, None if shared else action)  # (B, N|1, M, d)
        else:
            queries = self.shared_queries.expand(b, 1, -1, -1) if shared else pose_tokens + action[:, :, None]
            fut = self.predictor(scene, pos, queries)  # (B, N|1, 8, d)
        if not want_target or (not shared and expert_index is None):
            return fut, None
        if shared:
            sel = fut[:, 0]
        else:
            rows = torch.arange(b, device=fut.device)
            sel = fut[rows, expert_index.clamp(min=0)]  # -1 (no eligible candidate) is masked by the loss
        dense = sel if self.dense_decoder is None else self.dense_decoder(scene, pos, sel)
        return fut, self.target_head(dense)

    def score(self, enc: SceneEncoding, candidates: torch.Tensor, candidate_valid: torch.Tensor | None = None, *,
              future_frame: torch.Tensor | None = None, expert_index: torch.Tensor | None = None,
              with_target: bool = True, vocab_logits: torch.Tensor | None = None) -> ModelOutput:
        """Predict futures and score candidates (B, N, T, 3) given one encoder pass.

        ``candidate_valid`` is accepted for API symmetry: candidates never interact, so padding needs no mask here;
        losses and :meth:`plan` mask invalid slots. ``future_frame`` (training) adds the target branch when
        ``with_target``; ``expert_index`` (B,) selects the candidate whose future is decoded into target space.
        ``vocab_logits`` (B, V): the proposal module's logits of this pass, reused by ``scorer_prior``.
        """
        if candidates.ndim != 4 or candidates.shape[0] != enc.scene.shape[0]:
            raise ValueError(f"candidates: expected (B, N, T, 3) with B = {enc.scene.shape[0]}, got "
                             f"{tuple(candidates.shape)}")
        if candidate_valid is not None and candidate_valid.shape != candidates.shape[:2]:
            raise ValueError(f"candidate_valid: expected {tuple(candidates.shape[:2])}, got "
                             f"{tuple(candidate_valid.shape)}")
        train_target = with_target and future_frame is not None and self.cfg.uses_target
        # Poses stay in the parameter dtype (fp32 under autocast): bf16 would round 40 m to ~0.25 m.
        action, pose_tokens = self.traj_encoder(candidates.to(self.scene_pos.dtype))
        fut, pred_target = self._futures(enc, action, pose_tokens, expert_index, train_target)
        query = action + enc.ego[:, None] if self.cfg.scorer_ego == "add" else action
        log_prior = None
        if self.cfg.scorer_prior:  # an input, not a path for gradients: only imitation trains the proposal module
            with torch.no_grad():
                log_prior = self.proposal.log_prob(enc.context, enc.ego, candidates.to(self.scene_pos.dtype),
                                                   vocab_logits)
                log_prior = log_prior / math.log(max(self.proposal.vocab_size, 2))
        _, factor_logits, scores, imitation = self.scorer(query, enc.context, fut, log_prior)
        target = self.target_features(future_frame, enc.frames) if train_target else None
        return ModelOutput(scores=scores, factor_logits=factor_logits, action_queries=action,
                           scene_latent=enc.scene,
                           pred_future=None if fut is None else fut.expand(-1, candidates.shape[1], -1, -1),
                           pred_target=pred_target, target_future=target, imitation_logits=imitation)

    def forward(self, inp: ModelInput, candidates: torch.Tensor, candidate_valid: torch.Tensor | None = None, *,
                future_frame: torch.Tensor | None = None, expert_index: torch.Tensor | None = None,
                with_target: bool = True, with_proposals: bool = True) -> ModelOutput:
        """Encode + score; also returns the vocabulary logits when the model has a vocabulary."""
        enc = self.encode(inp)
        logits = label_logits = None
        if with_proposals and self.proposal is not None:
            logits, label_logits = self.proposal.forward_with_labels(enc.context, enc.ego)
        out = self.score(enc, candidates, candidate_valid, future_frame=future_frame, expert_index=expert_index,
                         with_target=with_target, vocab_logits=logits)
        out.proposal_logits, out.vocab_label_logits = logits, label_logits
        return out

    @torch.no_grad()
    def plan(self, inp: ModelInput, candidates: torch.Tensor | None = None,
             candidate_valid: torch.Tensor | None = None, k: int | None = None) -> PlanOutput:
        """Inference: (proposals ->) per-candidate futures and scores -> argmax s_hat over valid candidates."""
        enc = self.encode(inp)
        prop_idx = prior = vocab_logits = None
        if candidates is None:
            prop = self.propose(enc, k)
            vocab_logits = prop.logits
            candidates, prop_idx = prop.candidates, prop.indices
            prior = torch.gather(torch.log_softmax(prop.logits.float(), -1), 1, prop_idx)
        if candidate_valid is not None and not bool(candidate_valid.any(dim=1).all()):
            raise ValueError("plan: every scene needs at least one valid candidate")
        out = self.score(enc, candidates, candidate_valid, with_target=False, vocab_logits=vocab_logits)
        scores = selection_scores(out.scores, prior, self.cfg.plan_prior_weight, candidate_valid)
        trajectory, best = _best(candidates, scores)
        return PlanOutput(trajectory=trajectory, index=best, candidates=candidates, scores=scores,
                          factors=out.factor_probs, proposal_indices=prop_idx, utility=out.scores, log_prior=prior,
                          candidate_valid=candidate_valid)

    # ------------------------------------------------------------------ training utilities
    @torch.no_grad()
    def after_optimizer_step(self, step: int) -> float | None:
        """EMA update of the target encoder (target = "ema") over the online encoder's trainable weights.

        ``step`` is the number of optimiser steps taken so far (the momentum schedule's clock). Returns the momentum
        used, or None when there is nothing to update.
        """
        if self.cfg.target != "ema" or self.target_encoder is None:
            return None
        t_params, o_params = ema_pairs(self.encoder, self.target_encoder)
        if not t_params:
            return None
        m = ema_momentum(step, self.cfg.ema_momentum, self.cfg.ema_momentum_end, self.cfg.ema_ramp_steps)
        ema_update_(t_params, o_params, m)
        return m

    @torch.no_grad()
    def sync_target(self) -> None:
        """Copy the online encoder's weights into the target copy (after loading pretrained weights late)."""
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(self.encoder.state_dict())

    def load_pretrained_encoder(self, path: str | Path, key: str | None = None) -> str:
        """Load an official V-JEPA checkpoint (of ``cfg.encoder_version``) into the online encoder's base weights,
        then sync the target."""
        chosen = load_vjepa_checkpoint(self.encoder, path, key)
        self.sync_target()
        return chosen

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """Everything but the training-only target encoder."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(TARGET_PREFIX)}

    def load_inference_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        result = self.load_state_dict(state, strict=False)
        missing = [k for k in result.missing_keys if not k.startswith(TARGET_PREFIX)]
        if missing or result.unexpected_keys:
            raise ValueError(f"inference state does not match: missing {missing}, unexpected "
                             f"{result.unexpected_keys}")

    def parameter_counts(self) -> dict[str, int]:
        """Parameter counts by top-level module, plus ``trainable`` and ``total`` (target encoder excluded)."""
        counts: dict[str, int] = {}
        for name, p in self.named_parameters():
            top = name.split(".", 1)[0]
            counts[top] = counts.get(top, 0) + p.numel()
        counts["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        counts["total"] = sum(v for k, v in counts.items() if k not in ("trainable", TARGET_PREFIX[:-1]))
        return counts
