"""TrainConfig: composes the model, loss, data and optimisation configs of ``dawam train``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from dawam.losses import LossConfig
from dawam.model.config import ModelConfig
from dawam_core.config import field_help


@dataclass(frozen=True, kw_only=True)
class DataConfig:
    """Where the training data lives (outputs of the pipeline stages)."""

    shards: str = field_help("shard directory (convert)", default="")
    vocab: str = field_help("vocabulary .npy (build-bank), K×8×3", default="")
    labels: str = field_help("label directory of that vocabulary (label); empty = label online in the loader",
                             default="")
    negatives: str = field_help("hard-negative directory (mine); empty = none", default="")
    train_split: str = field_help("split to train on", default="train")
    val_split: str = field_help("split for validation PDMS", default="val")
    max_negatives: int = field_help("hard-negative slots per scene", default=16)
    num_workers: int = field_help("DataLoader worker processes", default=0)
    val_max_scenes: int = field_help("scenes used per validation (0 = all)", default=0)
    cache: bool = field_help("keep decoded samples in memory per loader worker (for datasets that fit in RAM)",
                             default=False)

    def __post_init__(self) -> None:
        if self.max_negatives < 0 or self.num_workers < 0 or self.val_max_scenes < 0:
            raise ValueError("max_negatives, num_workers and val_max_scenes must be >= 0")


@dataclass(frozen=True, kw_only=True)
class OptimConfig:
    """AdamW with linear warmup then cosine decay."""

    lr: float = field_help("peak learning rate", default=3e-4)
    min_lr_ratio: float = field_help("final lr as a fraction of the peak", default=0.1)
    weight_decay: float = field_help("AdamW weight decay (not on norms, biases, embeddings)", default=0.01)
    warmup_steps: int = field_help("linear warmup steps", default=20)
    max_steps: int = field_help("optimiser steps (takes precedence over epochs when > 0)", default=0)
    epochs: int = field_help("epochs over the training split (used when max_steps = 0)", default=10)
    batch_size: int = field_help("scenes per step per process", default=8)
    grad_clip: float = field_help("global gradient-norm clip (0 = off)", default=1.0)
    betas: tuple[float, float] = field_help("AdamW betas", default=(0.9, 0.95))
    weight_average: float = field_help(
        "decay of an exponential moving average of the trained weights (Polyak averaging; after step n the decay is "
        "min(weight_average, (1 + n) / (10 + n)), so early averages are not dominated by the initialisation); "
        "validation, each checkpoint's model.pt and so eval/plan use the average; 0 = off", default=0.0)

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.batch_size < 1:
            raise ValueError("lr must be > 0 and batch_size >= 1")
        if not 0.0 <= self.weight_average < 1.0:
            raise ValueError(f"weight_average must be in [0, 1), got {self.weight_average}")
        if self.max_steps <= 0 and self.epochs <= 0:
            raise ValueError("set max_steps > 0 or epochs > 0")


# Scale of ego_status noise per column [vx, vy, ax, ay, yaw_rate] (m/s, m/s, m/s², m/s², rad/s) at augment.ego_noise 1.
EGO_NOISE_SCALE: tuple[float, float, float, float, float] = (0.5, 0.1, 0.5, 0.5, 0.05)


@dataclass(frozen=True, kw_only=True)
class AugmentConfig:
    """Training-only augmentation of what the planner sees (off by default); evaluation never augments.

    Regularisers for small models whose scorer overfits (docs/training.md, "Why the paper's selection rule
    generalises poorly").
    """

    frame_jitter: float = field_help(
        "per-sample brightness x U(1-a, 1+a) and per-channel offset U(-a/2, a/2) on the two history frames (the same "
        "for both; the future frame the target encodes is left alone); 0 = off", default=0.0)
    ego_noise: float = field_help(
        "Gaussian noise on ego_status with std ego_noise x (0.5 m/s, 0.1 m/s, 0.5 m/s², 0.5 m/s², 0.05 rad/s) per "
        "column [vx, vy, ax, ay, yaw_rate]; 0 = off", default=0.0)
    random_candidates: int = field_help(
        "extra uniformly drawn vocabulary entries per scene appended to the proposals as scored candidates with "
        "their labels: the scorer is then supervised on more of the labelled vocabulary than the top N", default=0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.frame_jitter < 1.0 or self.ego_noise < 0 or self.random_candidates < 0:
            raise ValueError("augment: frame_jitter must be in [0, 1), ego_noise and random_candidates >= 0")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Everything ``dawam train`` needs; the resolved config is stored with every checkpoint."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    out_dir: str = field_help("run directory (checkpoints, metrics.jsonl, config)", default="runs/dawam")
    seed: int = field_help("the one seed of the run (data order, init, dropout)", default=0)
    precision: Literal["auto", "fp32", "bf16"] = field_help("bf16 autocast on CUDA with auto; fp32 on CPU",
                                                            default="auto")
    device: str = field_help("cpu, cuda, or auto", default="auto")
    log_every: int = field_help("log one line every N steps", default=10)
    val_every: int = field_help("validation PDMS every N steps (0 = only at the end)", default=0)
    ckpt_every: int = field_help("checkpoint every N steps (0 = only at the end)", default=0)
    keep_last: int = field_help("checkpoints to keep (the best is always kept)", default=3)
    deterministic: bool = field_help("deterministic algorithms (bitwise-reproducible on CPU)", default=True)
    hard_negatives: Literal["on", "off"] = field_help("append mined hard negatives to the candidates (paper's "
                                                      "control; 'off' also sets loss.hard_negatives)", default="on")
    train_candidates: Literal["topk", "topk_plus_nearest"] = field_help(
        "training candidates: the proposal module's top N, or top N-1 plus the vocabulary entry nearest the expert "
        "(keeps an expert-matched candidate close to the expert while proposals are still poor)",
        default="topk_plus_nearest")
    negatives: Literal["mined", "online"] = field_help(
        "hard negatives anchored at the expert from the mining stage (paper), or mined online around the model's "
        "own top proposals from the precomputed vocabulary labels (authors' code)", default="mined")
    online_anchors: int = field_help("online negatives: top proposals used as anchors", default=8)
    online_neighbours: int = field_help("online negatives: nearest vocabulary entries searched per anchor",
                                        default=16)
    online_pdms_gap: float = field_help("online negatives: a neighbour qualifies when its PDMS is this much below "
                                        "its anchor's", default=0.2)
    init_from: str = field_help("initialise the model from this checkpoint (folder, or run dir → best) before "
                                "training; used for the scorer-only second stage", default="")
    trainable: Literal["all", "scorer"] = field_help(
        "'scorer' freezes encoder, predictor and proposal module and fine-tunes only the scorer and its heads "
        "(the authors' optional second stage)", default="all")
    threads: int = field_help("torch intra-op threads on CPU (0 = torch default)", default=0)

    def __post_init__(self) -> None:
        if self.online_anchors < 1 or self.online_neighbours < 1:
            raise ValueError("online_anchors and online_neighbours must be >= 1")
        for k in ("log_every", "val_every", "ckpt_every", "keep_last"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0")
