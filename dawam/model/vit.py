"""The V-JEPA 2.1 and 2.0 video ViT encoders (our own implementation; outputs match the official code).

Parameter names are the official checkpoint keys (docs/model_reference.md §1.1): ``patch_embed.proj`` (Conv3d,
kernel = stride = (tubelet 2, 16, 16)) and ``blocks.N.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2}`` in
both versions; 2.1 adds ``patch_embed_img.proj`` (tubelet 1), ``img_mod_embed`` / ``video_mod_embed`` (1, 1, D) and
``norms_block.K`` (one LayerNorm per hierarchical output level), where 2.0 has one final ``norm``. No absolute
position embedding: 3-D RoPE inside attention. 2.1 rescales h/w positions onto the pretraining grid and applies each
frequency to one adjacent channel pair; 2.0 uses raw positions and tiles the frequencies (its released weights
depend on that layout). tests/test_vjepa_golden.py checks both against outputs of the official code.

Input layout: ``(B, C, T, H, W)``; an even T uses the video tokenizer (T/2 temporal slots), T = 1 the 2.1 image
tokenizer.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

LN_EPS = 1e-6
EncoderVersion = Literal["2.0", "2.1"]
# Blocks feeding norms_block in the official 2.1 constructor, by depth (ViT-B, ViT-L, ViT-g, ViT-G); ViT-G's are not
# evenly spaced (37, not 35).
OFFICIAL_HIERARCHICAL_LAYERS: dict[int, tuple[int, ...]] = {
    12: (2, 5, 8, 11), 24: (5, 11, 17, 23), 40: (9, 19, 29, 39), 48: (11, 23, 37, 47)}


def rope_chunk_dim(head_dim: int) -> int:
    """Channels rotated per axis (t, h, w): 2*((head_dim//3)//2); ViT-L (64) -> 20, 4 channels left unrotated."""
    return 2 * ((head_dim // 3) // 2)


def rope_angles(pos: torch.Tensor, chunk_dim: int, base: float = 10000.0) -> torch.Tensor:
    """Rotation angles (..., chunk_dim // 2) for positions ``pos`` (...,): pos * base^(-2k/chunk_dim)."""
    k = torch.arange(chunk_dim // 2, device=pos.device, dtype=torch.float32)
    omega = 1.0 / base ** (k / (chunk_dim / 2.0))  # evaluated as the official code does (same float32 rounding)
    return pos.to(torch.float32)[..., None] * omega


def rope_cos_sin(t_pos: torch.Tensor, h_pos: torch.Tensor, w_pos: torch.Tensor, head_dim: int,
                 tiled: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables (L, head_dim) for per-token positions (L,) each; unrotated tail has cos 1, sin 0.

    Rotation always pairs channels (2i, 2i+1). 2.1 gives frequency k to pair k (repeat_interleave); ``tiled`` is
    2.0's layout, where channel j of an axis chunk uses frequency j mod chunk/2 (repeat, kept by the official code
    because the released 2.0 weights were trained with it).
    """
    c = rope_chunk_dim(head_dim)
    chunks = [rope_angles(p, c) for p in (t_pos, h_pos, w_pos)]  # each (L, c/2)
    ang = torch.cat([a.repeat(1, 2) if tiled else a.repeat_interleave(2, dim=-1) for a in chunks], dim=-1)  # (L, 3c)
    rest = head_dim - 3 * c
    cos, sin = ang.cos(), ang.sin()
    if rest:
        cos = torch.cat([cos, cos.new_ones(cos.shape[0], rest)], dim=-1)
        sin = torch.cat([sin, sin.new_zeros(sin.shape[0], rest)], dim=-1)
    return cos, sin


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (2k, 2k+1) of ``x`` (..., L, head_dim) by the angles in cos/sin (L, head_dim)."""
    x_pairs = x.unflatten(-1, (-1, 2))
    rot = torch.stack([-x_pairs[..., 1], x_pairs[..., 0]], dim=-1).flatten(-2)
    return x * cos.to(x.dtype) + rot * sin.to(x.dtype)


def axis_positions(n: int, ref_grid: int | None, device: torch.device | None = None) -> torch.Tensor:
    """Positions of ``n`` patches along h or w: raw 0..n-1, or with ``ref_grid`` (2.1's ``interpolate_rope``)
    i * (ref_grid - 1) / (n - 1), so the first and last patch sit at 0 and ref_grid - 1 whatever n is.

    n = 1 gives position 0 (the official expression divides 0 by 0 there).
    """
    pos = torch.arange(n, device=device, dtype=torch.float32)
    if ref_grid and n > 1:
        pos = pos * (ref_grid - 1) / (n - 1)
    return pos


def grid_positions(t: int, hp: int, wp: int, ref_grid: int | None, device: torch.device | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token (t, h, w) positions in (t, h, w) raster order; t is the raw temporal slot, h/w as
    :func:`axis_positions`."""
    tt = torch.arange(t, device=device, dtype=torch.float32)
    gt, gh, gw = torch.meshgrid(tt, axis_positions(hp, ref_grid, device), axis_positions(wp, ref_grid, device),
                                indexing="ij")
    return gt.reshape(-1), gh.reshape(-1), gw.reshape(-1)


class PatchEmbed3D(nn.Module):
    """Conv3d tokenizer; ``proj`` is the checkpoint name."""

    def __init__(self, in_chans: int, dim: int, patch: int, tubelet: int) -> None:
        super().__init__()
        self.tubelet = tubelet
        self.proj = nn.Conv3d(in_chans, dim, kernel_size=(tubelet, patch, patch), stride=(tubelet, patch, patch))

    def forward(self, x_bcthw: torch.Tensor) -> torch.Tensor:
        return self.proj(x_bcthw).flatten(2).transpose(1, 2)  # (B, T'*Hp*Wp, D), (t, h, w) raster order


class RoPEAttention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = RoPEAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), cos, sin)
        return x + self.mlp(self.norm2(x))


def hierarchical_layers(depth: int, levels: int) -> tuple[int, ...]:
    """Block indices whose outputs feed ``norms_block``: the official table for the released depths with 4 levels
    (ViT-L: 5, 11, 17, 23; ViT-G: 11, 23, 37, 47), else evenly spaced and ending at the last block (the official
    constructor accepts no other depth; the tiny configs need one)."""
    if levels == 4 and depth in OFFICIAL_HIERARCHICAL_LAYERS:
        return OFFICIAL_HIERARCHICAL_LAYERS[depth]
    return tuple((k + 1) * depth // levels - 1 for k in range(levels))


class VisionTransformer(nn.Module):
    """V-JEPA 2.1 (default) or 2.0 ViT encoder.

    ``forward(x)`` returns the last block's output normalised by ``norms_block[-1]`` (2.1) or ``norm`` (2.0),
    (B, L, D); ``forward(x, hierarchical=True)`` (2.1 only) returns every level, each with its own norm,
    concatenated (B, L, levels*D). ``version="2.0"`` builds 2.0's layout, so ``levels``, ``rope_ref_grid``,
    ``modality_embed`` and ``image_patch_embed`` (2.1 features) do not apply to it.
    """

    def __init__(self, *, embed_dim: int, depth: int, heads: int, mlp_ratio: float = 4.0, patch_size: int = 16,
                 tubelet_size: int = 2, in_chans: int = 3, version: EncoderVersion = "2.1", levels: int = 4,
                 rope_ref_grid: int | None = 16, modality_embed: bool = True, image_patch_embed: bool = True) -> None:
        super().__init__()
        if version not in ("2.0", "2.1"):
            raise ValueError(f"unknown V-JEPA encoder version {version!r} (2.0 or 2.1)")
        v21 = version == "2.1"
        self.version = version
        self.embed_dim, self.heads, self.patch_size = embed_dim, heads, patch_size
        self.rope_ref_grid = rope_ref_grid if v21 else None
        self.patch_embed = PatchEmbed3D(in_chans, embed_dim, patch_size, tubelet_size)
        self.patch_embed_img = PatchEmbed3D(in_chans, embed_dim, patch_size, 1) if v21 and image_patch_embed else None
        if v21 and modality_embed:
            self.img_mod_embed = nn.Parameter(torch.zeros(1, 1, embed_dim))
            self.video_mod_embed = nn.Parameter(torch.zeros(1, 1, embed_dim))
        else:
            self.img_mod_embed = self.video_mod_embed = None
        self.blocks = nn.ModuleList(Block(embed_dim, heads, mlp_ratio) for _ in range(depth))
        self.out_layers = hierarchical_layers(depth, min(levels, depth)) if v21 else ()
        self.norms_block = nn.ModuleList(nn.LayerNorm(embed_dim, eps=LN_EPS) for _ in self.out_layers) if v21 else None
        self.norm = None if v21 else nn.LayerNorm(embed_dim, eps=LN_EPS)
        # 2.0 files may still carry a learned ``pos_embed`` the RoPE model never uses (the official hub loads them
        # with strict=False for that reason); 2.1 files are loaded strictly with nothing to skip.
        self.unused_checkpoint_keys: tuple[str, ...] = () if v21 else ("pos_embed",)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for emb in (self.img_mod_embed, self.video_mod_embed):
            if emb is not None:
                nn.init.trunc_normal_(emb, std=0.02)

    def tokenize(self, x_bcthw: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """Patch-embed a clip; returns tokens (B, L, D) and the token grid (T', Hp, Wp)."""
        t, h, w = x_bcthw.shape[2:]
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"frame size {h}x{w} is not a multiple of patch size {p}")
        if t == 1:
            if self.patch_embed_img is None:
                raise ValueError(f"single-frame input needs the 2.1 image tokenizer, which this V-JEPA {self.version} "
                                 "encoder does not have (or repeat the frame to T=2)")
            tokens, mod, tp = self.patch_embed_img(x_bcthw), self.img_mod_embed, 1
        else:
            if t % self.patch_embed.tubelet:
                raise ValueError(f"clip length {t} is not a multiple of the tubelet size {self.patch_embed.tubelet}")
            tokens, mod, tp = self.patch_embed(x_bcthw), self.video_mod_embed, t // self.patch_embed.tubelet
        if mod is not None:
            tokens = tokens + mod
        return tokens, (tp, h // p, w // p)

    def rope_tables(self, grid: tuple[int, int, int], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """cos/sin (L, head_dim) for a token grid (T', Hp, Wp), in this version's positions and layout."""
        return rope_cos_sin(*grid_positions(*grid, self.rope_ref_grid, device), self.embed_dim // self.heads,
                            tiled=self.version == "2.0")

    def forward(self, x_bcthw: torch.Tensor, hierarchical: bool = False) -> torch.Tensor:
        if hierarchical and self.norms_block is None:
            raise ValueError("V-JEPA 2.0 has one final norm and no hierarchical outputs")
        x, grid = self.tokenize(x_bcthw)
        cos, sin = self.rope_tables(grid, x.device)
        levels: list[torch.Tensor] = []
        for i, blk in enumerate(self.blocks):
            x = blk(x, cos, sin)
            if hierarchical and i in self.out_layers:
                levels.append(self.norms_block[self.out_layers.index(i)](x))
        if hierarchical:
            return torch.cat(levels, dim=-1)
        return self.norm(x) if self.norms_block is None else self.norms_block[-1](x)
