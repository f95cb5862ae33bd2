"""Model features from an :class:`pipeline.types.Observation` only (the type carries nothing after t0).

Camera preprocessing (``model.camera_crop``): the authors' code crops 28 rows at the top and 28 at the bottom of
NAVSIM's 1920×1080 ``cam_f0`` frame (leaving 1920×1024) and resizes the rest to 512×256 (W×H). The 28 rows are
pixels of the original 1080-row frame; here they are applied as the fraction 28/1080 of the frame height, so the
same band is removed whether libjpeg decodes the frame at full size or scaled by 1/2, 1/4 or 1/8 (DCT scaling;
28 rows at 1080, 14 at 540, 7 at 270, 4 at 135). ``"auto"`` (default) crops exactly the frames that are 1920×1080
(NAVSIM-style) and leaves every other size alone: the synthetic camera renders 512×256 frames at the model's 2:1
aspect with no band to remove, and Argoverse 2 frames have another geometry. ``"on"`` crops the 28/1080 band from
any frame, ``"off"`` never crops.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch

from pipeline.types import Observation

CameraCrop = Literal["auto", "on", "off"]
# The authors' crop: 28 rows at the top and at the bottom of a 1080-row (1920×1080) frame.
NAVSIM_FRAME_HW: tuple[int, int] = (1080, 1920)
NAVSIM_CROP_ROWS: int = 28


def crop_rows(frame_hw: tuple[int, int], decoded_h: int, mode: CameraCrop) -> int:
    """Rows to drop at the top and at the bottom of a frame decoded ``decoded_h`` rows high whose original size is
    ``frame_hw`` (H, W): 28/1080 of the height when cropping applies (``mode`` "on", or "auto" and a 1920×1080
    original), else 0."""
    if mode == "off" or (mode == "auto" and tuple(frame_hw) != NAVSIM_FRAME_HW):
        return 0
    if mode not in ("auto", "on"):
        raise ValueError(f"camera_crop must be 'auto', 'on' or 'off', got {mode!r}")
    return int(round(decoded_h * NAVSIM_CROP_ROWS / NAVSIM_FRAME_HW[0]))


def decode_frame(jpeg: bytes, image_hw: tuple[int, int], where: str = "", camera_crop: CameraCrop = "auto"
                 ) -> np.ndarray:
    """JPEG bytes → (3, H, W) float32 RGB in [0, 1]: the ``camera_crop`` band removed (module docstring), then
    resized to ``image_hw`` with area interpolation."""
    h, w = image_hw
    img = None
    buf = np.frombuffer(jpeg, np.uint8)
    hdr = _jpeg_size(jpeg)
    # Let libjpeg scale while decoding (DCT scaling) when the frame is at least 2x/4x/8x the model size: much
    # cheaper than a full decode followed by a resize.
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if hdr is not None and hdr[0] >= h * factor and hdr[1] >= w * factor:
            img = cv2.imdecode(buf, flag)
            break
    if img is None:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: camera frame does not decode as an image")
    if camera_crop != "off":
        r = crop_rows(hdr if hdr is not None else img.shape[:2], img.shape[0], camera_crop)
        if r > 0:
            if 2 * r >= img.shape[0]:
                raise ValueError(f"{where}: camera frame of {img.shape[0]} rows is too small to crop {r} rows")
            img = img[r:img.shape[0] - r]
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


def observation_features(obs: Observation, image_hw: tuple[int, int], camera_crop: CameraCrop = "auto"
                         ) -> dict[str, torch.Tensor]:
    """Tensors of one observation: frames (2, 3, H, W), ego_status (5,), command () long."""
    frames = np.stack([decode_frame(j, image_hw, f"{obs.scene_id} camera {k}", camera_crop) for k, j in
                       enumerate(obs.camera_jpegs)])
    return {
        "frames": torch.from_numpy(frames),
        "ego_status": torch.from_numpy(np.asarray(obs.ego_status, np.float32)),
        "command": torch.tensor(int(obs.driving_command), dtype=torch.long),
    }
