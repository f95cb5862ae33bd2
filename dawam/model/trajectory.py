"""Trajectory encoder E_tau: candidate poses (..., T, 3) -> action query a_i (..., d) and per-pose tokens (..., T, d).

Normalisation (per pose): ``[x / x_scale_m, y / y_scale_m, sin(heading), cos(heading)]`` with x_scale_m = 40 m and
y_scale_m = 20 m by default (NAVSIM 4 s futures reach ~60 m forward and ~±30 m laterally, so features stay O(1));
heading goes through sin/cos so +pi and -pi encode alike.
"""

from __future__ import annotations

import torch
from torch import nn

from dawam.model.layers import mlp

POSE_FEATURES = 4  # x, y, sin(yaw), cos(yaw)


def normalise_poses(poses: torch.Tensor, x_scale_m: float, y_scale_m: float) -> torch.Tensor:
    """(..., T, 3) rear-axle poses (m, m, rad) -> (..., T, 4) normalised features."""
    x, y, yaw = poses.unbind(-1)
    return torch.stack([x / x_scale_m, y / y_scale_m, torch.sin(yaw), torch.cos(yaw)], dim=-1)


class TrajectoryEncoder(nn.Module):
    """E_tau: an MLP over the flattened normalised poses gives a_i; a per-pose MLP plus a time embedding gives the
    waypoint tokens used by compact futures. Shared across candidates."""

    def __init__(self, d_model: int, num_poses: int, x_scale_m: float, y_scale_m: float) -> None:
        super().__init__()
        self.num_poses, self.x_scale_m, self.y_scale_m = num_poses, x_scale_m, y_scale_m
        self.query_mlp = mlp([POSE_FEATURES * num_poses, d_model, d_model])
        self.pose_mlp = mlp([POSE_FEATURES, d_model, d_model])
        self.time_embed = nn.Parameter(torch.randn(num_poses, d_model) * 0.02)

    def forward(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """poses (B, N, T, 3) -> a (B, N, d), pose tokens (B, N, T, d)."""
        if poses.shape[-2:] != (self.num_poses, 3):
            raise ValueError(f"candidates: expected (..., {self.num_poses}, 3) poses, got {tuple(poses.shape)}")
        f = normalise_poses(poses, self.x_scale_m, self.y_scale_m)
        a = self.query_mlp(f.flatten(-2))
        return a, self.pose_mlp(f) + self.time_embed
