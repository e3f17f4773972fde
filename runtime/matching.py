"""Query-to-map matching behind one interface (`Matcher`), for sparse and dense ONNX pipelines.

`build_matcher(name, load, maps, conf)` is the one way to get a matcher: it picks the class for the pipeline
`name`, validates `conf` strictly against that class's `default_conf` before any model is loaded, then loads the
models through `load(model_name)`. Every matcher answers the same calls: `extract_query(image) -> dict`,
`match_many(query, indices, images=None) -> list[Matches]` (a batch of map images; map-side features or tensors
are cached inside), `is_cached(index)`, `prefetch(indices)`, `warm_up(indices)` and `cache_bytes()`.

Every pipeline returns `Matches`: query pixels `[M, 2]` (in the query image as given), map pixels
`[M, 2]` (in the stored map image's pixel grid), confidences `[M]`, and `on_map_grid [M]` (True where
the map position is a pixel of the map grid: dense map->query matches, which read depth directly).

- `SparseMatcher`: extractor (XFeat, DISK) + matcher graph (LighterGlue, LightGlue) or mutual nearest
  neighbours in numpy. Both images go to the extractor at the same working size (`max_size`, by default the
  map images' longest original side, whatever the query's size); a map image stored smaller than that is
  upsampled first. Map-side features are cached per map image (thread-safe), so one warm-up serves all queries.
- `DenseMatcher`: RoMa-style warp + certainty for the query against a batch of map images; matches with
  certainty >= `min_certainty`, both directions when the graph has `warp_rev`.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import final

import numpy as np
from imloc.core.config import merge_conf
from imloc.core.errors import InputError, ModelError
from imloc.runtime import feature_store
from imloc.runtime.images import resize_image, to_tensor
from imloc.runtime.models import OnnxModel


@dataclass
class Matches:
    query_xy: np.ndarray  # [M, 2] float32, query pixels
    map_xy: np.ndarray  # [M, 2] float32, pixels of the stored map RGB image
    confidence: np.ndarray  # [M] float32 in [0, 1]
    on_map_grid: np.ndarray = field(default=None)  # [M] bool, map position lies on the map pixel grid

    def __post_init__(self):
        if self.on_map_grid is None:
            self.on_map_grid = np.zeros(len(self.query_xy), dtype=bool)

    def __len__(self) -> int:
        return len(self.query_xy)

    @staticmethod
    def empty() -> Matches:
        z = np.zeros((0, 2), np.float32)
        return Matches(z, z.copy(), np.zeros(0, np.float32), np.zeros(0, bool))


# Map images are matched at most this much larger than their stored RGB (and never larger than the photo): a map image
# upsampled further has no detail the query could match, and a photo kept larger only costs time and holds its
# pixel thresholds to finer pixels than the map's features have. Its measurement: docs/RESULTS.md "Working size".
MAX_UPSAMPLING = 1.83


def working_side_cap(stored_side: int, multiple: int = 32) -> int:
    """MAX_UPSAMPLING x a stored image side, rounded to `multiple`: the most any image is worked at for a map whose
    RGB is stored at `stored_side` (map building triangulates its depth at this size too)."""
    return max(multiple, int(round(stored_side * MAX_UPSAMPLING / multiple)) * multiple)


def working_side(original_side: int, stored_side: int, multiple: int = 32) -> int:
    """Longest side a map image stored at `stored_side` (taken at `original_side`) and the queries matched against
    it are worked at: the original, or `working_side_cap(stored_side)` when that is smaller."""
    return int(min(original_side, working_side_cap(stored_side, multiple)))


def working_size(width: int, height: int, max_size: int | None, multiple: int = 1) -> tuple[int, int]:
    """(w, h) with the longest side `max_size` (None: unchanged), aspect kept, rounded to `multiple`."""
    scale = 1.0 if not max_size else max_size / max(width, height)
    w = max(multiple, int(round(width * scale / multiple)) * multiple)
    h = max(multiple, int(round(height * scale / multiple)) * multiple)
    return w, h


def rescale_xy(xy: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """Pixel positions from an image of size `src_wh` to the same image resized to `dst_wh` (centre convention)."""
    s = np.array([dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]], dtype=np.float64)
    return ((np.asarray(xy, np.float64) + 0.5) * s - 0.5).astype(np.float32)


class MapImageSource:
    """Thread-safe lazy access to a map's RGB images, so matchers never touch the reader directly."""

    def __init__(self, reader):
        self.reader = reader
        self._lock = threading.Lock()
        self._depth: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.reader.images)

    def size(self, index: int) -> tuple[int, int]:
        """(w, h) of the stored RGB image."""
        return tuple(self.reader.images[index].rgb_size)

    def original_size(self, index: int) -> tuple[int, int]:
        """(w, h) the map image was taken at: its aspect, even when stored square."""
        cam = self.reader.images[index].camera
        return cam.width, cam.height

    def rgb(self, index: int) -> np.ndarray:
        with self._lock:  # one file handle behind the reader: serialize reads
            return self.reader.rgb(index)

    def check_rgb(self, index: int) -> None:
        """MapFormatError when the stored RGB fails its checksum (checked without decoding it)."""
        with self._lock:
            self.reader.rgb_bytes(index)

    def rgb_digest(self, index: int) -> bytes | None:
        """The stored RGB's blob digest (what map-side features depend on; `feature_store`)."""
        with self._lock:
            return self.reader.rgb_digest(index)

    def depth(self, index: int) -> np.ndarray:
        """Decoded depth, cached: small (micro 70x70 float32 = 20 KB) and needed by every query."""
        with self._lock:
            if index not in self._depth:
                raw = self.reader.depth(index)  # None: a map image without depth (it cannot be lifted)
                self._depth[index] = None if raw is None else np.asarray(raw, dtype=np.float32)
            return self._depth[index]

    def depth_cache_bytes(self) -> int:
        with self._lock:
            return sum(d.nbytes for d in self._depth.values() if d is not None)


class FrameImageSource:
    """The `MapImageSource` interface over dataset frames (RGB at each frame's own resolution), for map
    building and the baselines, which match frames before (or without) any map file."""

    def __init__(self, frames):
        self.frames = list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def size(self, index: int) -> tuple[int, int]:
        cam = self.frames[index].camera
        return cam.width, cam.height

    original_size = size

    def rgb(self, index: int) -> np.ndarray:
        return self.frames[index].load_image()


class Matcher(ABC):
    """The interface every matching pipeline implements. `maps`: a `MapImageSource` (or `FrameImageSource`)."""

    default_conf: dict = {}
    dense = False  # True: matches come from a warp over the map image (no keypoints to keep)

    @abstractmethod
    def extract_query(self, image: np.ndarray) -> dict:
        """Query-side input of `match_many` from an RGB uint8 image [H, W, 3]."""

    @abstractmethod
    def match_many(self, query: dict, indices: list[int], images: dict[int, np.ndarray] | None = None) -> list[Matches]:
        """Matches of `query` against map images `indices`, in that order. `images`: map RGB already decoded
        (by `prefetch`), by index; any other image is read from the map source when its features are not cached."""

    @abstractmethod
    def is_cached(self, index: int) -> bool:
        """Whether map image `index` needs no RGB decode for the next query (its features or tensor are cached)."""

    @abstractmethod
    def cache_bytes(self) -> int:
        """Bytes held by the map-side cache."""

    @abstractmethod
    def warm_up(self, indices: list[int]) -> None:
        """Compute the map-side features (or tensors) of `indices` now, under the key every query uses."""

    @property
    @abstractmethod
    def working_side(self) -> int:
        """Longest side of the query image as the pipeline works on it (its pixel thresholds hold there)."""

    @abstractmethod
    def query_size(self, width: int, height: int) -> tuple[int, int]:
        """(w, h) a query of `width` x `height` is brought to before `extract_query` (`Localizer.prepare`)."""

    def prefetch(self, indices: list[int]) -> dict[int, np.ndarray]:
        """Decoded RGB of the map images in `indices` that `match_many` will need (those not cached)."""
        return {i: self.maps.rgb(i) for i in indices if not self.is_cached(i)}

    @final
    def match(self, query: dict, index: int, image: np.ndarray | None = None) -> Matches:
        """`match_many` for one map image."""
        return self.match_many(query, [index], None if image is None else {index: image})[0]


class SparseMatcher(Matcher):
    """Extractor + matcher graph (or mutual nearest neighbours), one map image at a time."""

    default_conf = {
        # working size (longest side) of both images; None: from the map (`working_side` of each image's original and
        # stored sides, the largest over the map), so map features are extracted once whatever size the queries have
        "max_size": None,
        "size_multiple": None,  # sides divisible by this; None: the extractor's manifest config (XFeat 32, DISK 16)
        "min_score": 0.1,  # matcher confidence threshold (LightGlue's filter_threshold)
        # mutual-nearest-neighbour matcher only: XFeat's default threshold, and a stricter one used for a pair when
        # at least `min_strict_matches` pass it. The strict one drops ambiguous mutual matches that pass the 8 px
        # inlier test and pull the refined pose (7-Scenes full map s25 1.52 -> 1.30 cm, s50 1.84 -> 1.74, s10 0.68
        # -> 0.66; docs/RESULTS.md "Matcher threshold"), but alone it starves wide-baseline pairs (nano s50 recall
        # 0.57 -> 0.37), which keep the loose threshold
        "min_cossim": 0.82,
        "strict_cossim": 0.9,  # None: off
        "min_strict_matches": 200,
        "max_keypoints": None,  # keep the best N keypoints per image (matcher cost grows with N0 * N1)
        "cache_map_features": True,
        # map-side features also kept on disk across processes (runtime.feature_store; IMLOC_FEATURE_CACHE)
        "persist_map_features": True,
    }

    def __init__(self, extractor: OnnxModel, matcher: OnnxModel | None, maps: MapImageSource, conf: dict | None = None):
        self.conf = merge_conf(self.default_conf, conf, "matching", name="matching")
        self.extractor, self.matcher, self.maps = extractor, matcher, maps
        self._fixed_hw = _fixed_image_size(extractor)
        self._multiple = int(self.conf["size_multiple"] or extractor.spec.get("config", {}).get("size_multiple", 32))
        self._cache: dict[int, dict] = {}
        self._cache_lock = threading.Lock()
        self._map_max_size: int | None = None
        folder = feature_store.default_folder() if self.conf["persist_map_features"] else None
        # only map images with a digest of their stored RGB (maps, not dataset frames) can be looked up on disk
        self._store = feature_store.FeatureStore(folder) if folder and hasattr(maps, "rgb_digest") else None
        self._feature_names: set[str] | None = None
        self._extractor_id = (extractor.spec.get("sha256"), extractor.spec.get("file"))  # what the features come from

    @property
    def working_max_size(self) -> int:
        """Longest side both images are extracted at: `max_size`, or the largest `working_side` over the map images
        (their original and stored sides)."""
        if self.conf["max_size"]:
            return int(self.conf["max_size"])
        if self._map_max_size is None:  # a benign race: every thread computes the same value
            self._map_max_size = max(working_side(max(self.maps.original_size(i)), max(self.maps.size(i)),
                                                  self._multiple) for i in range(len(self.maps)))
        return self._map_max_size

    @property
    def working_side(self) -> int:
        return max(self._fixed_hw) if self._fixed_hw is not None else self.working_max_size

    def query_size(self, width: int, height: int) -> tuple[int, int]:
        return self._target_size(width, height, self.working_max_size)

    # -- features --------------------------------------------------------------------------------------
    def _target_size(self, width: int, height: int, max_size: int | None) -> tuple[int, int]:
        if self._fixed_hw is not None:
            return self._fixed_hw[1], self._fixed_hw[0]
        return working_size(width, height, max_size, self._multiple)

    def _extract(self, image: np.ndarray, wh: tuple[int, int]) -> dict:
        h, w = image.shape[:2]
        resized = resize_image(image, *wh)
        out = self.extractor(image=to_tensor(resized))
        kpts, scores, desc = out["keypoints"][0], out["scores"][0], out["descriptors"][0]
        if self.conf["max_keypoints"] and len(scores) > self.conf["max_keypoints"]:
            best = np.sort(np.argsort(-scores, kind="stable")[: self.conf["max_keypoints"]])
            kpts, scores, desc = kpts[best], scores[best], desc[best]
        keep = scores > 0  # padding keypoints of the fixed-K graph have score 0
        return {
            "keypoints_work": kpts.astype(np.float32),  # as the matcher sees them
            "keypoints": rescale_xy(kpts, wh, (w, h)),  # in the original image
            "descriptors": desc.astype(np.float32),
            "valid": keep,
            "size": np.array([wh], dtype=np.float32),
        }

    def extract_query(self, image: np.ndarray) -> dict:
        h, w = image.shape[:2]
        max_size = self.working_max_size
        return self._extract(image, self._target_size(w, h, max_size)) | {"max_size": max_size}

    def map_features(self, index: int, max_size: int, image: np.ndarray | None = None) -> dict:
        """Features of map image `index` at working size `max_size` (cached per image and size)."""
        key = (index, max_size)
        with self._cache_lock:
            feats = self._cache.get(key)
        if feats is not None:
            return feats
        wh = self._target_size(*self.maps.original_size(index), max_size)
        store_key = self._store_key(index, wh) if self._store is not None else None
        feats = self._store.load(store_key, self._feature_names) if store_key else None
        if feats is None:
            feats = self._extract(self.maps.rgb(index) if image is None else image, wh)
            if store_key:
                self._store.save(store_key, feats)
        self._feature_names = set(feats)
        if self.conf["cache_map_features"]:
            with self._cache_lock:
                self._cache[key] = feats
        return feats

    def _store_key(self, index: int, wh: tuple[int, int]) -> str | None:
        """File name of map image `index`'s features at size `wh`: its stored RGB, the extractor graph, the size and
        the options that shape the features (None: the source has no digest for it)."""
        digest = self.maps.rgb_digest(index)
        if digest is None:
            return None
        return feature_store.feature_key(type(self).__name__, digest, *self._extractor_id, wh,
                                         self.conf["max_keypoints"])

    def is_cached(self, index: int) -> bool:
        key = (index, self.working_max_size)  # the size every query is extracted at
        with self._cache_lock:
            return key in self._cache

    def cache_bytes(self) -> int:
        with self._cache_lock:
            return sum(sum(v.nbytes for v in f.values() if isinstance(v, np.ndarray)) for f in self._cache.values())

    def warm_up(self, indices: list[int]) -> None:
        for i in indices:
            self.map_features(i, self.working_max_size)

    # -- matching --------------------------------------------------------------------------------------
    def match_many(self, query: dict, indices: list[int], images: dict[int, np.ndarray] | None = None) -> list[Matches]:
        images = images or {}
        return [self._match_pair(query, self.map_features(i, query["max_size"], images.get(i))) for i in indices]

    def _match_pair(self, query: dict, ref: dict) -> Matches:
        """Matches between query features and one map image's features (dicts of `_extract`)."""
        if self.matcher is None:
            i0, i1, conf = _mutual_nn(query, ref, self.conf["min_cossim"])
            strict = self.conf["strict_cossim"]
            if strict is not None and (conf >= strict).sum() >= self.conf["min_strict_matches"]:
                keep = conf >= strict
                i0, i1, conf = i0[keep], i1[keep], conf[keep]
        else:
            out = self.matcher(
                kpts0=query["keypoints_work"][None], kpts1=ref["keypoints_work"][None],
                desc0=query["descriptors"][None], desc1=ref["descriptors"][None],
                size0=query["size"], size1=ref["size"],
            )
            m0, s0 = out["matches0"][0], out["mscores0"][0]
            i0 = np.nonzero((m0 >= 0) & (s0 >= self.conf["min_score"]))[0]
            i1 = m0[i0].astype(np.intp)
            ok = query["valid"][i0] & ref["valid"][i1]
            i0, i1, conf = i0[ok], i1[ok], s0[i0[ok]]
        return Matches(query["keypoints"][i0], ref["keypoints"][i1], np.clip(conf, 0, 1).astype(np.float32))


class XFeatStarMatcher(SparseMatcher):
    """XFeat* (semi-dense): `xfeat_dense` features (coarse keypoints, raw descriptors, scales) and the
    `xfeat_dense_match` graph (mutual NN + refinement MLP). The query is image 0, so its keypoints are the
    refined ones; map keypoints stay on the coarse grid of the (upsampled) map image."""

    def _extract(self, image: np.ndarray, wh: tuple[int, int]) -> dict:
        h, w = image.shape[:2]
        out = self.extractor(image=to_tensor(resize_image(image, *wh)))
        return {
            "keypoints_work": out["keypoints"][0].astype(np.float32),
            "keypoints": rescale_xy(out["keypoints"][0], wh, (w, h)),
            "descriptors": out["descriptors"][0].astype(np.float32),
            "scales": out["scales"][0].astype(np.float32),
            "wh": np.array(wh),
            "orig_wh": np.array((w, h)),
        }

    def _match_pair(self, query: dict, ref: dict) -> Matches:
        out = self.matcher(kpts0=query["keypoints_work"][None], desc0=query["descriptors"][None],
                           desc1=ref["descriptors"][None], scales0=query["scales"][None])
        m0, s0, refined = out["matches0"][0], out["mscores0"][0], out["kpts0_refined"][0]
        i0 = np.nonzero((m0 >= 0) & (s0 > 0))[0]
        q_xy = rescale_xy(refined[i0], tuple(query["wh"]), tuple(query["orig_wh"]))
        return Matches(q_xy, ref["keypoints"][m0[i0].astype(np.intp)], np.clip(s0[i0], 0, 1).astype(np.float32))


def _mutual_nn(q: dict, r: dict, min_cossim: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    qi, ri = np.nonzero(q["valid"])[0], np.nonzero(r["valid"])[0]
    if len(qi) == 0 or len(ri) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.float32)
    sim = q["descriptors"][qi] @ r["descriptors"][ri].T
    nn01 = sim.argmax(1)
    best = sim[np.arange(len(qi)), nn01]
    # mutual: the row's best is also its column's best. max(axis=0) accumulates contiguous rows, ~6x faster
    # than argmax(axis=0), which walks the columns with a stride
    ok = (best >= sim.max(0)[nn01]) & (best >= min_cossim)
    return qi[ok], ri[nn01[ok]], best[ok].astype(np.float32)


def _fixed_image_size(model: OnnxModel, input_name: str | None = None) -> tuple[int, int] | None:
    """(H, W) when the graph's image input has fixed spatial axes, else None."""
    name = input_name or next(iter(model.inputs))
    shape = model.input_shape(name)
    if len(shape) == 4 and isinstance(shape[2], int) and isinstance(shape[3], int) and shape[2] > 0:
        return shape[2], shape[3]
    return None


class DenseMatcher(Matcher):
    """RoMa-style dense matcher graph: `query [1,3,H,W]`, `refs [B,3,H,W]` -> warp + certainty."""

    dense = True

    default_conf = {
        "resolution": None,  # (H, W) fed to the graph when its input is dynamic; fixed graphs use theirs
        "min_certainty": 0.05,
        "max_matches": 10000,  # per map image and direction, sampled by certainty (seeded)
        "bidirectional": True,
        "batch_size": 5,
        "seed": 0,
    }

    def __init__(self, model: OnnxModel, maps: MapImageSource, conf: dict | None = None):
        self.conf = merge_conf(self.default_conf, conf, "matching", name="matching")
        self.model, self.maps = model, maps
        hw = _fixed_image_size(model, "query") or self.conf["resolution"] or model.spec.get("resolution")
        if hw is None:
            raise ModelError(f"dense matcher {model.name}: no fixed input size and no resolution configured")
        self.hw = (int(hw[0]), int(hw[1]))
        self.bidirectional = self.conf["bidirectional"] and "warp_rev" in model.output_names
        self._cache: dict[int, np.ndarray] = {}
        self._cache_lock = threading.Lock()

    @property
    def working_side(self) -> int:
        return max(self.hw)

    def query_size(self, width: int, height: int) -> tuple[int, int]:
        return working_size(width, height, self.working_side)  # aspect kept; the graph's own resize comes after

    def extract_query(self, image: np.ndarray) -> dict:
        return {"tensor": to_tensor(resize_image(image, self.hw[1], self.hw[0])), "wh": image.shape[1::-1]}

    def _ref_tensor(self, index: int, image: np.ndarray | None) -> np.ndarray:
        with self._cache_lock:
            t = self._cache.get(index)
        if t is None:
            image = self.maps.rgb(index) if image is None else image
            t = to_tensor(resize_image(image, self.hw[1], self.hw[0]))
            with self._cache_lock:
                self._cache[index] = t
        return t

    def is_cached(self, index: int) -> bool:
        with self._cache_lock:
            return index in self._cache

    def cache_bytes(self) -> int:
        with self._cache_lock:
            return sum(t.nbytes for t in self._cache.values())

    def warm_up(self, indices: list[int]) -> None:
        for i in indices:
            self._ref_tensor(i, None)

    def match_many(self, query: dict, indices: list[int], images: dict[int, np.ndarray] | None = None) -> list[Matches]:
        """Matches of the query against each map image in `indices` (graph runs in batches)."""
        images = images or {}
        results = []
        bs = max(1, int(self.conf["batch_size"]))
        for start in range(0, len(indices), bs):
            chunk = indices[start:start + bs]
            refs = np.concatenate([self._ref_tensor(i, images.get(i)) for i in chunk])
            out = self.model(query=query["tensor"], refs=refs)
            for b, index in enumerate(chunk):
                results.append(self._sample(out, b, query["wh"], self.maps.size(index)))
        return results

    def _sample(self, out: dict, b: int, query_wh, map_wh) -> Matches:
        rng = np.random.default_rng(self.conf["seed"])
        parts = [self._sample_direction(out["warp"][b], out["certainty"][b], query_wh, map_wh, rng, False)]
        if self.bidirectional:
            parts.append(
                self._sample_direction(out["warp_rev"][b], out["certainty_rev"][b], query_wh, map_wh, rng, True))
        return Matches(*[np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("query_xy", "map_xy", "confidence", "on_map_grid")])

    def _sample_direction(self, warp, certainty, query_wh, map_wh, rng, reverse: bool) -> Matches:
        cert = certainty.reshape(-1)
        idx = np.nonzero(cert >= self.conf["min_certainty"])[0]
        if len(idx) > self.conf["max_matches"]:
            p = cert[idx] / cert[idx].sum()
            idx = np.sort(rng.choice(idx, self.conf["max_matches"], replace=False, p=p))
        w = warp.reshape(-1, 4)[idx].astype(np.float64)
        # normalised [-1, 1] with -1 at the left edge of pixel 0 -> pixel centres at integers
        q = (w[:, :2] + 1) * 0.5 * np.asarray(query_wh) - 0.5
        m = (w[:, 2:] + 1) * 0.5 * np.asarray(map_wh) - 0.5
        on_grid = np.full(len(idx), reverse and tuple(certainty.shape[::-1]) == tuple(map_wh))
        return Matches(q.astype(np.float32), m.astype(np.float32), cert[idx].astype(np.float32), on_grid)


PIPELINES = {
    # name: (extractor model, matcher model or None for mutual nearest neighbours)
    "xfeat+lighterglue": ("xfeat", "lighterglue"),
    "disk+lightglue": ("disk", "lightglue"),
    # upstream's early exit and point pruning (runtime.lightglue_adaptive): the same matches as adaptive torch
    "xfeat+lighterglue_adaptive": ("xfeat", "lighterglue_adaptive"),
    "disk+lightglue_adaptive": ("disk", "lightglue_adaptive"),
    "xfeat+mnn": ("xfeat", None),
    "xfeat*": ("xfeat_dense", "xfeat_dense_match"),  # semi-dense XFeat: dense extractor + MNN-and-refine graph
}
DENSE_PIPELINES = {"roma": "roma", "tiny_roma": "tiny_roma"}


def pipeline_models(name: str) -> list[str]:
    """The graphs matcher pipeline `name` runs (manifest names); InputError for an unknown pipeline."""
    if name in DENSE_PIPELINES:
        return [DENSE_PIPELINES[name]]
    if name in PIPELINES:
        return [m for m in PIPELINES[name] if m]
    raise InputError(f"unknown matcher {name!r}; known: {', '.join([*PIPELINES, *DENSE_PIPELINES])}")


def matcher_class(name: str) -> type[Matcher]:
    """The `Matcher` class of pipeline `name` (its `default_conf` and `dense` flag). ModelError if unknown."""
    if name in DENSE_PIPELINES:
        return DenseMatcher
    if name not in PIPELINES:
        raise ModelError(f"unknown matcher {name!r}; known: {', '.join([*PIPELINES, *DENSE_PIPELINES])}")
    return XFeatStarMatcher if name == "xfeat*" else SparseMatcher


def build_matcher(name: str, load, maps, conf: dict | None = None, where: str = "matching") -> Matcher:
    """Matcher pipeline `name` over `maps`, with models from `load(model_name) -> OnnxModel`. `conf` is merged
    strictly with the class's `default_conf` first (an unknown or mistyped option is an InputError naming
    `where.key` before any model is loaded)."""
    cls = matcher_class(name)
    conf = merge_conf(cls.default_conf, conf, where, name=f"{name} matcher")
    if cls is DenseMatcher:
        return DenseMatcher(load(DENSE_PIPELINES[name]), maps, conf)
    ext, mat = PIPELINES[name]
    return cls(load(ext), load(mat) if mat else None, maps, conf)
