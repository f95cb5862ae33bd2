"""ModelConfig: every architectural choice and ablation control of DA-WAM as one typed, frozen config.

Defaults follow the paper (V-JEPA 2.1 ViT-L + rank-32 LoRA on q and v, EMA target, action-conditioned dense futures,
32 candidates).
:func:`tiny_model_config` gives the CPU-sized variant used by tests and the ``tiny`` recipe; :func:`vitl_model_config`
is the paper's setup spelled out. docs/model.md explains each key.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from dawam_core.config import field_help
from pipeline.pdm.labels import PDMS_V1_MULTIPLIERS, PDMS_V1_WEIGHTS

DEFAULT_FACTORS: tuple[str, ...] = ("NC", "DAC", "EP", "TTC", "C")
# Factors whose labels are continuous in [0, 1] (MSE); all others are binary-valued (BCE).
DEFAULT_CONTINUOUS_FACTORS: tuple[str, ...] = ("EP",)

FutureMode = Literal["none", "shared_global", "current_latent", "action_conditioned"]
EncoderMode = Literal["frozen", "lora", "full"]
EncoderVersion = Literal["2.0", "2.1"]
# Projections of the fused attn.qkv with their own LoRA adapter (dawam.model.lora.QKV_PARTS).
LoRAQKVParts = Literal["", "q", "k", "v", "qk", "qv", "kv", "qkv"]
TargetMode = Literal["ema", "frozen", "separate", "shared"]


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """DA-WAM architecture and variant keys (see docs/model.md)."""

    # --- input ---
    image_hw: tuple[int, int] = field_help("input frame size (H, W) in pixels; multiples of patch_size",
                                           default=(256, 512))
    camera_crop: Literal["auto", "on", "off"] = field_help(
        "camera preprocessing before the resize to image_hw: drop 28/1080 of the height at the top and at the bottom "
        "(the authors' 28 rows of NAVSIM's 1920x1080 cam_f0); auto = only for 1920x1080 frames (synthetic and AV2 "
        "frames are left alone), on = every frame, off = never (dawam/features.py)", default="auto")
    pixel_mean: tuple[float, float, float] = field_help("per-channel mean for frames given in [0, 1] (ImageNet)",
                                                        default=(0.485, 0.456, 0.406))
    pixel_std: tuple[float, float, float] = field_help("per-channel std (ImageNet)", default=(0.229, 0.224, 0.225))

    # --- online encoder E_theta: V-JEPA 2.1 (or 2.0) ViT ---
    encoder_version: EncoderVersion = field_help(
        "V-JEPA encoder architecture: 2.1 (paper: norms_block levels, image tokenizer, modality embeddings, "
        "interpolated RoPE) or 2.0 (one final norm, raw RoPE positions in 2.0's tiled frequency layout; the 2.1-only "
        "keys rope_interpolate, rope_ref_grid, vit_modality_embed, vit_image_patch_embed do not apply)",
        default="2.1")
    vit_embed_dim: int = field_help("ViT width D (ViT-L: 1024)", default=1024)
    vit_depth: int = field_help("ViT blocks (ViT-L: 24)", default=24)
    vit_heads: int = field_help("ViT attention heads (ViT-L: 16)", default=16)
    vit_mlp_ratio: float = field_help("ViT MLP hidden / D", default=4.0)
    patch_size: int = field_help("spatial patch size (V-JEPA: 16)", default=16)
    tubelet_size: int = field_help("temporal tubelet (V-JEPA: 2, the two history frames = one slot)", default=2)
    rope_interpolate: bool = field_help(
        "2.1: rescale RoPE h/w positions i -> i*(rope_ref_grid-1)/(n-1) as the official interpolate_rope", default=True)
    rope_ref_grid: int = field_help("2.1: pretraining patch grid the RoPE positions are rescaled to (256/16)",
                                    default=16)
    vit_modality_embed: bool = field_help("2.1 img_mod_embed/video_mod_embed parameters (in the official files)",
                                          default=True)
    vit_image_patch_embed: bool = field_help("2.1 patch_embed_img (tubelet-1 Conv3d) parameters (in the official "
                                             "files)", default=True)
    encoder_features: Literal["last", "hierarchical"] = field_help(
        "scene tokens from the last block (normed by norms_block[-1] in 2.1, norm in 2.0) or all 2.1 hierarchical "
        "levels concatenated (n*D)",
        default="last")
    pretrained: str = field_help("local official V-JEPA checkpoint (.pt) of encoder_version, loaded strictly into the "
                                 "encoder; '' = random init", default="")
    encoder: EncoderMode = field_help("online encoder adaptation: frozen | lora | full", default="lora")
    lora_rank: int = field_help("LoRA rank r of every adapter (paper: 32)", default=32)
    lora_alpha: float = field_help("LoRA scale numerator: updates are scaled by alpha/r (alpha = r: no scale, as the "
                                   "authors)", default=32.0)
    lora_dropout: float = field_help("dropout on the adapters' input in training (not in the no-grad target branch); "
                                     "0 = off (the paper and the notes on the authors' code give none)", default=0.0)
    lora_qkv_parts: LoRAQKVParts = field_help(
        "projections of every fused blocks.N.attn.qkv that get their own rank-r adapter (own A and B): qv (paper, "
        "authors), qkv, q, v, ...; '' = none", default="qv")
    lora_targets: str = field_help(
        "regex (full match) of further nn.Linear modules that get one adapter on their whole output, e.g. "
        "blocks\\.\\d+\\.attn\\.proj or blocks\\.\\d+\\.mlp\\.fc[12]; '' = none (paper)", default="")

    # --- target encoder (training only) ---
    target: TargetMode = field_help("target encoder policy: ema | frozen | separate | shared", default="ema")
    ema_momentum: float = field_help("EMA momentum at step 0 (V-JEPA 2: 0.99925)", default=0.99925)
    ema_momentum_end: float = field_help("EMA momentum after ema_ramp_steps (linear ramp; = start for constant)",
                                         default=0.99925)
    ema_ramp_steps: int = field_help("optimiser steps of the linear momentum ramp (0 = constant)", default=0)
    target_clip: Literal["repeat", "pair", "image"] = field_help(
        "how the single future frame is tokenised: repeat it to fill the tubelet (V-JEPA 2-AC), pair [X_t, "
        "X_t+0.5s] (authors' code), or the 2.1 image tokenizer (tubelet 1)", default="repeat")

    # --- heads ---
    d_model: int = field_help("width of predictor, scorer and proposal heads", default=256)
    head_heads: int = field_help("attention heads in the heads", default=8)
    head_mlp_ratio: float = field_help("MLP hidden / d_model in the heads", default=4.0)
    context_tokens: int = field_help("scene context tokens pooled from Z_t by cross-attention for the scorer "
                                     "and the proposal module", default=16)
    future: FutureMode = field_help("future conditioning: none | shared_global | current_latent | "
                                    "action_conditioned", default="action_conditioned")
    future_tokens: Literal["dense", "compact"] = field_help(
        "Z_hat_i as M dense tokens (paper) or 8 per-waypoint tokens with the dense map decoded only for the "
        "expert-matched candidate (authors' code)", default="dense")
    predictor_depth: int = field_help("cross-attention blocks of the predictor P_phi", default=2)
    predictor_query: Literal["action", "action_plus_current"] = field_help(
        "dense predictor queries: learned position tokens + a_i (paper), or additionally the current token "
        "(residual prediction)", default="action")
    scorer_depth: int = field_help("transformer blocks of the scorer S_psi", default=2)
    scorer_ego: Literal["token", "add"] = field_help(
        "ego status in the scorer: one context token only, or also added to every action query a_i (as the "
        "proposal module does)", default="token")
    scorer_imitation: bool = field_help(
        "scorer: one more linear head on h_i predicting the candidate's closeness to the expert, "
        "exp(-ADE / loss.imitation_temperature_m), whose sigmoid joins the utility head's input (training "
        "supervises it; inference needs no expert)", default=False)
    scorer_utility: Literal["mlp", "pdm_residual"] = field_help(
        "utility head: an MLP on [h_i ; sigmoid(q_hat_i)] (paper), or that MLP as a residual on the logit of the "
        "PDM score aggregated from the predicted factors (NC x DAC x (5 EP + 5 TTC + 2 C) / 12), so a candidate "
        "predicted unsafe is vetoed unless h_i argues otherwise", default="mlp")
    scorer_prior: bool = field_help(
        "scorer: the candidate's proposal log-probability (detached, / log V) joins the utility head's input, so "
        "s_hat_i learns how far to trust the imitation prior instead of plan_prior_weight fixing it (needs a "
        "vocabulary; any candidate, hard negatives too, is scored by the proposal module)", default=False)
    factors: tuple[str, ...] = field_help("factor heads, in label-column order", default=DEFAULT_FACTORS)
    continuous_factors: tuple[str, ...] = field_help("factors trained with MSE (others BCE)",
                                                     default=DEFAULT_CONTINUOUS_FACTORS)
    traj_x_scale_m: float = field_help("trajectory x normalisation (divide), metres", default=40.0)
    traj_y_scale_m: float = field_help("trajectory y normalisation (divide), metres", default=20.0)
    num_poses: int = field_help("poses per candidate (0.5 s .. 4 s at 2 Hz)", default=8)

    # --- proposals ---
    num_candidates: int = field_help("top-N vocabulary entries kept as candidates (1..64)", default=32)
    proposal_depth: int = field_help("cross-attention blocks of the proposal scorer", default=1)
    proposal_factors: bool = field_help(
        "the proposal module also predicts every vocabulary entry's factors and PDMS from its query features "
        "(Hydra-MDP's per-metric heads), trained on the whole labelled vocabulary (loss.lambda_vocab_factor): more "
        "label signal for the scene encoding and context tokens the scorer shares; candidates and plan unchanged",
        default=False)
    plan_prior_weight: float = field_help(
        "inference: pick argmax s_hat_i + w * log p_proposal(i) over proposed candidates; 0 = the paper's argmax "
        "s_hat_i. A Hydra-style imitation prior that helps small models whose scorer overfits", default=0.0)

    def __post_init__(self) -> None:
        h, w = self.image_hw
        if h % self.patch_size or w % self.patch_size or h <= 0 or w <= 0:
            raise ValueError(f"image_hw {self.image_hw} must be positive multiples of patch_size {self.patch_size}")
        if self.vit_embed_dim % self.vit_heads or (self.vit_embed_dim // self.vit_heads) < 6:
            raise ValueError("vit_embed_dim must be divisible by vit_heads with head_dim >= 6 (3-D RoPE)")
        if self.d_model % self.head_heads:
            raise ValueError("d_model must be divisible by head_heads")
        if not 1 <= self.num_candidates <= 64:
            raise ValueError(f"num_candidates must be in 1..64, got {self.num_candidates}")
        if self.tubelet_size != 2:
            raise ValueError("tubelet_size must be 2: the two history frames form one temporal slot")
        if not 0.0 <= self.ema_momentum <= 1.0 or not 0.0 <= self.ema_momentum_end <= 1.0:
            raise ValueError("EMA momenta must be in [0, 1]")
        if self.vit_depth < 1 or self.predictor_depth < 1 or self.scorer_depth < 1 or self.proposal_depth < 1:
            raise ValueError("depths must be >= 1")
        if not self.factors or len(set(self.factors)) != len(self.factors):
            raise ValueError(f"factors must be non-empty and unique, got {self.factors}")
        unknown = set(self.continuous_factors) - set(self.factors)
        if unknown:
            raise ValueError(f"continuous_factors {sorted(unknown)} are not in factors {self.factors}")
        if self.target_clip == "image" and (self.encoder_version == "2.0" or not self.vit_image_patch_embed):
            raise ValueError("target_clip='image' needs the 2.1 image tokenizer (encoder_version='2.1', "
                             "vit_image_patch_embed=True)")
        if self.encoder_features == "hierarchical" and self.encoder_version == "2.0":
            raise ValueError("encoder_features='hierarchical' needs encoder_version='2.1' (2.0 has one final norm)")
        missing = (set(PDMS_V1_MULTIPLIERS) | set(PDMS_V1_WEIGHTS)) - set(self.factors)
        if self.scorer_utility == "pdm_residual" and missing:
            raise ValueError(f"scorer_utility='pdm_residual' aggregates the PDM score's factors; factors lack "
                             f"{sorted(missing)}")
        if self.plan_prior_weight < 0:
            raise ValueError("plan_prior_weight must be >= 0")
        if self.lora_rank < 1:
            raise ValueError("lora_rank must be >= 1")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"lora_dropout must be in [0, 1), got {self.lora_dropout}")
        if self.encoder == "lora" and not (self.lora_qkv_parts or self.lora_targets):
            raise ValueError("encoder='lora' needs lora_qkv_parts and/or lora_targets")

    # --- derived sizes ---
    @property
    def grid_hw(self) -> tuple[int, int]:
        """Patch grid (Hp, Wp) of one temporal slot."""
        return self.image_hw[0] // self.patch_size, self.image_hw[1] // self.patch_size

    @property
    def num_scene_tokens(self) -> int:
        """Tokens of Z_t (= dense M): one temporal slot of Hp*Wp patches."""
        hp, wp = self.grid_hw
        return hp * wp

    @property
    def num_hier_levels(self) -> int:
        return min(4, self.vit_depth)

    @property
    def encoder_out_dim(self) -> int:
        """Channel width of encoder features (and of the L_pred targets)."""
        return self.vit_embed_dim * (self.num_hier_levels if self.encoder_features == "hierarchical" else 1)

    @property
    def num_future_tokens(self) -> int:
        """Tokens per candidate future Z_hat_i seen by the scorer."""
        return self.num_poses if self.future_tokens == "compact" else self.num_scene_tokens

    @property
    def continuous_mask(self) -> tuple[bool, ...]:
        return tuple(f in self.continuous_factors for f in self.factors)

    @property
    def uses_target(self) -> bool:
        """Whether L_pred (and hence a target branch) exists for this variant."""
        return self.future in ("shared_global", "action_conditioned")

    def with_(self, **changes: object) -> ModelConfig:
        return replace(self, **changes)


def vitl_model_config(**changes: object) -> ModelConfig:
    """The paper's setup: V-JEPA 2.1 ViT-L/16 on 256x512 (16x32 = 512 tokens), rank-32 LoRA on q and v, EMA target,
    N = 32."""
    return replace(ModelConfig(), **changes)


def tiny_model_config(**changes: object) -> ModelConfig:
    """CPU-sized: 64x128 frames (4x8 = 32 tokens), ViT 64-d x 2 blocks x 2 heads, 64-d heads."""
    base = ModelConfig(
        image_hw=(64, 128), vit_embed_dim=64, vit_depth=2, vit_heads=2, d_model=64, head_heads=4,
        head_mlp_ratio=2.0, context_tokens=8, predictor_depth=1, scorer_depth=1, lora_rank=4, lora_alpha=4.0,
        rope_ref_grid=4,
    )
    return replace(base, **changes)
