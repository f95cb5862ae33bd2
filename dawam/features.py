"""Model features from an :class:`pipeline.types.Observation` only (the type carries nothing after t0)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from pipeline.types import Observation


def decode_frame(jpeg: bytes, image_hw: tuple[int, int], where: str = "") -> np.ndarray:
    """JPEG bytes → (3, H, W) float32 RGB in [0, 1], resized to ``image_hw`` with area interpolation."""
    h, w = image_hw
    img = None
    buf = np.frombuffer(jpeg, np.uint8)
    # Let libjpeg scale while decoding (DCT scaling) when the frame is at least 2x/4x/8x the model size: much
    # cheaper than a full decode followed by a resize.
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        hdr = _jpeg_size(jpeg)
        if hdr is not None and hdr[0] >= h * factor and hdr[1] >= w * factor:
            img = cv2.imdecode(buf, flag)
            break
    if img is None:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: camera frame does not decode as an image")
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    rgb = img[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def _jpeg_size(jpeg: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's SOF marker, without decoding; None if not found."""
    i, n = 2, len(jpeg)
    if jpeg[:2] != b"\xff\xd8":
        return None
    while i + 9 < n:
        if jpeg[i] != 0xFF:
            return None
        marker = jpeg[i + 1]
        size = int.from_bytes(jpeg[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            return int.from_bytes(jpeg[i + 5:i + 7], "big"), int.from_bytes(jpeg[i + 7:i + 9], "big")
        i += 2 + size
    return None


def observation_features(obs: Observation, image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Tensors of one observation: frames (2, 3, H, W), ego_status (5,), command () long."""
    frames = np.stack([decode_frame(j, image_hw, f"{obs.scene_id} camera {k}") for k, j in
                       enumerate(obs.camera_jpegs)])
    return {
        "frames": torch.from_numpy(frames),
        "ego_status": torch.from_numpy(np.asarray(obs.ego_status, np.float32)),
        "command": torch.tensor(int(obs.driving_command), dtype=torch.long),
    }
