"""Image retrieval, torch-free: global descriptors from an exported `retrieval` graph, cosine top-K
search over a map's stored descriptors and an optional pose-prior mask (a map's descriptor set is filled by
map packing: `imloc.maps.describe`).

The resolution policy comes from the model's manifest entry (`config.resize`):
`{"mode": "longest_side", "size": S, "multiple": M}` scales the longest side to S and rounds each side to
a multiple of M; `{"mode": "fixed", "size": [W, H]}` resizes to W x H whatever the aspect.
Map images are stored resized (often square); `describe(image, original_size=(w, h))` sizes them as the
original image would have been, so queries and map images are described at the same geometry.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from imloc.core.errors import InputError, ModelError
from imloc.runtime.images import resize_image, to_rgb8, to_tensor
from imloc.runtime.manifest import read_manifest
from imloc.runtime.sessions import PROVIDERS, OnnxModel


def policy_size(policy: dict, width: int, height: int) -> tuple[int, int]:
    """(width, height) a `width x height` image is resized to under the resize policy."""
    mode = policy.get("mode")
    multiple = max(1, int(policy.get("multiple", 1)))
    if mode == "fixed":
        w, h = (int(v) for v in policy["size"])
    elif mode == "longest_side":
        scale = float(policy["size"]) / max(width, height)
        w, h = width * scale, height * scale
    else:
        raise ModelError(f"unknown retrieval resize mode {mode!r} (expected 'longest_side' or 'fixed')")
    return max(multiple, round(w / multiple) * multiple), max(multiple, round(h / multiple) * multiple)


def retrieval_models(manifest: dict) -> list[str]:
    return sorted(n for n, e in manifest["models"].items() if e.get("kind") == "retrieval")


def default_retrieval_name(manifest: dict) -> str:
    """`defaults.retrieval` of the manifest, else the retrieval entry marked `config.default`, else the only one."""
    names = retrieval_models(manifest)
    chosen = (manifest.get("defaults") or {}).get("retrieval")
    if chosen is None:
        marked = [n for n in names if manifest["models"][n].get("config", {}).get("default")]
        chosen = marked[0] if len(marked) == 1 else (names[0] if len(names) == 1 else None)
    if chosen is None:
        what = f"several ({', '.join(names)}) and none is the default" if names else "none"
        raise ModelError(f"models folder has {what} retrieval model; name one explicitly")
    if chosen not in names:
        raise ModelError(f"default retrieval model {chosen!r} is not a retrieval model of the manifest")
    return chosen


def _device(providers) -> str:
    """`providers`: None/"auto", a device name ("cpu", "cuda", ...), or an ONNX Runtime provider list."""
    if providers is None:
        return "auto"
    if isinstance(providers, str):
        return providers
    first = list(providers)[0]
    return next((k for k, v in PROVIDERS.items() if v == first), first)


class Retriever:
    """A retrieval graph of a models folder: `describe(image) -> float32 [D]` (L2-normalised)."""

    def __init__(self, models_dir: str | os.PathLike, name: str | None = None, providers=None, threads: int = 0):
        manifest = read_manifest(models_dir)
        self.name = name or default_retrieval_name(manifest)
        spec = manifest["models"].get(self.name)
        if spec is None:
            raise ModelError(f"models folder {models_dir} has no model {self.name!r}; "
                             f"retrieval models: {', '.join(retrieval_models(manifest)) or 'none'}")
        if spec.get("kind") != "retrieval":
            raise ModelError(f"model {self.name!r} is a {spec.get('kind')!r} model, not a retrieval model")
        self.spec = spec
        config = spec.get("config", {})
        if "resize" not in config or "descriptor_dim" not in config:
            raise ModelError(f"manifest entry of {self.name!r} lacks config.resize or config.descriptor_dim")
        self.policy = config["resize"]
        self.dim = int(config["descriptor_dim"])
        self.model = OnnxModel(Path(models_dir) / spec["file"], name=self.name, spec=spec,
                               device=_device(providers), threads=threads)

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        return policy_size(self.policy, width, height)

    def describe(self, image: np.ndarray, original_size: tuple[int, int] | None = None) -> np.ndarray:
        """uint8 RGB H x W x 3 -> float32 [D]. `original_size` (w, h): the size the image was taken at,
        when it is stored resized (map images); the network input then follows the original aspect."""
        image = to_rgb8(image, "retrieval image")
        h, w = image.shape[:2]
        w, h = self.input_size(*(original_size or (w, h)))
        out = self.model(image=to_tensor(resize_image(image, w, h)))["descriptor"]
        if out.shape != (1, self.dim):
            raise ModelError(f"model {self.name!r} returned a descriptor of shape {out.shape}, "
                             f"the manifest says [1, {self.dim}]")
        return out[0].astype(np.float32)


def pose_prior_mask(centers: np.ndarray, position: np.ndarray, radius: float) -> np.ndarray:
    """Boolean [N]: map images whose camera centre (`centers` [N, 3], world) lies within `radius` of `position`."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    position = np.asarray(position, dtype=np.float64).reshape(3)
    if not np.isfinite(position).all() or not (radius > 0):
        raise InputError(f"pose prior needs a finite position and a positive radius, got {position}, {radius}")
    return np.linalg.norm(centers - position, axis=1) <= radius


def retrieve(
    query_desc: np.ndarray, map_descs: np.ndarray, k: int, candidates: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Top-`k` map images by cosine similarity, best first: (indices int64 [k'], scores float32 [k']).

    `candidates` (bool [N]) restricts the search (a pose prior); k' = min(k, number of candidates).
    Descriptors are re-normalised here, so fp16-stored map descriptors score exactly as cosines.
    """
    q = np.asarray(query_desc, dtype=np.float32).reshape(-1)
    m = np.asarray(map_descs, dtype=np.float32)
    if m.ndim != 2 or m.shape[1] != q.shape[0]:
        raise InputError(f"query descriptor has {q.shape[0]} dims but map descriptors are {m.shape}: "
                         "were they computed with the same retrieval model?")
    if k < 1:
        raise InputError(f"k must be at least 1, got {k}")
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    m = m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    scores = m @ q
    index = np.arange(len(m))
    if candidates is not None:
        candidates = np.asarray(candidates, dtype=bool).reshape(-1)
        if candidates.shape[0] != len(m):
            raise InputError(f"candidates mask has {candidates.shape[0]} entries for {len(m)} map images")
        index, scores = index[candidates], scores[candidates]
    k = min(k, len(index))
    top = np.argpartition(-scores, k - 1)[:k] if k < len(index) else np.arange(len(index))
    top = top[np.argsort(-scores[top], kind="stable")]
    return index[top].astype(np.int64), scores[top].astype(np.float32)
