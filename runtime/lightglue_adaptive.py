"""Adaptive LightGlue / LighterGlue on ONNX Runtime: upstream's early exit and point pruning in numpy.

The graphs come from `imloc export lightglue_adaptive` (or `lighterglue_adaptive`): an encoder, one graph per
layer and one assignment head per layer (`imloc.export.models.lightglue_adaptive`). The loop below takes the
decisions the upstream LightGlue `_forward` takes (cvg/LightGlue, kornia), in float32 like torch:
- after layer i < n-1, stop if 1 - #(token confidence < t_i) / (M + N) > depth_confidence, with
  t_i = clip(0.8 + 0.1 exp(-4 i / n), 0, 1) and M, N the ORIGINAL keypoint counts (depth_confidence <= 0: never);
- otherwise, on each image with more than `pruning_min_kpts` points (-1 on CPU: always), keep the points whose
  matchability > 1 - width_confidence or whose token confidence <= t_i (the latter only with early exit on);
- the assignment head of the layer the loop ended at runs on the kept points; indices map back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from imloc.core.errors import InputError, ModelError
from imloc.runtime.manifest import read_manifest
from imloc.runtime.sessions import OnnxModel


def confidence_threshold(layer_index: int, n_layers: int) -> np.float32:
    """Upstream's scaled token-confidence threshold of layer `layer_index` (as the float32 torch compares with)."""
    return np.float32(min(max(0.8 + 0.1 * np.exp(-4.0 * layer_index / n_layers), 0.0), 1.0))


class AdaptiveLightGlue:
    """Call with kpts0 [1,M,2], kpts1 [1,N,2] (pixels), desc0 [1,M,D], desc1 [1,N,D], size0, size1 [1,2] (w, h)
    -> {"matches0": [1,M] int64 (index into image 1, -1 = none), "mscores0": [1,M] float32}, in the original
    keypoint indexing (the fixed matcher's contract). `last_stats` describes the latest call: layers run,
    points per image given and after each pruning, whether it stopped early. `manifest`: the folder's manifest
    if the caller has read (and verified) it already."""

    def __init__(self, models_dir: str | os.PathLike, name: str = "lightglue_adaptive", device: str = "auto",
                 threads: int = 0, manifest: dict | None = None):
        self.models_dir = Path(models_dir)
        models = (manifest or read_manifest(models_dir))["models"]
        if name not in models:
            raise ModelError(f"models folder {models_dir} has no model {name!r}; it has: {', '.join(sorted(models))}")
        self.name = name
        self.spec = dict(models[name])
        conf = self.spec["config"]
        if "parts" not in conf or "adaptive" not in conf:
            raise ModelError(f"model {name!r} is not a multi-graph adaptive matcher (no parts/adaptive in its config)")
        missing = [p for p in conf["parts"] if p not in models]
        if missing:
            raise ModelError(f"model {name!r}: parts {missing[:3]} are missing from the manifest (re-export)")
        self.conf = conf
        self.n_layers = int(conf["n_layers"])
        adaptive = conf["adaptive"]
        self.depth_confidence = float(adaptive["depth_confidence"])
        self.width_confidence = float(adaptive["width_confidence"])
        self.pruning_min_kpts = int(adaptive["pruning_min_kpts"])
        self.thresholds = [confidence_threshold(i, self.n_layers) for i in range(self.n_layers)]
        parts = {models[p]["config"]["part"]: p for p in conf["parts"]}

        def part(suffix: str) -> OnnxModel:
            if suffix not in parts:
                raise ModelError(f"model {name!r} lacks its {suffix} graph (re-export)")
            entry = models[parts[suffix]]
            return OnnxModel(self.models_dir / entry["file"], name=parts[suffix], spec=entry, device=device,
                             threads=threads)

        self.encoder = part("encoder")
        self.layers = [part(f"layer{i}") for i in range(self.n_layers)]
        self.assign = [part(f"assign{i}") for i in range(self.n_layers)]
        self.providers = self.encoder.providers
        self.last_stats: dict = {}

    @property
    def device(self) -> str:
        return self.encoder.device

    def _check(self, kpts: np.ndarray, desc: np.ndarray, size: np.ndarray, which: int) -> int:
        kpts, desc, size = np.asarray(kpts), np.asarray(desc), np.asarray(size)
        d = self.conf["input_dim"]
        if kpts.ndim != 3 or kpts.shape[0] != 1 or kpts.shape[2] != 2:
            raise InputError(f"{self.name}: kpts{which} must be [1,K,2], got {list(kpts.shape)}")
        if desc.shape != (1, kpts.shape[1], d):
            raise InputError(f"{self.name}: desc{which} must be [1,{kpts.shape[1]},{d}], got {list(desc.shape)}")
        if size.shape != (1, 2) or not np.all(size > 0):
            raise InputError(f"{self.name}: size{which} must be [1,2] positive (width, height), got {size.tolist()}")
        if not (np.isfinite(kpts).all() and np.isfinite(desc).all()):
            raise InputError(f"{self.name}: kpts{which}/desc{which} hold NaN or inf")
        return int(kpts.shape[1])

    def _keep(self, token: np.ndarray | None, matchability: np.ndarray, i: int) -> np.ndarray:
        """Upstream get_pruning_mask: indices of the points that stay."""
        keep = matchability > np.float32(1 - self.width_confidence)
        if token is not None:  # low-confidence points are never pruned
            keep |= token <= self.thresholds[i]
        return np.flatnonzero(keep)

    def _stops(self, token0: np.ndarray, token1: np.ndarray, i: int, num_points: int) -> bool:
        """Upstream check_if_stop, in float32 as torch computes it."""
        unconfident = np.float32((token0 < self.thresholds[i]).sum() + (token1 < self.thresholds[i]).sum())
        ratio = np.float32(1.0) - unconfident / np.float32(num_points)
        return bool(ratio > np.float32(self.depth_confidence))

    def __call__(self, kpts0, kpts1, desc0, desc1, size0, size1) -> dict[str, np.ndarray]:
        m, n = self._check(kpts0, desc0, size0, 0), self._check(kpts1, desc1, size1, 1)
        matches0 = np.full((1, m), -1, np.int64)
        mscores0 = np.zeros((1, m), np.float32)
        stats = {"layers": 0, "stopped_early": False, "points0": [m], "points1": [n]}
        self.last_stats = stats  # one dict per call: concurrent calls never mix their figures
        if m == 0 or n == 0:
            return {"matches0": matches0, "mscores0": mscores0}
        e0 = self.encoder(kpts=kpts0, size=size0, desc=desc0)
        e1 = self.encoder(kpts=kpts1, size=size1, desc=desc1)
        d0, cos0, sin0 = e0["proj_desc"], e0["cos"], e0["sin"]
        d1, cos1, sin1 = e1["proj_desc"], e1["cos"], e1["sin"]
        ind0, ind1 = np.arange(m), np.arange(n)
        early_stop, prune = self.depth_confidence > 0, self.width_confidence > 0
        i = 0
        for i in range(self.n_layers):
            if d0.shape[1] == 0 or d1.shape[1] == 0:
                break
            out = self.layers[i](desc0=d0, desc1=d1, cos0=cos0, sin0=sin0, cos1=cos1, sin1=sin1)
            d0, d1 = out["new_desc0"], out["new_desc1"]
            stats["layers"] = i + 1
            if i == self.n_layers - 1:
                continue  # no decision after the last layer
            token0 = token1 = None
            if early_stop:
                token0, token1 = out["conf0"][0], out["conf1"][0]
                if self._stops(token0, token1, i, m + n):
                    stats["stopped_early"] = True
                    break
            if prune and d0.shape[1] > self.pruning_min_kpts:
                keep = self._keep(token0, out["match0"][0], i)
                ind0, d0, cos0, sin0 = ind0[keep], d0[:, keep], cos0[:, :, keep], sin0[:, :, keep]
            if prune and d1.shape[1] > self.pruning_min_kpts:
                keep = self._keep(token1, out["match1"][0], i)
                ind1, d1, cos1, sin1 = ind1[keep], d1[:, keep], cos1[:, :, keep], sin1[:, :, keep]
            stats["points0"].append(int(d0.shape[1]))
            stats["points1"].append(int(d1.shape[1]))
        if d0.shape[1] == 0 or d1.shape[1] == 0:
            return {"matches0": matches0, "mscores0": mscores0}
        result = self.assign[i](desc0=d0, desc1=d1)
        pruned_m0, pruned_s0 = result["matches0"][0], result["mscores0"][0]
        matched = pruned_m0 > -1
        matches0[0, ind0[matched]] = ind1[pruned_m0[matched]]
        mscores0[0, ind0] = pruned_s0
        return {"matches0": matches0, "mscores0": mscores0}
