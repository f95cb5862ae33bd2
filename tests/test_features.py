"""Camera preprocessing: the authors' 28-row crop of NAVSIM's 1920×1080 frames (model.camera_crop)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dawam.features import crop_rows, decode_frame
from dawam.model.config import ModelConfig


def _banded_jpeg(h: int, w: int, band: int) -> bytes:
    """A frame whose top and bottom ``band`` rows are red and blue, the rest green (BGR for cv2)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 1] = 200
    img[:band] = (0, 0, 255)
    img[h - band:] = (255, 0, 0)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def test_crop_rows_is_28_of_1080_scaled_to_the_decoded_height():
    assert crop_rows((1080, 1920), 1080, "auto") == 28
    assert crop_rows((1080, 1920), 540, "auto") == 14  # libjpeg decoded it at 1/2
    assert crop_rows((1080, 1920), 270, "on") == 7
    assert crop_rows((256, 512), 256, "auto") == 0  # synthetic frames: auto leaves them alone
    assert crop_rows((256, 512), 256, "on") == 7  # round(256 * 28 / 1080)
    assert crop_rows((1080, 1920), 1080, "off") == 0
    with pytest.raises(ValueError, match="camera_crop"):
        crop_rows((1080, 1920), 1080, "top")  # type: ignore[arg-type]


@pytest.mark.parametrize("model_hw", [(256, 512), (64, 128)])
def test_navsim_frame_loses_exactly_the_28_row_bands(model_hw):
    jpeg = _banded_jpeg(1080, 1920, 28)
    cropped = decode_frame(jpeg, model_hw, camera_crop="auto")
    full = decode_frame(jpeg, model_hw, camera_crop="off")
    assert cropped.shape == full.shape == (3, *model_hw)
    # RGB in [0, 1]: with the crop, no red (top) or blue (bottom) is left; without it the edge rows keep them
    assert cropped[0].max() < 0.2 and cropped[2].max() < 0.2
    assert full[0, 0].mean() > 0.5 and full[2, -1].mean() > 0.5
    # and the crop is the resize of rows 28 .. 1052 of the frame at the decoded scale (here DCT-scaled by 1/2 or 1/8)
    factor = 2 if model_hw == (256, 512) else 8
    flag = cv2.IMREAD_REDUCED_COLOR_2 if factor == 2 else cv2.IMREAD_REDUCED_COLOR_8
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), flag)
    r = round(img.shape[0] * 28 / 1080)
    want = cv2.resize(img[r:img.shape[0] - r], model_hw[::-1], interpolation=cv2.INTER_AREA)
    want = want[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0
    np.testing.assert_allclose(cropped, want, atol=1e-6)


def test_synthetic_frames_are_not_cropped_by_default():
    jpeg = _banded_jpeg(256, 512, 7)
    auto = decode_frame(jpeg, (64, 128))  # the default is "auto"
    np.testing.assert_array_equal(auto, decode_frame(jpeg, (64, 128), camera_crop="off"))
    on = decode_frame(jpeg, (64, 128), camera_crop="on")
    assert on[0].max() < 0.2 and auto[0, 0].mean() > 0.5
    assert ModelConfig().camera_crop == "auto"
