"""RoMa's Gaussian-process coarse matcher (key layout `decoder.gps.16.*`).

The posterior mean needs (K_yy + sigma I)^-1 F. RoMa uses a Cholesky solve, which ONNX lacks; the
export path runs a fixed number of conjugate-gradient iterations instead (matmuls only). The solve
depends on one image only, so it is done once per image and shared by every pair that image is in.
"""

from __future__ import annotations

import math

import torch
from imloc.export.models.roma_common import coords_grid
from torch import nn


def cos_kernel(x: torch.Tensor, y: torch.Tensor, temperature: float, eps: float = 1e-6) -> torch.Tensor:
    """RoMa's CosKernel: exp((cos(x_i, y_j) - 1) / T). x [B, N, D], y [B, M, D] -> [B, N, M]."""
    c = torch.einsum("bnd,bmd->bnm", x, y) / (x.norm(dim=-1)[..., None] * y.norm(dim=-1)[:, None] + eps)
    return ((c - 1.0) / temperature).exp()


def solve_cg(a: torch.Tensor, rhs: torch.Tensor, shift: float, iterations: int) -> torch.Tensor:
    """(a + shift I) X = rhs for symmetric positive definite a [B, N, N], rhs [B, N, D]: `iterations` steps of
    conjugate gradients, one per right-hand side column, all columns at once."""
    x = torch.zeros_like(rhs)
    r = rhs
    p = r
    rs = (r * r).sum(dim=1, keepdim=True)
    tiny = torch.finfo(rhs.dtype).tiny  # a converged column has rs == 0: keep 0 / tiny = 0, not NaN
    for _ in range(iterations):
        ap = a @ p + shift * p
        alpha = rs / ((p * ap).sum(dim=1, keepdim=True) + tiny)
        x = x + alpha * p
        r = r - alpha * ap
        rs_new = (r * r).sum(dim=1, keepdim=True)
        p = r + (rs_new / (rs + tiny)) * p
        rs = rs_new
    return x


def solve_cholesky(a: torch.Tensor, rhs: torch.Tensor, shift: float) -> torch.Tensor:
    """Exact reference solve (RoMa's inference path); not exportable."""
    eye = torch.eye(a.shape[-1], dtype=a.dtype)[None]
    return torch.cholesky_solve(rhs, torch.linalg.cholesky(a + shift * eye), upper=False)


class GP(nn.Module):
    default_conf = {
        "gp_dim": 512,
        "temperature": 0.2,
        "sigma_noise": 0.1,
        "solver": "cg",  # "cg" (exportable) | "cholesky" (RoMa's exact solve, torch only)
        "cg_iterations": 128,
    }

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = {**self.default_conf, **(conf or {})}
        self.pos_conv = nn.Conv2d(2, self.conf["gp_dim"], 1, 1)

    def pos_embedding(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """Fourier basis of the coarse grid: [1, h*w, gp_dim]."""
        grid = coords_grid(h, w).to(dtype)[None]
        return torch.cos(8 * math.pi * self.pos_conv(grid)).flatten(2).transpose(1, 2)

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        """Per image: y [N, C, h, w] features -> (K_yy + sigma I)^-1 F [N, h*w, gp_dim]."""
        n, _, h, w = y.shape
        y = y.flatten(2).transpose(1, 2)
        k_yy = cos_kernel(y, y, self.conf["temperature"])
        f = self.pos_embedding(h, w, y.dtype).expand(n, -1, -1)
        if self.conf["solver"] == "cholesky":
            return solve_cholesky(k_yy, f, self.conf["sigma_noise"])
        if self.conf["solver"] != "cg":
            raise ValueError(f"unknown GP solver {self.conf['solver']!r}")
        return solve_cg(k_yy, f, self.conf["sigma_noise"], self.conf["cg_iterations"])

    def posterior_mean(self, x: torch.Tensor, y: torch.Tensor, solved: torch.Tensor) -> torch.Tensor:
        """Pairs: x, y [B, C, h, w], solved [B, h*w, gp_dim] (from `solve(y)`) -> mu [B, gp_dim, h, w]."""
        b, _, h, w = x.shape
        k_xy = cos_kernel(x.flatten(2).transpose(1, 2), y.flatten(2).transpose(1, 2), self.conf["temperature"])
        return (k_xy @ solved).transpose(1, 2).reshape(b, -1, h, w)
