"""Pieces shared by RoMa and tiny RoMa: coordinate grids, warp assembly, in-graph resizing.

Grids and resize matrices are built eagerly and cached, so that a traced graph holds them as
float32 constants (no Range/linspace ops, no float64).
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F
from imloc.export.models.dinov2 import untraced  # noqa: F401  (re-exported for the RoMa modules)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@lru_cache(maxsize=64)
def _grid(h: int, w: int) -> torch.Tensor:
    with untraced():
        return _grid_eager(h, w)


def _grid_eager(h: int, w: int) -> torch.Tensor:
    ys = torch.linspace(-1 + 1 / h, 1 - 1 / h, h)
    xs = torch.linspace(-1 + 1 / w, 1 - 1 / w, w)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((gx, gy), dim=0)  # [2, h, w] as RoMa builds it (x first)


def coords_grid(h: int, w: int) -> torch.Tensor:
    """[2, h, w] pixel-centre coordinates in [-1, 1] (x, y), RoMa's convention. Cached constant."""
    return _grid(int(h), int(w))  # shapes are tensors while tracing


@lru_cache(maxsize=16)
def _resize_matrix(n_in: int, n_out: int, antialias: bool) -> torch.Tensor:
    # The resize is linear and separable: its matrix is the resize of the identity's columns.
    with untraced():
        eye = torch.eye(n_in).reshape(n_in, 1, n_in, 1)
        out = F.interpolate(eye, size=(n_out, 1), mode="bicubic", align_corners=False, antialias=antialias)
        return out.reshape(n_in, n_out).T.contiguous()  # [n_out, n_in]


def resize_bicubic(x: torch.Tensor, size: tuple[int, int], antialias: bool = True) -> torch.Tensor:
    """F.interpolate(x, size, mode="bicubic", antialias=...) as two MatMuls with constant matrices.

    ONNX Runtime's cubic Resize neither antialiases (opset 17) nor matches torch's antialias kernel;
    the matrices reproduce torch exactly (float32 rounding aside)."""
    h, w = size
    if tuple(x.shape[-2:]) == (h, w):
        return x
    rh = _resize_matrix(int(x.shape[-2]), int(h), antialias).to(x.dtype)
    rw = _resize_matrix(int(x.shape[-1]), int(w), antialias).to(x.dtype)
    return rh @ x @ rw.T


def imagenet_normalize(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype).reshape(1, 3, 1, 1)
    return (x - mean) / std


def assemble_warps(flow_fwd: torch.Tensor, flow_rev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Flows [B, 2, h, w] (query->ref sampled on the query grid, ref->query on the ref grid) ->
    warp [B, h, w, 4] = (query xy, ref xy) on the query grid and warp_rev [B, h, w, 4] = (query xy, ref xy)
    on the ref grid (RoMa's symmetric layout, split into two tensors)."""
    b, _, h, w = flow_fwd.shape
    grid = coords_grid(h, w).to(flow_fwd.dtype)[None].expand(b, 2, h, w)
    warp = torch.cat((grid, flow_fwd), dim=1).permute(0, 2, 3, 1)
    warp_rev = torch.cat((flow_rev, grid), dim=1).permute(0, 2, 3, 1)
    return warp, warp_rev
