"""Register a depth sensor's map to a colour camera's pixel grid (RGB-D rigs that are not pixel-aligned).

Each valid depth pixel is back-projected with the depth intrinsics, moved into the colour camera
by the rigid depth-to-colour transform and projected with the colour intrinsics; where several
points land on one pixel the nearest wins (z-buffer). The value written is the z coordinate in the
colour camera (metres), 0 where nothing lands.

Hole fill: the depth camera's longer focal (585 vs 525 px on a Kinect) packs ~1.24 depth samples
per colour pixel, so rounding leaves few empty pixels. `fill="nearest"` (default) writes each point
to its nearest colour pixel; `fill="splat"` writes it to the 2x2 pixels around its subpixel
projection (still z-buffered). Both agree as well with the other frames' depth on 7-Scenes (RESULTS "Figures
from comments"; reproduce with `pytest -m slow tests/test_readers_7scenes.py -k hole_fill -s`); the splat fattens
foreground edges by a pixel for a third fewer (already rare) holes at about three times the cost, so nearest is
the default. A depth sensor with a shorter focal than the colour camera is registered onto a colour grid of its
own density and upsampled (nearest), so it does not come out as a sparse dot pattern.
"""

from __future__ import annotations

import cv2
import numpy as np
from imloc.core.geometry import project_points, unproject_pixels

FILLS = ("nearest", "splat")


def register_depth(
    depth: np.ndarray,
    K_depth: np.ndarray,
    color_from_depth: np.ndarray,
    K_color: np.ndarray,
    color_size: tuple[int, int],
    fill: str = "nearest",
) -> np.ndarray:
    """Depth [Hd, Wd] float32 metres (0 = invalid) of the depth camera -> [H, W] float32 in the colour camera.

    `color_from_depth` is 4x4 (or 3x4): x_color = R @ x_depth + t. `color_size` is (W, H).
    """
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    width, height = color_size
    # A depth sensor coarser than the colour camera (phones: 256x192 vs 1920x1440) would leave most
    # colour pixels empty: register onto a colour grid of matching density, then upsample (nearest).
    ratio = min(K_depth[0, 0] / K_color[0, 0], K_depth[1, 1] / K_color[1, 1])
    if ratio < 0.9:
        w, h = max(1, int(np.ceil(width * ratio))), max(1, int(np.ceil(height * ratio)))
        sx, sy = w / width, h / height
        K_coarse = np.array(
            [
                [K_color[0, 0] * sx, 0, (K_color[0, 2] + 0.5) * sx - 0.5],
                [0, K_color[1, 1] * sy, (K_color[1, 2] + 0.5) * sy - 0.5],
                [0, 0, 1],
            ]
        )
        coarse = register_depth(depth, K_depth, color_from_depth, K_coarse, (w, h), fill)
        return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_NEAREST)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pts = unproject_pixels(np.stack([u, v], axis=1), K_depth) * z[:, None]
    T = np.asarray(color_from_depth, dtype=np.float64)
    pts = pts @ T[:3, :3].T + T[:3, 3]
    pts = pts[pts[:, 2] > 1e-6]
    zc = pts[:, 2]
    uc, vc = project_points(pts, K_color).T

    if fill == "nearest":
        cols = [np.rint(uc).astype(np.int64)]
        rows = [np.rint(vc).astype(np.int64)]
    else:
        u0, v0 = np.floor(uc).astype(np.int64), np.floor(vc).astype(np.int64)
        cols = [u0, u0 + 1, u0, u0 + 1]
        rows = [v0, v0, v0 + 1, v0 + 1]
    cols, rows = np.concatenate(cols), np.concatenate(rows)
    zs = np.tile(zc, len(cols) // len(zc)) if len(zc) else zc
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    flat = rows[inside] * width + cols[inside]
    zbuf = np.full(width * height, np.inf)
    np.minimum.at(zbuf, flat, zs[inside])
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(height, width).astype(np.float32)


def depth_agreement(
    K_a: np.ndarray,
    R_a: np.ndarray,
    t_a: np.ndarray,
    depth_a: np.ndarray,
    K_b: np.ndarray,
    R_b: np.ndarray,
    t_b: np.ndarray,
    depth_b: np.ndarray,
) -> dict:
    """Lift frame a's depth with its pose, project into frame b and compare with b's depth there.

    Returns {"median_rel": median |z_pred - z_b| / z_b, "within_2pct": fraction, "num": pixels compared}
    (nearest pixel in b; pixels where b has no depth are skipped). Poses are world-to-camera."""
    v, u = np.nonzero(depth_a > 0)
    z = depth_a[v, u].astype(np.float64)
    X = unproject_pixels(np.stack([u, v], axis=1), K_a) * z[:, None]
    Xb = ((X - t_a) @ R_a) @ R_b.T + t_b
    zb = Xb[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub, vb = np.rint(project_points(Xb, K_b)).T
    h, w = depth_b.shape
    ok = (zb > 0) & (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    ref = depth_b[vb[ok].astype(np.int64), ub[ok].astype(np.int64)]
    pred = zb[ok][ref > 0]
    ref = ref[ref > 0]
    if len(ref) == 0:
        return {"median_rel": float("nan"), "within_2pct": 0.0, "num": 0}
    rel = np.abs(pred - ref) / ref
    return {"median_rel": float(np.median(rel)), "within_2pct": float(np.mean(rel < 0.02)), "num": int(len(ref))}
