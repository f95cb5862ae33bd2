"""Model features from an :class:`pipeline.types.Observation` only (the type carries nothing after t0)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from pipeline.types import Observation


def decode_frame(jpeg: bytes, image_hw: tuple[int, int], where: str = "") -> np.ndarray:
    """JPEG bytes → (3, H, W) float32 RGB in [0, 1], resized to ``image_hw`` with area interpolation."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: camera frame does not decode as an image")
    h, w = image_hw
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    rgb = img[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def observation_features(obs: Observation, image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Tensors of one observation: frames (2, 3, H, W), ego_status (5,), command () long."""
    frames = np.stack([decode_frame(j, image_hw, f"{obs.scene_id} camera {k}") for k, j in
                       enumerate(obs.camera_jpegs)])
    return {
        "frames": torch.from_numpy(frames),
        "ego_status": torch.from_numpy(np.asarray(obs.ego_status, np.float32)),
        "command": torch.tensor(int(obs.driving_command), dtype=torch.long),
    }
