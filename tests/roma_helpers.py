"""Helpers shared by the RoMa export tests: random state dicts of the real architectures, real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch


def random_state(model: torch.nn.Module, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict of `model`'s architecture with random weights (fan-in scaled) and plausible BatchNorm
    statistics, standing in for the official checkpoints (not available here)."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, value in model.state_dict().items():
        if key.endswith("running_var"):
            state[key] = 0.5 + torch.rand(value.shape, generator=gen)
        elif key.endswith("running_mean"):
            state[key] = 0.1 * torch.randn(value.shape, generator=gen)
        elif value.is_floating_point():
            fan_in = value[0].numel() if value.dim() > 1 else 1
            state[key] = torch.randn(value.shape, generator=gen) / max(fan_in, 1) ** 0.5
        else:
            state[key] = value.clone()
    return state


def load_frames(root: Path, stems: list[str], size: tuple[int, int]) -> np.ndarray:
    """7-Scenes colour frames as float32 [N, 3, h, w] RGB in [0, 1] (area-resized)."""
    h, w = size
    images = []
    for stem in stems:
        bgr = cv2.imread(str(root / "frames" / f"{stem}.color.jpg"))
        if bgr is None:
            raise FileNotFoundError(root / "frames" / f"{stem}.color.jpg")
        interp = cv2.INTER_AREA if w <= bgr.shape[1] else cv2.INTER_CUBIC
        rgb = cv2.resize(bgr, (w, h), interpolation=interp)[:, :, ::-1]
        images.append(np.clip(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0, 0, 1))
    return np.stack(images)
