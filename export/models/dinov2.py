"""DINOv2 ViT with the official key layout (`dinov2_vit{s,b,l}14[_reg4]_pretrain.pth` load without renaming).

Used by RoMa (ViT-L/14, coarse features) and MegaLoc (ViT-B/14). Export-friendly by design:
the position embedding for a given patch grid is interpolated once in eager torch, exactly as the
official code does it (bicubic with the +0.1 offset in the scale factor), and cached; a traced graph
then holds the result as a constant instead of a Resize with a symbolic scale factor.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F
from imloc.core.errors import ModelError
from torch import nn


@contextmanager
def untraced() -> Iterator[None]:
    """Run eagerly inside torch.jit tracing: tensors made here become graph constants."""
    state = torch._C._get_tracing_state()
    torch._C._set_tracing_state(None)
    try:
        yield
    finally:
        torch._C._set_tracing_state(state)


# Official hub configurations (facebookresearch/dinov2 hubconf: block_chunks=0, init_values=1.0, mlp ffn).
ARCHS: dict[str, dict] = {
    "vits14": {"embed_dim": 384, "depth": 12, "num_heads": 6},
    "vitb14": {"embed_dim": 768, "depth": 12, "num_heads": 12},
    "vitl14": {"embed_dim": 1024, "depth": 24, "num_heads": 16},
}


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (DINOv2 / RoMa key names)."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
        attn = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, bias: bool = True):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block (keys norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1/fc2, ls2.gamma)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        layer_scale: bool = True,
        norm_eps: float = 1e-6,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias)
        self.ls1 = LayerScale(dim) if layer_scale else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim) if layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    default_conf = {
        "arch": "vitl14",
        "img_size": 518,  # the checkpoints' position embedding covers 37 x 37 patches
        "patch_size": 14,
        "num_register_tokens": 0,  # 4 for the *_reg4 checkpoints
        "interpolate_offset": 0.1,  # the official code adds it to the patch grid before computing the scale
        "embed_dim": None,  # None: the architecture's; set only for reduced test models
        "depth": None,
        "num_heads": None,
    }

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = conf = {**self.default_conf, **(conf or {})}
        if conf["arch"] not in ARCHS:
            raise ModelError(f"unknown DINOv2 architecture {conf['arch']!r}; expected one of {sorted(ARCHS)}")
        # reduced test configurations may override the size of a named architecture
        arch = {**ARCHS[conf["arch"]], **{k: conf[k] for k in ("embed_dim", "depth", "num_heads") if conf.get(k)}}
        dim, p = arch["embed_dim"], conf["patch_size"]
        self.embed_dim, self.patch_size = dim, p
        self.num_registers = conf["num_register_tokens"]
        num_patches = (conf["img_size"] // p) ** 2
        self.patch_embed = PatchEmbed(p, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, num_patches + 1, dim))
        if self.num_registers:
            self.register_tokens = nn.Parameter(torch.zeros(1, self.num_registers, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference, kept for the key layout
        self.blocks = nn.ModuleList([Block(dim, arch["num_heads"]) for _ in range(arch["depth"])])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self._pos_cache: dict[tuple[int, int], torch.Tensor] = {}
        self._register_load_state_dict_pre_hook(lambda *args, **kwargs: self._pos_cache.clear())

    def interpolated_pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """[1, 1 + grid_h * grid_w, D] position embedding, computed as the official code does and cached.

        Computed eagerly even while tracing, so an exported graph holds a constant. For a fixed input size
        this is exact: no Resize with a symbolic scale factor in the graph.
        """
        grid_h, grid_w = int(grid_h), int(grid_w)  # shapes are tensors while tracing; the size is fixed
        key = (grid_h, grid_w)
        if key in self._pos_cache:
            return self._pos_cache[key]
        with torch.no_grad(), untraced():
            pos = self.pos_embed.float()
            n = pos.shape[1] - 1
            if n == grid_h * grid_w and grid_h == grid_w:
                out = pos.clone()
            else:
                m = int(math.sqrt(n))
                off = self.conf["interpolate_offset"]
                patch = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
                patch = F.interpolate(
                    patch, scale_factor=((grid_h + off) / m, (grid_w + off) / m), mode="bicubic", align_corners=False
                )
                if patch.shape[-2:] != (grid_h, grid_w):
                    raise ModelError(f"position embedding interpolation gave {tuple(patch.shape[-2:])}, not {key}")
                out = torch.cat((pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)), dim=1)
        self._pos_cache[key] = out.detach()
        return self._pos_cache[key]

    def forward(self, data: dict) -> dict:
        """data: {"image": [B, 3, H, W] ImageNet-normalised, H and W multiples of 14}
        -> {"x_norm_clstoken": [B, D], "x_norm_patchtokens": [B, N, D], "x_prenorm": [B, 1+R+N, D],
            "grid": (H/14, W/14)}"""
        x = data["image"]
        b, _, h, w = x.shape
        gh, gw = h // self.patch_size, w // self.patch_size
        tokens = self.patch_embed(x)
        tokens = torch.cat((self.cls_token.expand(b, -1, -1), tokens), dim=1)
        tokens = tokens + self.interpolated_pos_embed(gh, gw).to(tokens.dtype)
        if self.num_registers:
            tokens = torch.cat((tokens[:, :1], self.register_tokens.expand(b, -1, -1), tokens[:, 1:]), dim=1)
        for blk in self.blocks:
            tokens = blk(tokens)
        x_norm = self.norm(tokens)
        return {
            "x_norm_clstoken": x_norm[:, 0],
            "x_norm_patchtokens": x_norm[:, 1 + self.num_registers :],
            "x_prenorm": tokens,
            "grid": (gh, gw),
        }


def read_checkpoint(path: str | Path, what: str) -> dict[str, torch.Tensor]:
    """A state dict from a `.pth`/`.pt` file (raw, or wrapped under "state_dict"/"model"), as ModelError if not."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{what} checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise ModelError(f"{what} checkpoint {path} is not a readable torch file: {e}") from None
    for wrapper in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelError(f"{what} checkpoint {path} does not hold a state dict of tensors")
    return state


def state_problems(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor], max_listed: int = 8) -> str:
    """'' if `state` has exactly the keys and shapes of `own`, else a message naming missing/unexpected keys
    and shape mismatches."""
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in own.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    problems = []
    for label, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes)):
        if items:
            more = f" (+{len(items) - max_listed} more)" if len(items) > max_listed else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:max_listed])}{more}")
    return "; ".join(problems)


def load_checked(model: nn.Module, state: dict[str, torch.Tensor], what: str) -> nn.Module:
    """Strict load that names missing/unexpected keys and shape mismatches in one ModelError."""
    problems = state_problems(model.state_dict(), state)
    if problems:
        raise ModelError(f"{what} checkpoint does not match the architecture: {problems}")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return model


def build_dinov2(arch: str = "vitl14", num_register_tokens: int = 0) -> DinoVisionTransformer:
    return DinoVisionTransformer({"arch": arch, "num_register_tokens": num_register_tokens}).eval()


def load_dinov2(
    checkpoint: str | Path | dict[str, torch.Tensor], arch: str = "vitl14", num_register_tokens: int = 0
) -> DinoVisionTransformer:
    """DINOv2 from an official checkpoint file (e.g. dinov2_vitl14_pretrain.pth) or state dict, in eval mode."""
    state = checkpoint if isinstance(checkpoint, dict) else read_checkpoint(checkpoint, f"DINOv2 {arch}")
    model = build_dinov2(arch, num_register_tokens)
    return load_checked(model, state, f"DINOv2 {arch}").eval()
