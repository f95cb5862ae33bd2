"""DA-WAM losses: expert matching, factor/score/rank/pred/proposal terms and their masks."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from dawam.batch import LabelCol, TrainTargets
from dawam.losses import (
    LossConfig,
    compute_losses,
    factor_loss,
    imitation_loss,
    match_expert,
    pairwise_rank_loss,
    prediction_loss,
    proposal_loss,
    score_loss,
    topk_hinge_rank_loss,
    trajectory_distance,
    unsafe_mask,
)
from dawam.model.config import DEFAULT_FACTORS


@dataclasses.dataclass
class FakeOut:
    scores: torch.Tensor
    factor_logits: torch.Tensor
    pred_target: torch.Tensor | None = None
    target_future: torch.Tensor | None = None
    proposal_logits: torch.Tensor | None = None
    imitation_logits: torch.Tensor | None = None


def straight(speed_mps: float, lateral_m: float = 0.0) -> torch.Tensor:
    t = torch.arange(1, 9) * 0.5
    return torch.stack([speed_mps * t, torch.full_like(t, lateral_m), torch.zeros_like(t)], dim=-1)


def test_trajectory_distance_metrics():
    expert = straight(10.0)[None]
    cand = torch.stack([straight(10.0, 1.0), straight(10.0)], 0)[None]
    cand[0, 1, :, 2] = 0.2
    ade = trajectory_distance(cand, expert, "ade")
    assert torch.allclose(ade, torch.tensor([[1.0, 0.0]]))
    l1 = trajectory_distance(cand, expert, "l1_xyyaw")
    assert torch.allclose(l1, torch.tensor([[1.0 / 3, 0.2 / 3]]), atol=1e-6)
    # Yaw differences wrap: 2*pi - 0.1 vs 0 is 0.1 apart.
    c2 = straight(10.0)[None, None].clone()
    c2[..., 2] = 2 * math.pi - 0.1
    assert torch.allclose(trajectory_distance(c2, expert, "l1_xyyaw"), torch.tensor([[0.1 / 3]]), atol=1e-5)
    with pytest.raises(ValueError):
        trajectory_distance(cand, expert, "fde")


def test_match_expert_excludes_negatives_and_invalid():
    expert = straight(10.0)[None]
    cand = torch.stack([straight(10.0), straight(10.0, 0.5), straight(10.0, 2.0), straight(5.0)])[None]
    valid = torch.tensor([[True, False, True, True]])
    neg = torch.tensor([[True, False, False, False]])
    assert match_expert(cand, expert, valid, neg).tolist() == [2]  # 0 is a negative, 1 is padding
    assert match_expert(cand, expert, valid, torch.zeros_like(neg)).tolist() == [0]
    assert match_expert(cand, expert, valid & neg, neg).tolist() == [-1]


def test_factor_loss_nc_half_continuous_and_mask():
    f = 5
    logits = torch.zeros(1, 2, f)
    targets = torch.tensor([[[0.5, 1.0, 0.3, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0]]])
    cont = torch.tensor([False, False, True, False, False])
    w = torch.ones(f)
    mask = torch.tensor([[True, False]])
    total, per = factor_loss(logits, targets, mask, cont, w, "soft")
    ln2 = math.log(2.0)
    assert torch.allclose(per, torch.tensor([ln2, ln2, (0.5 - 0.3) ** 2, ln2, ln2]), atol=1e-6)
    assert torch.allclose(total, per.sum())
    # Soft target 0.5 is minimised at logit 0; the "zero" mapping wants a negative logit.
    _, per_zero = factor_loss(torch.full((1, 2, f), -3.0), targets, mask, cont, w, "zero")
    _, per_soft = factor_loss(torch.full((1, 2, f), -3.0), targets, mask, cont, w, "soft")
    assert per_zero[0] < per_soft[0]
    assert torch.allclose(per_zero[2], per_soft[2])  # continuous EP untouched by the NC mapping
    total_w, _ = factor_loss(logits, targets, mask, cont, torch.tensor([3.0, 0, 0, 0, 0]), "soft")
    assert torch.allclose(total_w, torch.tensor(3 * ln2))
    # Masked-out candidate does not matter.
    t2 = targets.clone()
    t2[0, 1] = 0.0
    assert torch.allclose(factor_loss(logits, t2, mask, cont, w)[0], total)


def test_score_loss_kinds():
    s = torch.tensor([[0.0, 2.0]])
    u = torch.tensor([[0.5, 1.0]])
    m = torch.tensor([[True, True]])
    bce = score_loss(s, u, m, "bce")
    assert torch.allclose(bce, (F.binary_cross_entropy_with_logits(s, u, reduction="none")).mean())
    mse = score_loss(s, u, m, "mse")
    assert torch.allclose(mse, ((torch.sigmoid(s) - u) ** 2).mean())
    w = torch.tensor([[1.0, 3.0]])
    per = F.binary_cross_entropy_with_logits(s, u, reduction="none")[0]
    assert torch.allclose(score_loss(s, u, m, "bce", w), (per[0] + 3 * per[1]) / 4)


def test_pairwise_rank_loss_values_and_weights():
    scores = torch.tensor([[1.0, 0.0, 0.5]])
    util = torch.tensor([[0.9, 0.2, 0.2]])  # pairs (0,1), (0,2); 1 vs 2 is a tie -> no pair
    mask = torch.ones(1, 3, dtype=torch.bool)
    neg = torch.tensor([[False, False, True]])
    l_plain = pairwise_rank_loss(scores, util, mask, torch.zeros_like(neg), 1.0)
    expected = (F.softplus(torch.tensor(-1.0)) + F.softplus(torch.tensor(-0.5))) / 2
    assert torch.allclose(l_plain, expected)
    l_hn = pairwise_rank_loss(scores, util, mask, neg, 3.0)
    expected_hn = (F.softplus(torch.tensor(-1.0)) + 3 * F.softplus(torch.tensor(-0.5))) / 4
    assert torch.allclose(l_hn, expected_hn)
    # Correct order with a large margin -> ~0; reversed order -> large.
    assert pairwise_rank_loss(torch.tensor([[10.0, -10.0, -10.0]]), util, mask, neg) < 1e-6
    assert pairwise_rank_loss(torch.tensor([[-10.0, 10.0, 10.0]]), util, mask, neg) > 10
    # All ties -> no pairs -> 0; invalid slots excluded.
    assert float(pairwise_rank_loss(scores, torch.full((1, 3), 0.5), mask, neg)) == 0.0
    m2 = torch.tensor([[True, True, False]])
    assert torch.allclose(pairwise_rank_loss(scores, util, m2, neg, 3.0), F.softplus(torch.tensor(-1.0)))


def test_topk_hinge_rank_loss():
    scores = torch.tensor([[2.0, 1.0, 0.0, -1.0]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    unsafe = torch.tensor([[True, False, False, True]])
    p = torch.sigmoid(scores[0])
    loss = topk_hinge_rank_loss(scores, unsafe, mask, k=3, margin=0.05)
    assert torch.allclose(loss, F.relu(0.05 - (p[1] - p[0])))
    # Safe candidate on top by more than the margin -> 0.
    assert float(topk_hinge_rank_loss(torch.tensor([[-2.0, 3.0, 0.0, -1.0]]), unsafe, mask, k=4)) == 0.0
    # No unsafe candidate in the top-k -> 0.
    assert float(topk_hinge_rank_loss(scores, torch.zeros_like(unsafe), mask, k=3)) == 0.0


def test_prediction_loss_kinds_and_unmatched_mask():
    pred = torch.zeros(2, 3, 4)
    tgt = torch.ones(2, 3, 4)
    tgt[1] = 5.0
    assert torch.allclose(prediction_loss(pred, tgt, torch.tensor([True, False]), "l1"), torch.tensor(1.0))
    assert torch.allclose(prediction_loss(pred, tgt, torch.tensor([True, True]), "mse"), torch.tensor(13.0))
    assert torch.allclose(prediction_loss(pred, tgt, torch.tensor([True, False]), "smooth_l1"), torch.tensor(0.5))
    assert float(prediction_loss(pred, tgt, torch.tensor([False, False]))) == 0.0


def test_proposal_loss_prefers_entry_nearest_expert():
    vocab = torch.stack([straight(10.0), straight(10.0, 3.0), straight(4.0)])
    expert = straight(10.0, 0.1)[None]
    good = proposal_loss(torch.tensor([[5.0, 0.0, 0.0]]), vocab, expert, 0.5)
    bad = proposal_loss(torch.tensor([[0.0, 5.0, 0.0]]), vocab, expert, 0.5)
    assert good < bad
    ade = (vocab[:, :, :2] - expert[:, :, :2]).norm(dim=-1).mean(-1)
    target = torch.softmax(-ade / 0.5, dim=0)
    at_optimum = proposal_loss(target.log()[None], vocab, expert, 0.5)
    entropy = -(target * target.log()).sum()
    assert torch.allclose(at_optimum, entropy, atol=1e-5)
    with pytest.raises(ValueError, match="resample"):
        proposal_loss(torch.zeros(1, 3), torch.zeros(3, 40, 3), expert)


def make_targets(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    cand = torch.stack([straight(10.0, float(i)) for i in range(n)])[None]
    labels = torch.rand(1, n, 6, generator=g).round()
    labels[..., LabelCol.EP] = torch.rand(1, n, generator=g)
    labels[..., LabelCol.PDMS] = torch.linspace(1.0, 0.1, n)
    neg = torch.zeros(1, n, dtype=torch.bool)
    neg[0, -1] = True
    return TrainTargets(torch.rand(1, 3, 8, 8), cand, torch.ones(1, n, dtype=torch.bool), neg, labels,
                        straight(10.0)[None])


def test_compute_losses_total_and_hard_negative_switch():
    tt = make_targets()
    g = torch.Generator().manual_seed(1)
    out = FakeOut(torch.randn(1, 4, generator=g), torch.randn(1, 4, 5, generator=g),
                  torch.randn(1, 6, 8, generator=g), torch.randn(1, 6, 8, generator=g))
    cfg = LossConfig(lambda_pred=0.5, lambda_rank=2.0)
    terms = compute_losses(out, tt, cfg, DEFAULT_FACTORS)
    total = 0.5 * terms["pred"] + terms["factor"] + terms["score"] + 2.0 * terms["rank"] + terms["proposal"]
    assert torch.allclose(terms["total"], total)
    assert float(terms["pred"]) > 0 and float(terms["proposal"]) == 0.0
    assert {"factor_NC", "factor_EP", "matched_frac"} <= set(terms)

    # Hard negatives on: their labels matter; off: they are ignored everywhere.
    tt2 = dataclasses.replace(tt, labels=tt.labels.clone())
    tt2.labels[0, -1] = 1.0 - tt2.labels[0, -1]
    on = LossConfig()
    off = LossConfig(hard_negatives=False)
    assert not torch.allclose(compute_losses(out, tt, on, DEFAULT_FACTORS)["total"],
                              compute_losses(out, tt2, on, DEFAULT_FACTORS)["total"])
    assert torch.allclose(compute_losses(out, tt, off, DEFAULT_FACTORS)["total"],
                          compute_losses(out, tt2, off, DEFAULT_FACTORS)["total"])
    # Factor supervision off (authors' recipe) removes the factor term from the total.
    nof = compute_losses(out, tt, LossConfig(factor_supervision=False), DEFAULT_FACTORS)
    assert float(nof["factor"]) == 0.0
    with pytest.raises(ValueError, match="factor_weights"):
        compute_losses(out, tt, LossConfig(factor_weights=(1.0, 2.0)), DEFAULT_FACTORS)


def test_imitation_loss_targets_closeness_to_the_expert_and_joins_the_total():
    tt = make_targets()  # candidate i is the expert shifted laterally by i metres; the last one a hard negative
    logits = torch.tensor([[2.0, 0.0, -1.0, 0.5]])
    target = torch.exp(-torch.arange(4.0) / 2.0)[None]  # ADE = i m, T = 2 m; the expert itself -> 1
    want = F.binary_cross_entropy_with_logits(logits, target)
    assert torch.allclose(imitation_loss(logits, tt.candidates, tt.expert, tt.candidate_valid, 2.0), want)
    mask = torch.tensor([[True, True, False, False]])
    want2 = F.binary_cross_entropy_with_logits(logits[:, :2], target[:, :2])
    assert torch.allclose(imitation_loss(logits, tt.candidates, tt.expert, mask, 2.0), want2)

    out = FakeOut(torch.zeros(1, 4), torch.zeros(1, 4, 5))
    assert "imitation" not in compute_losses(out, tt, LossConfig(), DEFAULT_FACTORS)  # no head, no term
    with_head = dataclasses.replace(out, imitation_logits=logits)
    cfg = LossConfig(imitation_temperature_m=2.0, lambda_imitation=3.0)
    terms = compute_losses(with_head, tt, cfg, DEFAULT_FACTORS)
    base = compute_losses(out, tt, cfg, DEFAULT_FACTORS)
    assert torch.allclose(terms["imitation"], want)  # hard negatives are supervised too
    assert torch.allclose(terms["total"], base["total"] + 3.0 * want)
    # hard negatives off: they leave this term like every other
    off = compute_losses(with_head, tt, dataclasses.replace(cfg, hard_negatives=False), DEFAULT_FACTORS)
    assert torch.allclose(off["imitation"], F.binary_cross_entropy_with_logits(logits[:, :3], target[:, :3]))


def test_unsafe_mask_and_topk_hinge_config():
    labels = torch.tensor([[[1.0, 1.0, 0.5, 1.0, 1.0, 0.9], [0.5, 1.0, 1.0, 1.0, 1.0, 0.5],
                            [1.0, 1.0, 1.0, 0.0, 1.0, 0.4]]])
    assert unsafe_mask(labels, DEFAULT_FACTORS, 0.95).tolist() == [[False, True, True]]
    tt = dataclasses.replace(make_targets(3), labels=labels)
    out = FakeOut(torch.tensor([[0.0, 3.0, -1.0]]), torch.zeros(1, 3, 5))
    terms = compute_losses(out, tt, LossConfig(rank_loss="topk_hinge", hinge_top_k=3), DEFAULT_FACTORS)
    p = torch.sigmoid(torch.tensor([0.0, 3.0]))
    assert torch.allclose(terms["rank"], F.relu(0.05 - (p[0] - p[1])))


def test_loss_config_validation():
    with pytest.raises(ValueError):
        LossConfig(lambda_rank=-1.0)
    with pytest.raises(ValueError):
        LossConfig(proposal_temperature_m=0.0)


def test_target_smoothing_maps_targets_after_nc_half():
    s = torch.tensor([[0.3, -1.0]])
    u = torch.tensor([[0.0, 1.0]])
    m = torch.tensor([[True, True]])
    e = 0.1
    want = F.binary_cross_entropy_with_logits(s, torch.tensor([[0.05, 0.95]]), reduction="none").mean()
    assert torch.allclose(score_loss(s, u, m, "bce", smoothing=e), want)
    assert torch.allclose(score_loss(s, u, m, "bce", smoothing=0.0), score_loss(s, u, m, "bce"))
    # NC 0.5 mapped to 0 ("zero") first, then smoothed to 0.05 (not to 0.5 * 0.9 + 0.05)
    logits = torch.zeros(1, 1, 2)
    targets = torch.tensor([[[0.5, 1.0]]])
    cont = torch.tensor([False, False])
    _, per = factor_loss(logits, targets, torch.tensor([[True]]), cont, torch.ones(2), "zero", smoothing=e)
    ref = F.binary_cross_entropy_with_logits(logits, torch.tensor([[[0.05, 0.95]]]), reduction="none")[0, 0]
    assert torch.allclose(per, ref)
    with pytest.raises(ValueError):
        LossConfig(target_smoothing=1.0)
