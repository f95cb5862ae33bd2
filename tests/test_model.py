"""DA-WAM model: ViT/RoPE, checkpoint loading, LoRA, EMA, variants, gradient routing, no future leak."""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch

from dawam.batch import ModelInput, TrainTargets
from dawam.config import TrainConfig
from dawam.losses import LossConfig, compute_losses, match_expert
from dawam.model import DAWAM, CheckpointError, load_vjepa_checkpoint, tiny_model_config, vitl_model_config
from dawam.model.ema import ema_momentum, ema_pairs, ema_update_
from dawam.model.lora import LoRALinear, inject_lora, load_lora_state_dict, lora_state_dict, mark_only_lora_trainable
from dawam.model.vit import (
    VisionTransformer,
    apply_rope,
    axis_positions,
    grid_positions,
    hierarchical_layers,
    rope_chunk_dim,
    rope_cos_sin,
)
from dawam.trainer import TrainForward, forward_losses

POSE_SCALE = torch.tensor([10.0, 3.0, 0.2])


def training_step(model, inp, targets, loss_cfg):
    """The trainer's forward path (dawam.trainer) on given candidates: (ModelOutput, loss terms)."""
    return forward_losses(TrainForward(model, TrainConfig(loss=loss_cfg)), inp, targets=targets)


def make_batch(cfg, b=2, n=6, v=32, n_neg=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_hw
    vocab = torch.randn(v, 8, 3, generator=g) * POSE_SCALE
    inp = ModelInput(torch.rand(b, 2, 3, h, w, generator=g), torch.randn(b, 5, generator=g),
                     torch.randint(0, 4, (b,), generator=g))
    cand = torch.randn(b, n, 8, 3, generator=g) * POSE_SCALE
    neg = torch.zeros(b, n, dtype=torch.bool)
    if n_neg:
        neg[:, -n_neg:] = True
    labels = torch.rand(b, n, 6, generator=g).round()
    labels[..., 2] = torch.rand(b, n, generator=g)
    labels[..., 5] = torch.rand(b, n, generator=g)
    tt = TrainTargets(torch.rand(b, 3, h, w, generator=g), cand, torch.ones(b, n, dtype=torch.bool), neg, labels,
                      torch.randn(b, 8, 3, generator=g) * POSE_SCALE)
    return vocab, inp, tt


def tiny_vit(**kw):
    return VisionTransformer(embed_dim=48, depth=2, heads=2, rope_ref_grid=4, **kw)


# ------------------------------------------------------------------------------------------ RoPE / ViT
def test_rope_tables_and_relative_position_equivariance():
    assert rope_chunk_dim(64) == 20  # ViT-L: 3 x 20 rotated, 4 left as is
    t, h, w = grid_positions(1, 4, 8, ref_grid=None)
    cos, sin = rope_cos_sin(t, h, w, 64)
    assert cos.shape == sin.shape == (32, 64)
    assert torch.allclose(cos[:, 60:], torch.ones(32, 4)) and torch.allclose(sin[:, 60:], torch.zeros(32, 4))
    # Pair layout: each angle covers two adjacent channels.
    assert torch.allclose(cos[:, 0::2][:, :30], cos[:, 1::2][:, :30])

    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(64, generator=g), torch.randn(64, generator=g)

    def score(pq, pk):
        cq, sq = rope_cos_sin(*[torch.tensor([float(x)]) for x in pq], 64)
        ck, sk = rope_cos_sin(*[torch.tensor([float(x)]) for x in pk], 64)
        return (apply_rope(q[None], cq, sq) * apply_rope(k[None], ck, sk)).sum()

    base = score((0, 1, 2), (1, 3, 0))
    for shift in [(3, 0, 0), (0, 5, 0), (0, 0, 7), (2, 4, 6)]:
        shifted = score(tuple(a + s for a, s in zip((0, 1, 2), shift)), tuple(a + s for a, s in zip((1, 3, 0), shift)))
        assert torch.allclose(base, shifted, atol=1e-4)
    assert not torch.allclose(base, score((0, 1, 2), (1, 4, 0)), atol=1e-3)  # depends on the offset
    # Norm-preserving rotation.
    c, s = rope_cos_sin(torch.tensor([2.0]), torch.tensor([3.0]), torch.tensor([5.0]), 64)
    assert torch.allclose(apply_rope(q[None], c, s).norm(), q.norm(), atol=1e-5)


def test_rope_interpolation_rescales_grid():
    """2.1's interpolate_rope: i * (ref - 1) / (n - 1), so the first and last patch land on 0 and ref - 1."""
    _, h, w = grid_positions(1, 4, 8, ref_grid=16)
    assert torch.allclose(h.unique(), torch.tensor([0.0, 5.0, 10.0, 15.0]))
    assert torch.allclose(w.unique(), torch.arange(8.0) * 15 / 7)
    # The paper's 256x512 input (16x32 patches): rows native, columns at half steps of 15/31.
    _, h, w = grid_positions(1, 16, 32, ref_grid=16)
    assert torch.equal(h.unique(), torch.arange(16.0)) and torch.allclose(w.unique(), torch.arange(32.0) * 15 / 31)
    assert float(w.max()) == 15.0  # the old rule (i * ref / n) gave 15.5 here and 14.0 for n = 8
    assert torch.equal(axis_positions(1, 16), torch.zeros(1))  # n = 1: no division by zero
    assert torch.equal(axis_positions(5, None), torch.arange(5.0))  # no rescale (2.0, or rope_interpolate off)
    t, _, _ = grid_positions(3, 2, 2, ref_grid=16)
    assert torch.equal(t.unique(), torch.arange(3.0))  # temporal slots stay raw


def test_rope_v20_tiled_frequency_layout():
    """2.0 tiles the chunk/2 frequencies over each axis chunk; 2.1 gives frequency k to the channel pair k."""
    pos = [torch.tensor([3.0])] * 3
    c21, _ = rope_cos_sin(*pos, 64)
    c20, _ = rope_cos_sin(*pos, 64, tiled=True)
    half = c21[0, 0:20:2]  # the 10 per-axis angles of the t chunk, one per pair in 2.1
    assert torch.equal(c20[0, :20], torch.cat([half, half])) and torch.equal(c21[0, :20], half.repeat_interleave(2))
    assert torch.equal(c20[0, 60:], torch.ones(4))


def test_hierarchical_layers_follow_the_official_table():
    assert hierarchical_layers(12, 4) == (2, 5, 8, 11)
    assert hierarchical_layers(24, 4) == (5, 11, 17, 23)  # ViT-L
    assert hierarchical_layers(40, 4) == (9, 19, 29, 39)  # ViT-g
    assert hierarchical_layers(48, 4) == (11, 23, 37, 47)  # ViT-G: not evenly spaced
    assert hierarchical_layers(2, 2) == (0, 1) and hierarchical_layers(8, 4) == (1, 3, 5, 7)  # non-official depths


def test_vit_shapes_names_and_tokenizers():
    vit = tiny_vit()
    names = set(vit.state_dict())
    for key in ("patch_embed.proj.weight", "patch_embed_img.proj.weight", "img_mod_embed", "video_mod_embed",
                "blocks.1.attn.qkv.weight", "blocks.1.attn.proj.bias", "blocks.0.mlp.fc1.weight",
                "blocks.0.mlp.fc2.weight", "blocks.0.norm1.weight", "norms_block.1.weight"):
        assert key in names
    assert not any("pos_embed" in n for n in names)
    assert vit.patch_embed.proj.kernel_size == (2, 16, 16)
    x = torch.rand(2, 3, 2, 32, 64)
    assert vit(x).shape == (2, 8, 48)  # two frames -> one temporal slot of 2x4 patches
    assert vit(x, hierarchical=True).shape == (2, 8, 96)
    assert vit(x[:, :, :1]).shape == (2, 8, 48)  # image path (tubelet 1)
    with pytest.raises(ValueError, match="multiple of patch"):
        vit(torch.rand(1, 3, 2, 30, 64))


def test_vit_v20_layout():
    vit = tiny_vit(version="2.0")
    names = set(vit.state_dict())
    assert {"norm.weight", "norm.bias", "patch_embed.proj.weight", "blocks.1.attn.qkv.weight"} <= names
    assert not any(n.startswith(("norms_block", "patch_embed_img", "img_mod", "video_mod")) for n in names)
    x = torch.rand(1, 3, 2, 32, 64)
    assert vit(x).shape == (1, 8, 48)
    with pytest.raises(ValueError, match="hierarchical"):
        vit(x, hierarchical=True)
    with pytest.raises(ValueError, match="image tokenizer"):
        vit(x[:, :, :1])
    with pytest.raises(ValueError, match="2.1"):
        tiny_model_config(encoder_version="2.0", encoder_features="hierarchical")
    with pytest.raises(ValueError, match="image tokenizer"):
        tiny_model_config(encoder_version="2.0", target_clip="image")
    model = DAWAM(tiny_model_config(encoder_version="2.0"))
    assert model.encoder.version == "2.0" and model.encoder.rope_ref_grid is None


def test_vitl_on_meta_device_has_official_size_paper_lora_and_512_tokens():
    cfg = vitl_model_config()
    assert cfg.grid_hw == (16, 32) and cfg.num_scene_tokens == 512
    with torch.device("meta"):
        model = DAWAM(cfg, torch.zeros(64, 8, 3))
        base = sum(p.numel() for n, p in model.encoder.named_parameters() if "lora_" not in n)
        assert base == 304_680_960  # the official 2.1 ViT-L (302 tensors)
        lora = sum(p.numel() for n, p in model.encoder.named_parameters() if "lora_" in n)
        assert lora == 24 * 2 * (32 * 1024 + 1024 * 32) == 3_145_728  # own rank-32 A and B on q and on v
        assert model.parameter_counts()["trainable"] - lora == sum(
            p.numel() for n, p in model.named_parameters() if not n.startswith(("encoder.", "target_encoder.")))
        assert model.lora_modules == [f"blocks.{i}.attn.qkv" for i in sorted(range(24), key=str)]
        assert model.encoder.out_layers == (5, 11, 17, 23)
        z = model.encoder(torch.zeros(1, 3, 2, 256, 512))
    assert z.shape == (1, 512, 1024)


@pytest.mark.parametrize(("qkv_parts", "targets", "count"), [
    ("qv", "", 3_145_728),  # the paper's (default)
    ("qkv", "", 4_718_592),
    ("q", "", 1_572_864),
    ("", r"blocks\.\d+\.attn\.qkv", 3_145_728),  # one joint adapter on the fused qkv (A r x D, B 3D x r)
    ("", r"blocks\.\d+\.attn\.(qkv|proj)", 4_718_592),  # the previous default
    ("qv", r"blocks\.\d+\.attn\.proj", 4_718_592),
    ("qv", r"blocks\.\d+\.mlp\.fc[12]", 11_010_048),
])
def test_lora_placements_vitl_parameter_counts(qkv_parts, targets, count):
    """The counts docs/model.md lists for each placement (ViT-L, r = 32)."""
    with torch.device("meta"):
        enc = VisionTransformer(embed_dim=1024, depth=24, heads=16)
    inject_lora(enc, rank=32, alpha=32.0, qkv_parts=qkv_parts, targets=targets)
    assert mark_only_lora_trainable(enc) == count


# ------------------------------------------------------------------------------------------ checkpoint
def test_checkpoint_loader_priority_prefixes_and_strict_errors(tmp_path):
    torch.manual_seed(0)
    ref = tiny_vit()
    state = ref.state_dict()

    def noisy():
        return {k: v + 1.0 for k, v in state.items()}

    path = tmp_path / "vjepa2_1.pt"
    torch.save({"encoder": noisy(), "target_encoder": noisy(),
                "ema_encoder": {f"module.backbone.{k}": v for k, v in state.items()}, "epoch": 3}, path)
    model = tiny_vit()
    assert load_vjepa_checkpoint(model, path) == "ema_encoder"
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())

    torch.save({"encoder": noisy(), "target_encoder": {f"module.{k}": v for k, v in state.items()}}, path)
    model = tiny_vit()
    assert load_vjepa_checkpoint(model, path) == "target_encoder"
    assert torch.equal(model.blocks[0].attn.qkv.weight, state["blocks.0.attn.qkv.weight"])

    torch.save({"encoder": {f"backbone.{k}": v for k, v in state.items()}}, path)
    assert load_vjepa_checkpoint(tiny_vit(), path) == "encoder"

    bad = dict(state)
    del bad["blocks.1.mlp.fc2.bias"]
    bad["pos_embed"] = torch.zeros(1, 8, 48)
    bad["blocks.0.attn.qkv.weight"] = torch.zeros(3, 3)
    torch.save({"ema_encoder": bad}, path)
    with pytest.raises(CheckpointError) as err:
        load_vjepa_checkpoint(tiny_vit(), path)
    msg = str(err.value)
    assert "blocks.1.mlp.fc2.bias" in msg and "pos_embed" in msg and "blocks.0.attn.qkv.weight" in msg
    assert "missing" in msg and "unexpected" in msg and str(path) in msg

    torch.save({"opt": {}}, path)
    with pytest.raises(CheckpointError, match="ema_encoder"):
        load_vjepa_checkpoint(tiny_vit(), path)
    with pytest.raises(CheckpointError, match="not found"):
        load_vjepa_checkpoint(tiny_vit(), tmp_path / "missing.pt")


def test_dawam_loads_pretrained_before_lora_and_target_copy(tmp_path):
    cfg = tiny_model_config()
    src = DAWAM(cfg).encoder  # has LoRA; its base weights are what an official file would hold
    base = {k: v + 0.5 for k, v in src.state_dict().items() if "lora_" not in k}
    path = tmp_path / "ckpt.pt"
    torch.save({"ema_encoder": {f"module.{k}": v for k, v in base.items()}}, path)
    model = DAWAM(dataclasses.replace(cfg, pretrained=str(path)))
    for k, v in base.items():
        assert torch.equal(model.encoder.state_dict()[k], v)
        assert torch.equal(model.target_encoder.state_dict()[k], v)
    late = DAWAM(cfg)
    assert late.load_pretrained_encoder(path) == "ema_encoder"
    assert torch.equal(late.target_encoder.blocks[0].attn.qkv.weight, base["blocks.0.attn.qkv.weight"])


# ------------------------------------------------------------------------------------------ LoRA
def test_lora_targets_freezes_base_and_roundtrips():
    torch.manual_seed(0)
    vit = tiny_vit()
    x = torch.rand(1, 3, 2, 32, 64)
    before = vit(x).detach()
    names = inject_lora(vit, rank=4, alpha=4.0, targets=r"blocks\.\d+\.attn\.proj")
    assert names == ["blocks.0.attn.proj", "blocks.0.attn.qkv", "blocks.1.attn.proj", "blocks.1.attn.qkv"]
    assert {n for n, _ in vit.blocks[0].attn.qkv.named_parameters()} == {
        "weight", "bias", "lora_A_q", "lora_B_q", "lora_A_v", "lora_B_v"}
    assert vit.blocks[0].attn.qkv.lora_B_q.shape == (48, 4) and vit.blocks[0].attn.proj.lora_B.shape == (48, 4)
    assert not isinstance(vit.patch_embed.proj, LoRALinear)  # the suffix "proj" must not catch the tokenizer
    n_train = mark_only_lora_trainable(vit)
    assert n_train == sum(p.numel() for n, p in vit.named_parameters() if "lora_" in n)
    assert torch.allclose(vit(x), before, atol=1e-6)  # B = 0 at init
    assert "blocks.0.attn.qkv.weight" in vit.state_dict()  # checkpoint names unchanged

    base_before = {n: p.detach().clone() for n, p in vit.named_parameters() if "lora_" not in n}
    opt = torch.optim.SGD([p for p in vit.parameters() if p.requires_grad], lr=0.5)
    (vit(x) * torch.randn(1, 8, 48)).sum().backward()  # not .square(): LN outputs have a fixed norm
    opt.step()
    assert all(torch.equal(p, base_before[n]) for n, p in vit.named_parameters() if "lora_" not in n)
    adapted = vit(x).detach()
    assert not torch.allclose(adapted, before, atol=1e-5)

    fresh = tiny_vit()
    fresh.load_state_dict({k: v for k, v in vit.state_dict().items() if "lora_" not in k}, strict=False)
    inject_lora(fresh, rank=4, alpha=4.0, targets=r"blocks\.\d+\.attn\.proj")
    sd = lora_state_dict(vit)
    assert sd and all("lora_" in k for k in sd)
    load_lora_state_dict(fresh, sd)
    assert torch.allclose(fresh(x), adapted, atol=1e-6)
    with pytest.raises(ValueError, match="missing"):
        load_lora_state_dict(fresh, {k: v for k, v in list(sd.items())[1:]})
    with pytest.raises(ValueError, match="matched no"):
        inject_lora(tiny_vit(), rank=4, alpha=4.0, targets=r"nothing\.here")
    with pytest.raises(ValueError, match="already adapted"):
        inject_lora(tiny_vit(), rank=4, alpha=4.0, targets=r"blocks\.\d+\.attn\.qkv")
    with pytest.raises(ValueError, match="adapts nothing"):
        inject_lora(tiny_vit(), rank=4, alpha=4.0, qkv_parts="")
    with pytest.raises(ValueError, match="qkv_parts"):
        inject_lora(tiny_vit(), rank=4, alpha=4.0, qkv_parts="vq")
    with pytest.raises(ValueError, match="lora_qkv_parts"):
        tiny_model_config(lora_qkv_parts="", lora_targets="")


def test_lora_qv_separate_adapters_leave_k_untouched():
    torch.manual_seed(0)
    lin = torch.nn.Linear(6, 18)
    lora = LoRALinear(lin, 2, 4.0, parts="qv")
    assert lora.scale == 2.0 and lora.lora_A_q.shape == lora.lora_A_v.shape == (2, 6)
    assert lora.lora_B_q.shape == lora.lora_B_v.shape == (6, 2) and not hasattr(lora, "lora_A_k")
    x = torch.randn(3, 6)
    assert torch.equal(lora(x), lin(x))  # B = 0 at init
    torch.nn.init.normal_(lora.lora_B_q)
    torch.nn.init.normal_(lora.lora_B_v)
    delta = (lora(x) - lin(x)).detach()
    assert torch.equal(delta[:, 6:12], torch.zeros(3, 6))
    assert torch.allclose(delta[:, :6], 2.0 * x @ lora.lora_A_q.T @ lora.lora_B_q.T, atol=1e-5)
    assert torch.allclose(delta[:, 12:], 2.0 * x @ lora.lora_A_v.T @ lora.lora_B_v.T, atol=1e-5)
    # Dropout on the adapter input acts in training passes with gradients only (not in the no-grad target branch)
    # and leaves the base path alone.
    drop = LoRALinear(torch.nn.Linear(6, 18), 2, 2.0, parts="qv", dropout=0.5)
    torch.nn.init.normal_(drop.lora_B_v)
    ref = drop.eval()(x)
    assert not torch.equal(drop.train()(x), ref) and torch.equal(drop.train()(x)[:, :12], ref[:, :12])
    with torch.no_grad():
        assert torch.equal(drop.train()(x), ref)


# ------------------------------------------------------------------------------------------ EMA / target
def test_ema_momentum_schedule():
    assert ema_momentum(0, 0.99925, 0.99925, 0) == pytest.approx(0.99925)
    assert ema_momentum(10_000, 0.99925, 1.0, 0) == pytest.approx(0.99925)
    assert ema_momentum(0, 0.99, 1.0, 100) == pytest.approx(0.99)
    assert ema_momentum(50, 0.99, 1.0, 100) == pytest.approx(0.995)
    assert ema_momentum(500, 0.99, 1.0, 100) == pytest.approx(1.0)


def test_ema_update_math_and_only_trainable_weights():
    torch.manual_seed(0)
    cfg = tiny_model_config(ema_momentum=0.9, ema_momentum_end=0.9)
    model = DAWAM(cfg)
    with torch.no_grad():
        for n, p in model.encoder.named_parameters():
            p.add_(1.0)  # online != target everywhere, also in the frozen base
    online = {n: p.detach().clone() for n, p in model.encoder.named_parameters()}
    target = {n: p.detach().clone() for n, p in model.target_encoder.named_parameters()}
    assert model.after_optimizer_step(1) == pytest.approx(0.9)
    for n, p in model.target_encoder.named_parameters():
        if "lora_" in n:
            assert torch.allclose(p, 0.9 * target[n] + 0.1 * online[n], atol=1e-6)
        else:
            assert torch.equal(p, target[n])  # frozen base weights are not EMA'd
    assert all(not p.requires_grad for p in model.target_encoder.parameters())
    t_list, o_list = ema_pairs(model.encoder, model.target_encoder)
    assert len(t_list) == 2 * 2 * 2  # A and B of the q and v adapters in 2 blocks
    t = [torch.zeros(3)]
    ema_update_(t, [torch.ones(3)], 0.75)
    assert torch.allclose(t[0], torch.full((3,), 0.25))


@pytest.mark.parametrize("target", ["ema", "frozen", "separate", "shared"])
def test_target_policies(target):
    cfg = tiny_model_config(target=target)
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, tt, LossConfig())
    assert out.target_future is not None and out.target_future.shape == (2, cfg.num_scene_tokens, 64)
    # Layer-normed targets.
    assert torch.allclose(out.target_future.mean(-1), torch.zeros(2, cfg.num_scene_tokens), atol=1e-4)
    losses["total"].backward()
    if target == "shared":
        assert model.target_encoder is None
    else:
        grads = [p.grad for p in model.target_encoder.parameters() if p.grad is not None]
        if target == "separate":
            assert grads and any(g.abs().sum() > 0 for g in grads)
        else:
            assert not grads
    assert not any(k.startswith("target_encoder.") for k in model.inference_state_dict())
    torch.optim.SGD([p for p in model.encoder.parameters() if p.requires_grad], lr=1.0).step()
    before = {n: p.detach().clone() for n, p in (model.target_encoder or model.encoder).named_parameters()}
    model.after_optimizer_step(1)
    changed = any(not torch.equal(p, before[n]) for n, p in (model.target_encoder or model.encoder).named_parameters())
    assert changed == (target == "ema")


def test_target_clip_modes_and_no_target_for_futureless_variants():
    for clip in ("repeat", "pair", "image"):
        cfg = tiny_model_config(target_clip=clip)
        vocab, inp, tt = make_batch(cfg)
        out = DAWAM(cfg, vocab)(inp, tt.candidates, future_frame=tt.future_frame, expert_index=torch.tensor([0, 1]))
        assert out.target_future.shape == (2, 32, 64)
    assert DAWAM(tiny_model_config(future="none")).target_encoder is None
    assert DAWAM(tiny_model_config(future="current_latent")).target_encoder is None


@pytest.mark.parametrize("mode", ["frozen", "lora", "full"])
def test_encoder_modes(mode):
    model = DAWAM(tiny_model_config(encoder=mode))
    trainable = {n for n, p in model.encoder.named_parameters() if p.requires_grad}
    if mode == "frozen":
        assert not trainable
    elif mode == "lora":
        assert trainable and all("lora_" in n for n in trainable)
    else:
        assert trainable == {n for n, _ in model.encoder.named_parameters()}


# ------------------------------------------------------------------------------------------ variants / grads
@pytest.mark.parametrize("future", ["none", "shared_global", "current_latent", "action_conditioned"])
@pytest.mark.parametrize("tokens", ["dense", "compact"])
def test_future_variants_forward_backward(future, tokens):
    cfg = tiny_model_config(future=future, future_tokens=tokens)
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, tt, LossConfig())
    assert out.scores.shape == (2, 6) and out.factor_logits.shape == (2, 6, 5)
    assert out.proposal_logits.shape == (2, 32)
    if future == "none":
        assert out.pred_future is None
    else:
        assert out.pred_future.shape == (2, 6, cfg.num_future_tokens, 64)
    has_pred = future in ("shared_global", "action_conditioned")
    assert (out.pred_target is not None) == has_pred and (float(losses["pred"].detach()) > 0) == has_pred
    losses["total"].backward()
    lora_grads = [p.grad for n, p in model.encoder.named_parameters() if "lora_B" in n]
    assert all(g is not None and torch.isfinite(g).all() for g in lora_grads)
    assert model.scorer.factor_head.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("scorer_ego", ["token", "add"])
def test_scorer_ego_adds_the_ego_token_to_every_action_query_only_when_asked(scorer_ego):
    cfg = tiny_model_config(scorer_ego=scorer_ego)
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab).eval()
    with torch.no_grad():
        enc = model.encode(inp)
        out = model.score(enc, tt.candidates, with_target=False)
        action, pose_tokens = model.traj_encoder(tt.candidates)
        fut, _ = model._futures(enc, action, pose_tokens, None, False)
        _, plain_factors, plain, _ = model.scorer(action, enc.context, fut)
        _, added_factors, added, _ = model.scorer(action + enc.ego[:, None], enc.context, fut)
    want, want_factors = (added, added_factors) if scorer_ego == "add" else (plain, plain_factors)
    assert torch.equal(out.scores, want) and torch.equal(out.factor_logits, want_factors)
    assert not torch.allclose(plain, added)  # the two modes really differ
    # the predictor's action queries are left alone in both modes
    assert torch.equal(out.action_queries, action)


def test_scorer_imitation_head_feeds_the_utility_and_is_trained():
    cfg = tiny_model_config(scorer_imitation=True)
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, tt, LossConfig())
    assert out.imitation_logits.shape == (2, 6) and float(losses["imitation"].detach()) > 0
    losses["total"].backward()
    assert model.scorer.imitation_head.weight.grad.abs().sum() > 0
    assert model.scorer.utility_head[0].in_features == cfg.d_model + len(cfg.factors) + 1
    # planning needs no expert and returns the same kind of output
    plan = model.eval().plan(inp)
    assert plan.trajectory.shape == (2, 8, 3)
    assert DAWAM(tiny_model_config(), vocab)(inp, tt.candidates).imitation_logits is None


def test_pdm_residual_utility_is_the_factors_pdm_score_plus_the_mlp():
    cfg = tiny_model_config(scorer_utility="pdm_residual")
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, tt, LossConfig())
    losses["total"].backward()
    assert model.scorer.factor_head.weight.grad.abs().sum() > 0
    # with the MLP's last layer zeroed, s_hat = logit(NC * DAC * (5 EP + 5 TTC + 2 C) / 12) of the predicted factor
    # probabilities
    with torch.no_grad():
        model.scorer.utility_head[-1].weight.zero_()
        model.scorer.utility_head[-1].bias.zero_()
        zeroed = model(inp, tt.candidates, tt.candidate_valid)
    pdm0 = {f: torch.sigmoid(zeroed.factor_logits[..., i]) for i, f in enumerate(cfg.factors)}
    want = torch.logit((pdm0["NC"] * pdm0["DAC"] * (5 * pdm0["EP"] + 5 * pdm0["TTC"] + 2 * pdm0["C"]) / 12
                        ).clamp(1e-4, 1 - 1e-4))
    valid = tt.candidate_valid
    torch.testing.assert_close(zeroed.scores[valid], want[valid])
    with pytest.raises(ValueError, match="factors lack"):
        tiny_model_config(scorer_utility="pdm_residual", factors=("NC", "DAC", "EP"), continuous_factors=("EP",))


def test_scorer_prior_feeds_the_proposal_log_probability_to_the_utility_without_training_the_proposal():
    cfg = tiny_model_config(scorer_prior=True)
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    with torch.no_grad():
        enc = model.encode(inp)
        prop = model.propose(enc, 8)
        # a vocabulary entry gets its log-softmax value; a trajectory's value does not depend on its neighbours
        lp = model.proposal.log_prob(enc.context, enc.ego, prop.candidates)
        torch.testing.assert_close(lp, torch.gather(torch.log_softmax(prop.logits, -1), 1, prop.indices))
        alone = model.proposal.log_prob(enc.context, enc.ego, tt.candidates[:, :1])
        torch.testing.assert_close(alone, model.proposal.log_prob(enc.context, enc.ego, tt.candidates)[:, :1])
        # the vocabulary logits of the same pass, when given, are reused instead of computed again
        full = model.proposal.log_prob(enc.context, enc.ego, tt.candidates)
        torch.testing.assert_close(model.proposal.log_prob(enc.context, enc.ego, tt.candidates, prop.logits), full)
        torch.testing.assert_close(model.score(enc, tt.candidates, with_target=False, vocab_logits=prop.logits).scores,
                                   model.score(enc, tt.candidates, with_target=False).scores)
    assert model.scorer.utility_head[0].in_features == cfg.d_model + len(cfg.factors) + 1
    # the utility head sees it: changing the prior input changes s_hat and nothing else
    with torch.no_grad():
        action, pose_tokens = model.traj_encoder(tt.candidates)
        fut, _ = model._futures(enc, action, pose_tokens, None, False)
        zeros = torch.zeros(tt.candidates.shape[:2])
        _, f0, s0, _ = model.scorer(action, enc.context, fut, zeros)
        _, f1, s1, _ = model.scorer(action, enc.context, fut, zeros - 1.0)
    assert torch.equal(f0, f1) and not torch.allclose(s0, s1)
    # no gradient reaches the proposal module through the scorer (only the imitation loss trains it)
    model.zero_grad(set_to_none=True)
    model.score(model.encode(inp), tt.candidates, with_target=False).scores.sum().backward()
    assert all(p.grad is None for p in model.proposal.parameters())
    assert model.scorer.utility_head[0].weight.grad.abs().sum() > 0
    # hard negatives off the vocabulary are scored too, and a full training step runs
    out, losses = training_step(model, inp, tt, LossConfig())
    losses["total"].backward()
    assert torch.isfinite(out.scores).all()
    with pytest.raises(ValueError, match="needs the proposal module"):
        DAWAM(cfg, None)


def test_proposal_factors_supervise_every_vocabulary_entry_and_leave_planning_alone():
    cfg = tiny_model_config(proposal_factors=True)
    vocab, inp, tt = make_batch(cfg)
    g = torch.Generator().manual_seed(1)
    vocab_labels = torch.rand(2, vocab.shape[0], 6, generator=g).round()
    vocab_labels[..., 2] = torch.rand(2, vocab.shape[0], generator=g)
    vocab_labels[..., 5] = torch.rand(2, vocab.shape[0], generator=g)
    tt_v = dataclasses.replace(tt, vocab_labels=vocab_labels)
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, tt_v, LossConfig())
    assert out.vocab_label_logits.shape == (2, vocab.shape[0], 6)
    # the term is L_factor's loss over the vocabulary: BCE on binary columns, MSE on the sigmoid for EP and PDMS
    t, z = vocab_labels, out.vocab_label_logits.detach()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(z, t, reduction="none")
    mse = (torch.sigmoid(z) - t).square()
    continuous = torch.tensor([False, False, True, False, False, True])
    want = torch.where(continuous, mse, bce).mean(dim=(0, 1)).sum()
    torch.testing.assert_close(losses["vocab_factor"].detach(), want)
    losses["total"].backward()
    assert model.proposal.label_head.weight.grad.abs().sum() > 0
    assert model.context.queries.grad.abs().sum() > 0  # it reaches the context tokens the scorer shares
    # without vocabulary labels, or without the heads, there is no such term
    assert "vocab_factor" not in training_step(model, inp, tt, LossConfig())[1]
    plain = DAWAM(tiny_model_config(), vocab)
    assert "vocab_factor" not in training_step(plain, inp, tt_v, LossConfig())[1]
    # planning is untouched: the same weights without the label head plan the same candidates, scores and choice
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("proposal.label_head.")}
    plain.load_state_dict(state)
    plan, plain_plan = model.eval().plan(inp), plain.eval().plan(inp)
    assert torch.equal(plan.candidates, plain_plan.candidates) and torch.equal(plan.scores, plain_plan.scores)
    assert torch.equal(plan.index, plain_plan.index)
    bad = dataclasses.replace(tt, vocab_labels=vocab_labels[..., :5])
    with pytest.raises(ValueError, match="vocab_labels"):
        bad.validate(5)


@pytest.mark.parametrize("tokens", ["dense", "compact"])
def test_pred_loss_gradient_reaches_only_expert_matched_candidate(tokens):
    cfg = tiny_model_config(future_tokens=tokens)
    vocab, inp, tt = make_batch(cfg, b=3, n=6)
    model = DAWAM(cfg, vocab)
    idx = match_expert(tt.candidates, tt.expert, tt.candidate_valid, tt.is_negative)
    out = model(inp, tt.candidates, tt.candidate_valid, future_frame=tt.future_frame, expert_index=idx)
    out.action_queries.retain_grad()
    losses = compute_losses(out, tt, LossConfig(), cfg.factors, cfg.continuous_factors, idx)
    losses["pred"].backward()
    g = out.action_queries.grad.abs().sum(-1)  # (B, N)
    for b in range(3):
        assert g[b, idx[b]] > 0
        others = [i for i in range(6) if i != int(idx[b])]
        assert torch.all(g[b, others] == 0)


def test_hard_negative_never_matched_even_when_identical_to_expert():
    cfg = tiny_model_config()
    vocab, inp, tt = make_batch(cfg, b=2, n=6, n_neg=2)
    cand = tt.candidates.clone()
    cand[:, -1] = tt.expert  # a hard negative exactly on the expert
    cand[:, 1] = tt.expert + 0.3  # nearest generated candidate
    tt = dataclasses.replace(tt, candidates=cand)
    idx = match_expert(tt.candidates, tt.expert, tt.candidate_valid, tt.is_negative)
    assert idx.tolist() == [1, 1]
    only_neg = dataclasses.replace(tt, is_negative=torch.ones(2, 6, dtype=torch.bool))
    assert match_expert(only_neg.candidates, only_neg.expert, only_neg.candidate_valid,
                        only_neg.is_negative).tolist() == [-1, -1]
    model = DAWAM(cfg, vocab)
    out, losses = training_step(model, inp, only_neg, LossConfig())
    assert float(losses["pred"].detach()) == 0.0 and float(losses["matched_frac"]) == 0.0


# ------------------------------------------------------------------------------------------ leak / inference
def test_model_input_has_no_future_fields_and_online_path_ignores_future():
    fields = {f.name for f in dataclasses.fields(ModelInput)}
    assert fields == {"frames", "ego_status", "command"}
    cfg = tiny_model_config()
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab).eval()
    idx = torch.tensor([0, 2])
    with torch.no_grad():
        a = model(inp, tt.candidates, future_frame=tt.future_frame, expert_index=idx)
        b = model(inp, tt.candidates, future_frame=torch.rand_like(tt.future_frame), expert_index=idx)
        c = model(inp, tt.candidates, with_target=False)
    assert torch.equal(a.scores, b.scores) and torch.equal(a.factor_logits, b.factor_logits)
    assert torch.equal(a.pred_future, b.pred_future) and torch.equal(a.scores, c.scores)
    assert not torch.allclose(a.target_future, b.target_future)
    assert c.target_future is None and c.pred_target is None


def test_propose_and_plan():
    cfg = tiny_model_config(num_candidates=5)
    vocab, inp, _ = make_batch(cfg, v=20)
    model = DAWAM(cfg, vocab).eval()
    prop = model.propose(inp)
    assert prop.indices.shape == (2, 5) and prop.candidates.shape == (2, 5, 8, 3)
    assert torch.equal(prop.candidates, vocab[prop.indices])
    top = prop.logits.topk(5).indices
    assert torch.equal(prop.indices, top)
    plan = model.plan(inp)
    assert plan.trajectory.shape == (2, 8, 3)
    assert torch.equal(plan.index, plan.scores.argmax(1))
    cand = vocab[:6][None].expand(2, -1, -1, -1)
    valid = torch.ones(2, 6, dtype=torch.bool)
    full = model.plan(inp, cand, valid)
    valid[torch.arange(2), full.index] = False
    masked = model.plan(inp, cand, valid)
    assert torch.all(masked.index != full.index)
    assert masked.proposal_indices is None
    # another selection rule picked from the same scores equals planning with that rule
    import dataclasses

    base = model.cfg
    for w in (0.0, 1.0, 30.0):
        model.cfg = dataclasses.replace(base, plan_prior_weight=w)
        direct = model.plan(inp)
        again = plan.reselect(w)
        assert torch.equal(again.index, direct.index) and torch.equal(again.scores, direct.scores)
        assert torch.equal(again.trajectory, direct.trajectory)
    model.cfg = base
    assert not torch.equal(plan.reselect(30.0).scores, plan.reselect(0.0).scores)
    assert torch.equal(masked.reselect(1.0).index, masked.index)  # given candidates: no prior, masking kept
    with pytest.raises(ValueError, match="top"):
        model.propose(inp, 21)


def test_inference_state_roundtrip():
    cfg = tiny_model_config()
    vocab, inp, tt = make_batch(cfg)
    a, b = DAWAM(cfg, vocab).eval(), DAWAM(cfg, vocab).eval()
    b.load_inference_state_dict(a.inference_state_dict())
    with torch.no_grad():
        assert torch.equal(a(inp, tt.candidates).scores, b(inp, tt.candidates).scores)


def test_bad_inputs_name_the_field():
    cfg = tiny_model_config()
    vocab, inp, tt = make_batch(cfg)
    model = DAWAM(cfg, vocab)
    with pytest.raises(ValueError, match="ego_status"):
        model(dataclasses.replace(inp, ego_status=torch.zeros(2, 4)), tt.candidates)
    with pytest.raises(ValueError, match="frames"):
        model(dataclasses.replace(inp, frames=torch.rand(2, 2, 3, 32, 32)), tt.candidates)
    with pytest.raises(ValueError, match="candidates"):
        model(inp, tt.candidates[..., :2])
    with pytest.raises(ValueError, match="num_candidates"):
        tiny_model_config(num_candidates=65)


def test_tiny_training_speed():
    """Tiny config, batch 8 x 32 candidates, forward + backward + losses.

    ~80 ms on 2 idle cores; the bound is loose because the test machine is shared (seen 0.5-2 s under load). It
    still catches order-of-magnitude regressions (e.g. per-candidate Python loops or repeated K/V)."""
    torch.manual_seed(0)
    cfg = tiny_model_config()
    vocab, inp, tt = make_batch(cfg, b=8, n=32, v=256, n_neg=4)
    model = DAWAM(cfg, vocab)
    lc = LossConfig()
    times = []
    for _ in range(4):
        t0 = time.perf_counter()
        _, losses = training_step(model, inp, tt, lc)
        losses["total"].backward()
        times.append(time.perf_counter() - t0)
    print(f"tiny fwd+bwd B=8 N=32: {min(times[1:]) * 1000:.0f} ms")
    assert min(times[1:]) < 5.0, times


def test_ema_full_finetuning_covers_every_encoder_weight():
    model = DAWAM(tiny_model_config(encoder="full"))
    t_list, o_list = ema_pairs(model.encoder, model.target_encoder)
    assert len(t_list) == len(list(model.encoder.parameters()))
    frozen = DAWAM(tiny_model_config(encoder="frozen"))
    assert frozen.after_optimizer_step(1) is None  # nothing trainable -> the EMA target stays the pretrained one
