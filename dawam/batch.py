"""Typed model batches: :class:`ModelInput` (what the planner sees at t0) and :class:`TrainTargets` (the future).

The split mirrors ``pipeline.types.Observation`` vs ``Scene``: nothing in ModelInput depends on anything after t0;
the future frame, the expert and the labels live only in TrainTargets, so model code typed on ModelInput cannot
reach them.

Conventions:

* ``frames`` are RGB float in **[0, 1]** (not mean/std-normalised; the model applies ImageNet normalisation itself),
  ordered (t0 - 0.5 s, t0) along dim 1, channels-first.
* Trajectories are (..., 8, 3) rear-axle poses ``x, y, heading`` (m, m, rad) at 0.5 .. 4.0 s in the t0 rear-axle
  frame (``pipeline.types.PoseCol``).
* ``labels`` columns: the model's factors in ``ModelConfig.factors`` order (default NC, DAC, EP, TTC, C, see
  :class:`LabelCol`), then the utility target (PDMS) last. NC may be 0.5 (static-object collision).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum

import torch


class LabelCol(IntEnum):
    """Columns of :attr:`TrainTargets.labels` for the default factor set."""

    NC = 0
    DAC = 1
    EP = 2
    TTC = 3
    C = 4
    PDMS = 5


def _to(obj: object, device: torch.device | str, non_blocking: bool) -> object:
    changes = {f.name: getattr(obj, f.name).to(device, non_blocking=non_blocking)
               for f in dataclasses.fields(obj) if isinstance(getattr(obj, f.name), torch.Tensor)}
    return dataclasses.replace(obj, **changes)


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


@dataclass(frozen=True)
class ModelInput:
    """Planner inputs at t0.

    Attributes:
        frames: (B, 2, 3, H, W) float in [0, 1], front camera at t0 - 0.5 s and t0.
        ego_status: (B, 5) float, ``[vx, vy, ax, ay, yaw_rate]`` in the t0 ego frame (``EgoStatusCol``), SI units.
        command: (B,) long, ``DrivingCommand`` 0..3.
    """

    frames: torch.Tensor
    ego_status: torch.Tensor
    command: torch.Tensor

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ModelInput:
        return _to(self, device, non_blocking)  # type: ignore[return-value]

    @property
    def batch_size(self) -> int:
        return int(self.frames.shape[0])

    def validate(self) -> None:
        """Raise ValueError naming the field with a wrong shape/dtype."""
        b = self.batch_size
        _check(self.frames.ndim == 5 and self.frames.shape[1:3] == (2, 3),
               f"ModelInput.frames: expected (B, 2, 3, H, W), got {tuple(self.frames.shape)}")
        _check(self.frames.is_floating_point(), "ModelInput.frames: expected a float tensor in [0, 1]")
        _check(tuple(self.ego_status.shape) == (b, 5),
               f"ModelInput.ego_status: expected ({b}, 5), got {tuple(self.ego_status.shape)}")
        _check(tuple(self.command.shape) == (b,) and not self.command.is_floating_point(),
               f"ModelInput.command: expected ({b},) integer, got {tuple(self.command.shape)} {self.command.dtype}")


@dataclass(frozen=True)
class TrainTargets:
    """Training-only supervision for a batch (never passed to the online path).

    Attributes:
        future_frame: (B, 3, H, W) float in [0, 1], front camera at t0 + 0.5 s (JEPA target).
        candidates: (B, N, 8, 3) candidate poses (generated proposals, then appended hard negatives).
        candidate_valid: (B, N) bool; padding slots are False.
        is_negative: (B, N) bool; True for mined hard negatives (never expert-matched).
        labels: (B, N, F + 1) float: F factor columns then PDMS (:class:`LabelCol` for the default factors).
        expert: (B, 8, 3) expert poses.
        vocab_labels: (B, V, F + 1) every vocabulary entry's labels (for ``model.proposal_factors``), or None.
    """

    future_frame: torch.Tensor
    candidates: torch.Tensor
    candidate_valid: torch.Tensor
    is_negative: torch.Tensor
    labels: torch.Tensor
    expert: torch.Tensor
    vocab_labels: torch.Tensor | None = None

    def to(self, device: torch.device | str, non_blocking: bool = False) -> TrainTargets:
        return _to(self, device, non_blocking)  # type: ignore[return-value]

    @property
    def num_candidates(self) -> int:
        return int(self.candidates.shape[1])

    def validate(self, num_factors: int | None = None) -> None:
        b, n = self.candidates.shape[:2]
        _check(self.candidates.ndim == 4 and self.candidates.shape[3] == 3,
               f"TrainTargets.candidates: expected (B, N, T, 3), got {tuple(self.candidates.shape)}")
        _check(self.future_frame.ndim == 4 and self.future_frame.shape[:2] == (b, 3),
               f"TrainTargets.future_frame: expected ({b}, 3, H, W), got {tuple(self.future_frame.shape)}")
        for name in ("candidate_valid", "is_negative"):
            t = getattr(self, name)
            _check(tuple(t.shape) == (b, n) and t.dtype == torch.bool,
                   f"TrainTargets.{name}: expected ({b}, {n}) bool, got {tuple(t.shape)} {t.dtype}")
        _check(self.labels.ndim == 3 and self.labels.shape[:2] == (b, n),
               f"TrainTargets.labels: expected ({b}, {n}, F+1), got {tuple(self.labels.shape)}")
        if num_factors is not None:
            _check(self.labels.shape[2] == num_factors + 1,
                   f"TrainTargets.labels: expected {num_factors} factor columns + PDMS, got {self.labels.shape[2]}")
        _check(tuple(self.expert.shape) == (b,) + tuple(self.candidates.shape[2:]),
               f"TrainTargets.expert: expected ({b}, T, 3), got {tuple(self.expert.shape)}")
        if self.vocab_labels is not None:
            _check(self.vocab_labels.ndim == 3 and self.vocab_labels.shape[0] == b
                   and self.vocab_labels.shape[2] == self.labels.shape[2],
                   f"TrainTargets.vocab_labels: expected ({b}, V, {self.labels.shape[2]}), got "
                   f"{tuple(self.vocab_labels.shape)}")
