"""DA-WAM training objective (paper §3.5): L = λ_pred L_pred + λ_factor L_factor + λ_score L_score + λ_rank L_rank
(+ λ_proposal L_proposal for the proposal module, + λ_imitation L_imitation for the scorer's optional imitation head).

* Expert matching: i_exp = argmin_i d(τ_i, τ_exp) over valid *generated* candidates (hard negatives never match);
  d = ADE (paper) or mean L1 over (x, y, yaw) (authors' code).
* L_pred: token-wise regression between the expert-matched prediction and the layer-normed target, only for that
  candidate (the model decodes only i_exp into target space).
* L_factor: over all valid candidates incl. hard negatives; BCE-with-logits for binary factors, MSE on the sigmoid for
  continuous ones (EP); NC's 0.5 (static-object collision) is a soft BCE target 0.5 by default ("soft") or mapped to
  0 as the NAVSIM planners do ("zero").
* L_score: utility regression to PDMS (soft-target BCE on the logit by default, or MSE on the sigmoid).
* L_imitation (only when the scorer has an imitation head, ``model.scorer_imitation``): BCE of the imitation logit
  against exp(-ADE(τ_i, τ_exp) / T) over the same candidates as L_factor (hard negatives included: they are close to
  the expert by construction, and their low utility then has to come from the factors).
* L_vocab_factor (only when the proposal module has label heads, ``model.proposal_factors``): L_factor's loss over
  every vocabulary entry's predicted label columns, the factors and PDMS (continuous, MSE), against the vocabulary's
  labels.
* L_rank: pairwise logistic loss softplus(-(ŝ_i - ŝ_j)) over ordered pairs with s_i - s_j > rank_min_gap, pairs with
  a hard negative weighted ``hard_negative_pair_weight``; or the authors' safe-vs-unsafe top-k hinge.

All terms are means (over candidates, pairs or matched scenes) so λ weights do not depend on N or batch size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from dawam.batch import TrainTargets
from dawam_core.config import field_help


@dataclass(frozen=True, kw_only=True)
class LossConfig:
    """Loss terms, weights and the authors'-code alternatives (docs/model.md)."""

    hard_negatives: bool = field_help("use hard negatives (is_negative rows); off drops them from every term "
                                      "(the data loader may then skip loading them)", default=True)
    expert_match: Literal["ade", "l1_xyyaw"] = field_help(
        "expert matching distance: ADE over xy (paper) or mean L1 over x, y, yaw (authors)", default="ade")
    pred_loss: Literal["l1", "smooth_l1", "mse"] = field_help("L_pred token regression", default="l1")
    factor_supervision: bool = field_help("supervise the factor heads (paper); off = only the utility (authors)",
                                          default=True)
    factor_weights: tuple[float, ...] = field_help("per-factor λ_k in factor order; empty = all 1", default=())
    nc_half: Literal["soft", "zero"] = field_help(
        "binary factor value 0.5 (NC static collision): soft BCE target 0.5, or mapped to 0", default="soft")
    score_loss: Literal["bce", "mse"] = field_help("L_score: soft-target BCE on the logit or MSE on the sigmoid",
                                                   default="bce")
    rank_loss: Literal["pairwise_logistic", "topk_hinge"] = field_help(
        "all-pairs logistic (paper) or safe-vs-unsafe top-k hinge (authors' stage 2)", default="pairwise_logistic")
    rank_min_gap: float = field_help("pairs need |s_i - s_j| > this PDMS gap (s_i != s_j)", default=1e-6)
    hard_negative_pair_weight: float = field_help("weight of ranking pairs that involve a hard negative",
                                                  default=2.0)
    hinge_top_k: int = field_help("topk_hinge: predicted top-k searched for the best safe/unsafe", default=8)
    hinge_margin: float = field_help("topk_hinge: margin on sigmoid scores", default=0.05)
    unsafe_threshold: float = field_help("a candidate is unsafe when any of NC, DAC, TTC < this", default=0.95)
    unsafe_score_weight: float = field_help("L_score weight of unsafe candidates (authors' stage 2: 4)",
                                            default=1.0)
    target_smoothing: float = field_help(
        "label smoothing of the factor and utility targets: t -> (1 - e) t + e / 2 (after the nc_half mapping; "
        "ranking pairs and the unsafe mask use the raw labels); 0 = off", default=0.0)
    proposal_temperature_m: float = field_help("proposal imitation target softmax(-ADE / T), metres", default=0.5)
    imitation_temperature_m: float = field_help(
        "scorer imitation head target exp(-ADE / T), metres (model.scorer_imitation)", default=1.0)
    lambda_pred: float = field_help("λ_pred (paper unspecified; authors' code 0.1)", default=0.1)
    lambda_factor: float = field_help("λ_factor", default=1.0)
    lambda_score: float = field_help("λ_score", default=1.0)
    lambda_rank: float = field_help("λ_rank", default=1.0)
    lambda_proposal: float = field_help("λ_proposal (proposal module imitation)", default=1.0)
    lambda_imitation: float = field_help("λ_imitation (the scorer's imitation head, when the model has one)",
                                         default=1.0)
    lambda_vocab_factor: float = field_help(
        "λ_vocab_factor (the proposal module's per-entry label heads, when the model has them)", default=1.0)

    def __post_init__(self) -> None:
        for name in ("lambda_pred", "lambda_factor", "lambda_score", "lambda_rank", "lambda_proposal",
                     "lambda_imitation", "lambda_vocab_factor", "hard_negative_pair_weight",
                     "unsafe_score_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.proposal_temperature_m <= 0 or self.imitation_temperature_m <= 0:
            raise ValueError("proposal_temperature_m and imitation_temperature_m must be > 0")
        if self.hinge_top_k < 2:
            raise ValueError("hinge_top_k must be >= 2")
        if not 0.0 <= self.target_smoothing < 1.0:
            raise ValueError("target_smoothing must be in [0, 1)")


# ---------------------------------------------------------------------------------------------- matching
def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


def trajectory_distance(candidates: torch.Tensor, expert: torch.Tensor, metric: str = "ade") -> torch.Tensor:
    """candidates (B, N, T, 3), expert (B, T, 3) -> (B, N): ADE in metres, or mean |dx|,|dy|,|dyaw| (wrapped)."""
    diff = candidates - expert[:, None]
    if metric == "ade":
        return diff[..., :2].norm(dim=-1).mean(-1)
    if metric == "l1_xyyaw":
        return torch.cat([diff[..., :2].abs(), wrap_angle(diff[..., 2:3]).abs()], dim=-1).mean(dim=(-1, -2))
    raise ValueError(f"unknown expert-matching metric {metric!r}")


def match_expert(candidates: torch.Tensor, expert: torch.Tensor, candidate_valid: torch.Tensor,
                 is_negative: torch.Tensor, metric: str = "ade") -> torch.Tensor:
    """i_exp (B,) long: nearest valid generated candidate to the expert; -1 where there is none."""
    dist = trajectory_distance(candidates, expert, metric)
    eligible = candidate_valid & ~is_negative
    idx = dist.masked_fill(~eligible, float("inf")).argmin(dim=1)
    return torch.where(eligible.any(dim=1), idx, torch.full_like(idx, -1))


# ---------------------------------------------------------------------------------------------- terms
def prediction_loss(pred: torch.Tensor, target: torch.Tensor, has_match: torch.Tensor, kind: str = "l1"
                    ) -> torch.Tensor:
    """pred, target (B, M, D); has_match (B,) bool -> mean token-wise loss over matched scenes (0 if none)."""
    if kind == "l1":
        per = (pred - target).abs()
    elif kind == "smooth_l1":
        per = F.smooth_l1_loss(pred, target, reduction="none")
    elif kind == "mse":
        per = (pred - target).square()
    else:
        raise ValueError(f"unknown pred_loss {kind!r}")
    per_scene = per.flatten(1).mean(1)
    w = has_match.to(per_scene.dtype)
    return (per_scene * w).sum() / w.sum().clamp(min=1.0)


def factor_loss(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, continuous: torch.Tensor,
                weights: torch.Tensor, nc_half: str = "soft", smoothing: float = 0.0
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """logits, targets (B, N, F); mask (B, N); continuous (F,) bool; weights (F,); ``smoothing`` e maps every
    target t to (1 - e) t + e / 2 after the nc_half mapping.

    Returns (weighted sum over factors of the per-factor mean over masked candidates, per-factor means (F,)).
    """
    t = targets.to(logits.dtype)
    if nc_half == "zero":
        t = torch.where(~continuous & (t > 0) & (t < 1), torch.zeros_like(t), t)
    elif nc_half != "soft":
        raise ValueError(f"unknown nc_half {nc_half!r}")
    if smoothing > 0:
        t = (1.0 - smoothing) * t + 0.5 * smoothing
    bce = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    mse = (torch.sigmoid(logits) - t).square()
    per = torch.where(continuous, mse, bce)
    m = mask.to(per.dtype)[..., None]
    per_factor = (per * m).sum(dim=(0, 1)) / m.sum().clamp(min=1.0)
    return (per_factor * weights).sum(), per_factor


def score_loss(scores: torch.Tensor, utility: torch.Tensor, mask: torch.Tensor, kind: str = "bce",
               weights: torch.Tensor | None = None, smoothing: float = 0.0) -> torch.Tensor:
    """scores (B, N) logits, utility (B, N) targets in [0, 1] -> weighted mean over masked candidates
    (``smoothing`` e: targets (1 - e) u + e / 2)."""
    u = utility.to(scores.dtype)
    if smoothing > 0:
        u = (1.0 - smoothing) * u + 0.5 * smoothing
    if kind == "bce":
        per = F.binary_cross_entropy_with_logits(scores, u, reduction="none")
    elif kind == "mse":
        per = (torch.sigmoid(scores) - u).square()
    else:
        raise ValueError(f"unknown score_loss {kind!r}")
    w = mask.to(per.dtype) if weights is None else mask.to(per.dtype) * weights
    return (per * w).sum() / w.sum().clamp(min=1e-6)


def pairwise_rank_loss(scores: torch.Tensor, utility: torch.Tensor, mask: torch.Tensor, is_negative: torch.Tensor,
                       hard_negative_weight: float = 1.0, min_gap: float = 1e-6) -> torch.Tensor:
    """Pairwise logistic loss over ordered pairs (i, j) with s_i - s_j > min_gap, both masked in.

    softplus(-(ŝ_i - ŝ_j)) = -log σ(ŝ_i - ŝ_j) (each unordered pair counted once, as in the paper's sum);
    pairs involving a hard negative get ``hard_negative_weight``; weighted mean over pairs (0 if none).
    """
    gap = utility[:, :, None] - utility[:, None, :]
    pair = (gap > min_gap) & mask[:, :, None] & mask[:, None, :]
    w = torch.where(is_negative[:, :, None] | is_negative[:, None, :],
                    torch.full_like(gap, hard_negative_weight), torch.ones_like(gap)) * pair.to(gap.dtype)
    diff = scores[:, :, None] - scores[:, None, :]
    return (F.softplus(-diff) * w.to(diff.dtype)).sum() / w.sum().clamp(min=1e-6)


def topk_hinge_rank_loss(scores: torch.Tensor, unsafe: torch.Tensor, mask: torch.Tensor, k: int = 8,
                         margin: float = 0.05) -> torch.Tensor:
    """Authors' stage-2 hinge: within the predicted top-k (valid) candidates, relu(margin - (σ(best safe) -
    σ(best unsafe))); mean over scenes having both a safe and an unsafe candidate in the top-k (0 if none)."""
    neg_inf = torch.finfo(scores.dtype).min
    masked = scores.masked_fill(~mask, neg_inf)
    k = min(k, scores.shape[1])
    top_s, top_i = masked.topk(k, dim=1)
    top_valid = mask.gather(1, top_i)
    top_unsafe = unsafe.gather(1, top_i)
    safe_sel, unsafe_sel = top_valid & ~top_unsafe, top_valid & top_unsafe
    p = torch.sigmoid(top_s)
    best_safe = p.masked_fill(~safe_sel, -1.0).max(dim=1).values
    best_unsafe = p.masked_fill(~unsafe_sel, -1.0).max(dim=1).values
    both = safe_sel.any(1) & unsafe_sel.any(1)
    per = F.relu(margin - (best_safe - best_unsafe)) * both.to(p.dtype)
    return per.sum() / both.sum().clamp(min=1)


# The weighted terms of the total, in the order they are summed, checked and reported (each has its ``lambda_<term>``
# in LossConfig; "imitation" and "vocab_factor" only when the model has the scorer's imitation head or the proposal
# module's label heads).
LOSS_TERMS: tuple[str, ...] = ("pred", "factor", "score", "rank", "proposal", "imitation", "vocab_factor")


def imitation_loss(logits: torch.Tensor, candidates: torch.Tensor, expert: torch.Tensor, mask: torch.Tensor,
                   temperature_m: float = 1.0) -> torch.Tensor:
    """logits (B, N), candidates (B, N, T, 3), expert (B, T, 3), mask (B, N) -> mean over masked candidates of
    BCE(logit, exp(-ADE / temperature_m)) (0 if none)."""
    target = torch.exp(-trajectory_distance(candidates.float(), expert.float(), "ade") / temperature_m)
    per = F.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
    m = mask.to(per.dtype)
    return (per * m).sum() / m.sum().clamp(min=1.0)


def proposal_loss(logits: torch.Tensor, vocabulary: torch.Tensor, expert: torch.Tensor, temperature_m: float = 0.5
                  ) -> torch.Tensor:
    """Hydra-style imitation: cross-entropy between logits (B, V) and softmax(-ADE(vocab, expert) / T)."""
    if vocabulary.shape[1:] != expert.shape[1:]:
        raise ValueError(f"vocabulary poses {tuple(vocabulary.shape[1:])} and expert {tuple(expert.shape[1:])} "
                         "differ (resample the vocabulary to the model's poses)")
    ade = (vocabulary[None, :, :, :2] - expert[:, None, :, :2]).norm(dim=-1).mean(-1)  # (B, V)
    target = torch.softmax(-ade / temperature_m, dim=-1)
    return -(target * torch.log_softmax(logits.float(), dim=-1)).sum(-1).mean()


# ---------------------------------------------------------------------------------------------- total
def unsafe_mask(labels: torch.Tensor, factors: tuple[str, ...], threshold: float) -> torch.Tensor:
    """(B, N) bool: any of NC, DAC, TTC present in ``factors`` below ``threshold`` (else PDMS below it)."""
    cols = [factors.index(f) for f in ("NC", "DAC", "TTC") if f in factors]
    if not cols:
        return labels[..., len(factors)] < threshold
    return (labels[..., cols] < threshold).any(-1)


def compute_losses(out: object, targets: TrainTargets, cfg: LossConfig, factors: tuple[str, ...],
                   continuous_factors: tuple[str, ...] = ("EP",), expert_index: torch.Tensor | None = None,
                   vocabulary: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """All loss terms from a ``ModelOutput``; returns {"total", "pred", "factor", "score", "rank", "proposal",
    ("imitation" when the model has the scorer's imitation head, "vocab_factor" when the proposal module has label
    heads and the targets carry the vocabulary's labels),
    "factor_<name>"..., "matched_frac"} (diagnostics are detached)."""
    targets.validate(len(factors))
    scores, factor_logits = out.scores, out.factor_logits  # type: ignore[attr-defined]
    dev, f = scores.device, len(factors)
    is_neg = targets.is_negative
    mask = targets.candidate_valid & (~is_neg if not cfg.hard_negatives else torch.ones_like(is_neg))
    is_neg = is_neg & mask
    labels = targets.labels.to(scores.dtype)
    utility = labels[..., f]
    if expert_index is None:
        expert_index = match_expert(targets.candidates, targets.expert, targets.candidate_valid,
                                    targets.is_negative, cfg.expert_match)
    zero = scores.new_zeros(())
    terms: dict[str, torch.Tensor] = {}

    pred_t, tgt = out.pred_target, out.target_future  # type: ignore[attr-defined]
    if pred_t is not None and tgt is not None:
        terms["pred"] = prediction_loss(pred_t.float(), tgt.float(), expert_index >= 0, cfg.pred_loss)
    else:
        terms["pred"] = zero

    cont = torch.tensor([n in continuous_factors for n in factors], device=dev)
    weights = (torch.tensor(cfg.factor_weights, device=dev, dtype=scores.dtype) if cfg.factor_weights
               else torch.ones(f, device=dev, dtype=scores.dtype))
    if weights.shape[0] != f:
        raise ValueError(f"factor_weights has {weights.shape[0]} entries for {f} factors {factors}")
    l_factor, per_factor = factor_loss(factor_logits.float(), labels[..., :f].float(), mask, cont, weights.float(),
                                       cfg.nc_half, cfg.target_smoothing)
    terms["factor"] = l_factor if cfg.factor_supervision else zero

    unsafe = unsafe_mask(labels, factors, cfg.unsafe_threshold)
    w_score = torch.where(unsafe, torch.full_like(utility, cfg.unsafe_score_weight), torch.ones_like(utility))
    terms["score"] = score_loss(scores.float(), utility.float(), mask, cfg.score_loss, w_score.float(),
                                cfg.target_smoothing)
    if cfg.rank_loss == "pairwise_logistic":
        terms["rank"] = pairwise_rank_loss(scores.float(), utility.float(), mask, is_neg,
                                           cfg.hard_negative_pair_weight, cfg.rank_min_gap)
    else:
        terms["rank"] = topk_hinge_rank_loss(scores.float(), unsafe, mask, cfg.hinge_top_k, cfg.hinge_margin)

    prop_logits = getattr(out, "proposal_logits", None)
    if prop_logits is not None and vocabulary is not None and cfg.lambda_proposal > 0:
        terms["proposal"] = proposal_loss(prop_logits, vocabulary.to(prop_logits.device), targets.expert.float(),
                                          cfg.proposal_temperature_m)
    else:
        terms["proposal"] = zero

    imi_logits = getattr(out, "imitation_logits", None)
    if imi_logits is not None:  # only models with the head report the term
        terms["imitation"] = imitation_loss(imi_logits, targets.candidates, targets.expert, mask,
                                            cfg.imitation_temperature_m)

    vocab_logits = getattr(out, "vocab_label_logits", None)
    if vocab_logits is not None and targets.vocab_labels is not None:  # only models with the heads report the term
        vl = targets.vocab_labels.float()
        every_entry = torch.ones(vl.shape[:2], dtype=torch.bool, device=dev)
        continuous_cols = torch.cat([cont, cont.new_ones(1)])  # the factors', then PDMS (continuous)
        terms["vocab_factor"], _ = factor_loss(vocab_logits.float(), vl, every_entry, continuous_cols,
                                               torch.ones(f + 1, device=dev), cfg.nc_half, cfg.target_smoothing)

    terms["total"] = sum(getattr(cfg, f"lambda_{k}") * terms[k] for k in LOSS_TERMS if k in terms)
    for i, name in enumerate(factors):
        terms[f"factor_{name}"] = per_factor[i].detach()
    terms["matched_frac"] = (expert_index >= 0).float().mean().detach()
    return terms

