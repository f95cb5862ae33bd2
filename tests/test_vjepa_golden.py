"""The encoder against the official V-JEPA 2.1 and 2.0 code (../shared/data/vjepa_golden, README there).

The fixtures hold small random encoders built with the official code: weights under the official checkpoint names,
fixed inputs (already normalised clips) and the official outputs. Weights go into our encoder through the strict
checkpoint loader from an official-shaped file; every stored output must be reproduced within the README's
tolerance. The full-size key/shape lists check that the released ViT-L (2.1 and 2.0) and ViT-G (2.1) files fit.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from dawam.model import DAWAM, CheckpointError, load_vjepa_checkpoint, tiny_model_config
from dawam.model import vit as vit_module
from dawam.model.checkpoint import load_encoder_state
from dawam.model.lora import inject_lora, lora_state_dict
from dawam.model.vit import VisionTransformer
from tests.conftest import shared_data

ATOL = 2e-5  # README: "atol 2e-5", about 3x the float32 error of the official code itself
PREFIX = "module.backbone."  # what DistributedDataParallel(MultiSeqWrapper(vit)) puts before every official key


@dataclasses.dataclass(frozen=True)
class Fixture:
    file: str
    arch: dict[str, object]  # our constructor arguments for the README's official ones
    ckpt_key: str  # the sub-dict an official file of this version keeps the encoder in
    inputs: tuple[str, ...]
    kinds: tuple[str, ...]


FIXTURES = {
    "2.1": Fixture("vjepa21_small", {"embed_dim": 64, "depth": 12, "heads": 2, "version": "2.1"}, "ema_encoder",
                   ("video_256x512", "video_256x256", "image_256x512", "video4_128x256"), ("final", "hierarchical")),
    "2.0": Fixture("vjepa20_small", {"embed_dim": 64, "depth": 4, "heads": 2, "version": "2.0"}, "target_encoder",
                   ("video_256x512", "video_256x256", "video4_128x256"), ("final",)),
}
CASES = [(v, name) for v, fx in FIXTURES.items() for name in fx.inputs]

_cache: dict[str, dict[str, np.ndarray]] = {}


def golden(version: str) -> dict[str, np.ndarray]:
    """The fixture's arrays (no pickle), read once per session; skips when ../shared/data is absent."""
    if version not in _cache:
        path = shared_data("vjepa_golden") / f"{FIXTURES[version].file}.npz"
        with np.load(path, allow_pickle=False) as z:
            _cache[version] = {k: z[k] for k in z.files}
    return _cache[version]


def official_state(version: str) -> dict[str, torch.Tensor]:
    g = golden(version)
    return {k.removeprefix("state_dict/"): torch.from_numpy(v) for k, v in g.items() if k.startswith("state_dict/")}


def save_official(version: str, path, **extra: dict[str, torch.Tensor]) -> None:
    """An official-shaped checkpoint file: {ckpt_key: {"module.backbone." + key: tensor}} (+ other sub-dicts)."""
    sub = {PREFIX + k: v for k, v in official_state(version).items()}
    torch.save({FIXTURES[version].ckpt_key: sub, **extra}, path)


def loaded_encoder(version: str, tmp_path) -> VisionTransformer:
    path = tmp_path / f"official_{version}.pt"
    save_official(version, path)
    enc = VisionTransformer(**FIXTURES[version].arch).eval()
    assert load_vjepa_checkpoint(enc, path) == FIXTURES[version].ckpt_key
    return enc


def max_diff(ours: torch.Tensor, ref: np.ndarray) -> float:
    assert tuple(ours.shape) == ref.shape
    return float((ours - torch.from_numpy(ref)).abs().max())


# ------------------------------------------------------------------------------------------ strict load
@pytest.mark.parametrize("version", FIXTURES)
def test_official_weights_load_strictly(version, tmp_path):
    state = official_state(version)
    enc = loaded_encoder(version, tmp_path)
    ours = enc.state_dict()
    assert set(ours) == set(state)
    assert all(torch.equal(ours[k], v) for k, v in state.items())

    other = "2.0" if version == "2.1" else "2.1"
    path = tmp_path / "other.pt"
    save_official(version, path)
    with pytest.raises(CheckpointError, match="norm"):  # 2.0 has `norm`, 2.1 `norms_block.*`: never mixed up
        load_vjepa_checkpoint(VisionTransformer(**{**FIXTURES[version].arch, "version": other}), path)


def test_v20_file_layout_target_encoder_and_leftover_pos_embed(tmp_path):
    """2.0 pretraining files hold `encoder` and `target_encoder` (the hub loads the latter) and may carry a
    `pos_embed` the RoPE model does not use: it is skipped, nothing else is."""
    state = official_state("2.0")
    noisy = {PREFIX + k: v + 1.0 for k, v in state.items()}
    target = {PREFIX + k: v for k, v in state.items()} | {PREFIX + "pos_embed": torch.zeros(1, 8192, 64)}
    path = tmp_path / "vitl_like.pt"
    torch.save({"encoder": noisy, "target_encoder": target, "epoch": 1}, path)
    enc = VisionTransformer(**FIXTURES["2.0"].arch)
    assert load_vjepa_checkpoint(enc, path) == "target_encoder"
    assert torch.equal(enc.norm.weight, state["norm.weight"])
    torch.save({"target_encoder": target | {PREFIX + "stray": torch.zeros(1)}}, path)
    with pytest.raises(CheckpointError, match="stray"):
        load_vjepa_checkpoint(VisionTransformer(**FIXTURES["2.0"].arch), path)


# ------------------------------------------------------------------------------------------ outputs
@pytest.mark.parametrize(("version", "name"), CASES)
def test_outputs_match_official(version, name, tmp_path):
    g, fx = golden(version), FIXTURES[version]
    enc = loaded_encoder(version, tmp_path)
    x = torch.from_numpy(g[f"input/{name}"])
    with torch.no_grad():
        for kind in fx.kinds:
            d = max_diff(enc(x, hierarchical=kind == "hierarchical"), g[f"output/{name}/{kind}"])
            assert d <= ATOL, f"{version} {name} {kind}: max |diff| {d:.3g} > {ATOL}"


@pytest.mark.parametrize("version", FIXTURES)
def test_intermediates_match_official(version, tmp_path):
    """Patch embedding (+ modality embedding) and the first block's residual stream, to localise a regression."""
    g = golden(version)
    enc = loaded_encoder(version, tmp_path)
    with torch.no_grad():
        tokens, grid = enc.tokenize(torch.from_numpy(g["input/video_256x512"]))
        assert grid == (1, 16, 32)
        assert max_diff(tokens, g["intermediate/video_256x512/embed"]) <= ATOL
        block0 = enc.blocks[0](tokens, *enc.rope_tables(grid, tokens.device))
        assert max_diff(block0, g["intermediate/video_256x512/block0"]) <= ATOL


def test_old_rope_rescale_fails_the_golden_check(tmp_path, monkeypatch):
    """The formula used before (i * ref / n) is caught on a non-native grid and agrees on the native 16x16 one."""
    g = golden("2.1")
    enc = loaded_encoder("2.1", tmp_path)

    def old_axis_positions(n, ref_grid, device=None):
        pos = torch.arange(n, device=device, dtype=torch.float32)
        return pos * (ref_grid / n) if ref_grid else pos

    monkeypatch.setattr(vit_module, "axis_positions", old_axis_positions)
    with torch.no_grad():
        wide = max_diff(enc(torch.from_numpy(g["input/video_256x512"])), g["output/video_256x512/final"])
        native = max_diff(enc(torch.from_numpy(g["input/video_256x256"])), g["output/video_256x256/final"])
    assert wide > 1e-2 and native <= ATOL, (wide, native)


@pytest.mark.parametrize("version", FIXTURES)
def test_dawam_config_wires_the_version_and_lora_keeps_official_outputs(version, tmp_path):
    """ModelConfig(encoder_version=..., pretrained=file) builds the official layout, loads it strictly before the
    default LoRA (own adapters on q and v) and copies it into the EMA target; B = 0 keeps the official outputs."""
    g, fx = golden(version), FIXTURES[version]
    path = tmp_path / "official.pt"
    save_official(version, path)
    cfg = tiny_model_config(image_hw=(256, 512), vit_embed_dim=64, vit_depth=int(fx.arch["depth"]), vit_heads=2,
                            rope_ref_grid=16, encoder_version=version, pretrained=str(path))
    model = DAWAM(cfg).eval()
    adapters = lora_state_dict(model.encoder)
    assert set(adapters) == {f"blocks.{i}.attn.qkv.lora_{m}_{p}" for i in range(cfg.vit_depth)
                             for m in "AB" for p in "qv"}
    x = torch.from_numpy(g["input/video_256x512"])
    with torch.no_grad():
        for enc in (model.encoder, model.target_encoder):
            assert max_diff(enc(x), g["output/video_256x512/final"]) <= ATOL


# ------------------------------------------------------------------------------------------ full-size key lists
@pytest.mark.parametrize(("keys_file", "arch"), [
    ("vjepa21_vitl_keys", {"embed_dim": 1024, "depth": 24, "heads": 16}),
    ("vjepa21_vitG_keys", {"embed_dim": 1664, "depth": 48, "heads": 26, "mlp_ratio": 64 / 13}),
    ("vjepa20_vitl_keys", {"embed_dim": 1024, "depth": 24, "heads": 16, "version": "2.0"}),
])
def test_released_encoders_key_sets_match(keys_file, arch):
    ref = json.loads((shared_data("vjepa_golden") / f"{keys_file}.json").read_text())
    with torch.device("meta"):
        enc = VisionTransformer(**arch)
    ours = {k: list(v.shape) for k, v in enc.state_dict().items()}
    assert ours == ref["keys"]
    assert len(ours) == ref["num_tensors"] and sum(p.numel() for p in enc.parameters()) == ref["num_values"]
    assert list(enc.out_layers) == ref["architecture"].get("hierarchical_layers", [])
    # The official names still load strictly once the adapters are in (LoRALinear keeps weight/bias).
    inject_lora(enc, rank=32, alpha=32.0)
    load_encoder_state(enc, {k: torch.empty(s, device="meta") for k, s in ref["keys"].items()}, keys_file)
