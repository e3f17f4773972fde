"""Map depth from RGB alone: covisible views -> matching -> 1-DoF triangulation -> the preset's depth grid.

`estimate_depths(frames, models_dir, ...)` runs per map image in a fork process pool (each worker opens
its own ONNX sessions, one thread each), with a tqdm bar; each image's result is written to
`work_dir/<settings key>/<image>.npz` as soon as it is done, so an interrupted run resumes without redoing
finished images. `triangulated_frames(...)` wraps frames so that `load_depth()` returns the estimate
(the `imloc pack --depth triangulate` hook).

Per image: the image is the "query" of the runtime matcher (sparse: extractor + matcher or mutual nearest
neighbours; dense: warp + certainty), matched to each covisible image; matches with confidence
>= `min_confidence` become observations of the image's keypoints (a keypoint's matches to several views are
linked by its exact position, which is the same array entry for every pair); `triangulation` gives each
keypoint's depth, `densify` writes them into the depth grid. Dense matchers run forward-only and unsampled,
so their query pixels are the same warp grid for every pair and link the same way.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_path
from imloc.core.config import merge_conf
from imloc.core.errors import InputError, ModelError
from imloc.core.geometry import Camera
from imloc.core.parallel import fork_pool_is_safe
from imloc.maps import codecs
from imloc.maps.depth import covisibility as covis_mod
from imloc.maps.depth import densify as densify_mod
from imloc.maps.depth import triangulation as tri_mod

CACHE_VERSION = 1

default_conf = {
    "matcher": "xfeat+mnn",  # runtime matching pipeline (see imloc.runtime.matching.PIPELINES)
    "matching": {},  # options of the matcher class; the confidence floor below is applied on top
    "min_confidence": 0.05,  # the method's certainty threshold
    "covisibility": dict(covis_mod.default_conf),
    "triangulation": dict(tri_mod.default_conf),
    "densify": dict(densify_mod.default_conf),
    "device": "cpu",
    "threads": 1,  # ONNX Runtime threads per worker process (the pool already uses the cores)
}

# min_score: let the matcher's own filter pass what min_confidence keeps; min_cossim: the mutual-NN threshold the
# triangulated and fused depths were measured with (XFeat's 0.82; the query-time default is stricter)
SPARSE_DEFAULTS = {"min_score": 0.05, "min_cossim": 0.82, "strict_cossim": None}
DENSE_DEFAULTS = {"min_certainty": 0.05, "max_matches": 10**9, "bidirectional": False}


# Sparse keypoints are matched in only some of the covisible views (dense pixels in all of them), so the
# method's "more than 3 inliers" leaves ~10 % of the keypoints; 2 agreeing views (3 rays with the image's own)
# keep ~3x more and localize better on 7-Scenes s25 (docs/ARCHITECTURE.md, "Depth by triangulation").
SPARSE_TRIANGULATION = {"min_inliers": 2}


def merge(conf: dict | None) -> dict:
    """Options with defaults filled in (strict: `merge_conf`, key paths `mapping.*`); sparse matchers get
    SPARSE_TRIANGULATION unless the caller sets those keys."""
    from imloc.runtime.matching import DENSE_PIPELINES

    defaults = default_conf
    if (conf or {}).get("matcher", default_conf["matcher"]) not in DENSE_PIPELINES:
        defaults = {**default_conf, "triangulation": {**default_conf["triangulation"], **SPARSE_TRIANGULATION}}
    return merge_conf(defaults, conf, "mapping", open_keys=("matching",), name="mapping")




def depth_grid_size(camera: Camera, depth_size: int) -> tuple[int, int]:
    """(w, h) of the stored depth for a camera at a preset's depth size (the builder's rule)."""
    return codecs.stored_size(camera.width, camera.height, depth_size)


def expand_to_camera(grid: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth grid -> the camera's full grid, each cell replicated over the source pixels that the builder's
    validity-aware downsizing (`codecs.resize_depth`) folds into it, so packing gives back `grid` exactly."""
    gh, gw = grid.shape
    rows = np.searchsorted(np.floor(np.arange(gh + 1) * height / gh), np.arange(height), side="right") - 1
    cols = np.searchsorted(np.floor(np.arange(gw + 1) * width / gw), np.arange(width), side="right") - 1
    return np.ascontiguousarray(grid[rows[:, None], cols[None, :]], dtype=np.float32)


def _bearings(xy: np.ndarray, camera: Camera) -> np.ndarray:
    v = camera.unproject(xy)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


class DepthEstimator:
    """Estimates one map image's depth from its matches to covisible images (frames with known poses)."""

    def __init__(self, frames, models_dir, conf: dict, depth_size: int):
        from imloc.runtime.matching import (
            DENSE_PIPELINES,
            DenseMatcher,
            FrameImageSource,
            SparseMatcher,
            build_matcher,
        )
        from imloc.runtime.models import load_model

        self.frames, self.conf, self.depth_size = frames, conf, int(depth_size)
        user = dict(conf["matching"])
        name = conf["matcher"]
        defaults = DENSE_DEFAULTS if name in DENSE_PIPELINES else SPARSE_DEFAULTS
        cls = DenseMatcher if name in DENSE_PIPELINES else SparseMatcher
        merge_conf(cls.default_conf, user, "mapping.matching", name=f"{name} matcher")  # before loading

        def load(model):
            return load_model(models_dir, model, device=conf["device"], threads=conf["threads"])

        self.matcher = build_matcher(name, load, FrameImageSource(frames), {**defaults, **user})
        self.dense = isinstance(self.matcher, DenseMatcher)

    def observe(self, index: int, covisible: list[int]) -> dict:
        """Matches of frame `index` to its covisible frames as keypoint observations:
        {"keypoints" [P, 2] (pixels of the frame), "pixel" [M], "view" [M] (index into covisible), "bearing" [M, 3]
        (unit, in that view's camera), "confidence" [M], "times": {...}}."""
        times = {"extract": 0.0, "match": 0.0}
        t0 = time.perf_counter()
        query = self.matcher.extract_query(self.frames[index].load_image())
        times["extract"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.dense:
            matches = self.matcher.match_many(query, list(covisible))
        else:
            matches = [self.matcher.match(query, j) for j in covisible]
        times["match"] = time.perf_counter() - t0
        ref_xy, view, bearing, weight = [np.zeros((0, 2), np.float32)], [np.zeros(0, np.int64)], [np.zeros((0, 3))], \
            [np.zeros(0, np.float32)]
        for v, (j, m) in enumerate(zip(covisible, matches)):
            keep = m.confidence >= self.conf["min_confidence"]
            ref_xy.append(m.query_xy[keep].astype(np.float32))
            view.append(np.full(int(keep.sum()), v, np.int64))
            bearing.append(_bearings(m.map_xy[keep].astype(np.float64), self.frames[j].camera))
            weight.append(m.confidence[keep].astype(np.float32))
        keypoints, pixel = np.unique(np.concatenate(ref_xy), axis=0, return_inverse=True)  # same keypoint, same xy
        return {"keypoints": keypoints, "pixel": pixel.ravel().astype(np.int64), "view": np.concatenate(view),
                "bearing": np.concatenate(bearing), "confidence": np.concatenate(weight), "times": times}

    def estimate(self, index: int, covisible: list[int], matches_file: Path | None = None) -> dict:
        """{"depth" [h, w] float32 (0 = invalid), "stats": {...}, ...} for frame `index`; the observations are
        read from / written to `matches_file` (matching is most of the cost; triangulation options are not)."""
        frame = self.frames[index]
        cam = frame.camera
        gw, gh = depth_grid_size(cam, self.depth_size)
        stats = {"covisible": len(covisible), "matches": 0, "keypoints": 0, "triangulated": 0, "matches_cached": False,
                 "times": dict.fromkeys(("extract", "match", "triangulate", "densify"), 0.0), "warning": ""}
        empty = {"depth": np.zeros((gh, gw), np.float32), "stats": stats}
        if not covisible:
            stats["warning"] = f"{frame.name}: no covisible map image; its depth is all invalid"
            return empty
        if matches_file is not None and matches_file.is_file():
            with np.load(matches_file) as z:
                obs = {k: z[k] for k in z.files}
            stats["matches_cached"] = True
        else:
            obs = self.observe(index, covisible)
            stats["times"].update(obs.pop("times"))
            if matches_file is not None:
                _save_npz(matches_file, obs)
        stats["matches"] = len(obs["pixel"])
        if stats["matches"] == 0:
            stats["warning"] = (f"{frame.name}: no match with confidence >= {self.conf['min_confidence']}; "
                                "its depth is all invalid")
            return empty

        t0 = time.perf_counter()
        keypoints = obs["keypoints"].astype(np.float64)
        rays = cam.unproject(keypoints)
        Rs = np.array([self.frames[j].R for j in covisible], np.float64)
        ts = np.array([self.frames[j].t for j in covisible], np.float64)
        R_rel, t_rel = tri_mod.relative_poses(np.asarray(frame.R, np.float64), np.asarray(frame.t, np.float64), Rs, ts)
        tri = tri_mod.triangulate_pixels({"rays": rays, "pixel": obs["pixel"], "view": obs["view"], "R_rel": R_rel,
                                          "t_rel": t_rel, "bearing": obs["bearing"], "confidence": obs["confidence"]},
                                         self.conf["triangulation"])
        stats["times"]["triangulate"] = time.perf_counter() - t0
        stats["keypoints"] = len(keypoints)
        stats["triangulated"] = int((tri["depth"] > 0).sum())

        t0 = time.perf_counter()
        grid_xy = (keypoints + 0.5) * np.array([gw / cam.width, gh / cam.height]) - 0.5
        depth = densify_mod.keypoints_to_grid(grid_xy, tri["depth"], gw, gh, self.conf["densify"],
                                              scale=cam.width / gw)
        stats["times"]["densify"] = time.perf_counter() - t0
        return {"depth": depth, "stats": stats, "keypoints": keypoints.astype(np.float32),
                "keypoint_depth": tri["depth"].astype(np.float32), "num_inliers": tri["num_inliers"]}


# ---------------------------------------------------------------- cache


def settings_key(conf: dict, depth_size: int, models_dir) -> str:
    """Short hash of everything that changes a result: options, depth size, the models' manifest."""
    manifest = Path(models_dir) / "manifest.json"
    models = hashlib.sha1(manifest.read_bytes()).hexdigest() if manifest.is_file() else "none"
    blob = json.dumps({"v": CACHE_VERSION, "conf": conf, "depth_size": depth_size, "models": models},
                      sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def cache_file(folder: Path, name: str, covisible_names: list[str], pose) -> Path:
    """Per image: its name (made file-safe) plus a hash of its covisible set and pose."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[-80:]
    h = hashlib.sha1(json.dumps([name, covisible_names, np.asarray(pose[0]).round(9).tolist(),
                                 np.asarray(pose[1]).round(9).tolist()]).encode()).hexdigest()[:12]
    return folder / f"{safe}.{h}.npz"


def _save_npz(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:  # an interrupted write never looks finished
        np.savez_compressed(tmp, **arrays)


def _save(path: Path, result: dict) -> None:
    _save_npz(path, {"depth": result["depth"], "stats": json.dumps(result["stats"]),
                     "keypoints": result.get("keypoints", np.zeros((0, 2), np.float32)),
                     "keypoint_depth": result.get("keypoint_depth", np.zeros(0, np.float32)),
                     "num_inliers": result.get("num_inliers", np.zeros(0, np.int64))})


def load_result(path: Path) -> dict:
    """A cached per-image result: depth grid, keypoints [P, 2], keypoint_depth [P], num_inliers [P], stats."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["stats"] = json.loads(str(out["stats"]))
    return out


# ---------------------------------------------------------------- pool

_JOB: dict = {}  # set before the fork; workers read frames/conf from it and keep their estimator here


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)
    _JOB["estimator"] = None


def _run_one(index: int) -> tuple[int, dict]:
    job = _JOB
    if job.get("estimator") is None:
        job["estimator"] = DepthEstimator(job["frames"], job["models_dir"], job["conf"], job["depth_size"])
    result = job["estimator"].estimate(index, job["covisible"][index], job["match_files"][index])
    _save(job["files"][index], result)
    return index, result["stats"]


def estimate_depths(frames, models_dir, depth_size: int = 560, conf: dict | None = None, work_dir=None,
                    targets: list[int] | None = None, descriptors: np.ndarray | None = None,
                    workers: int | None = None, progress: bool = True) -> dict[int, Path]:
    """Estimate the depth of `frames[i]` for i in `targets` (default all); returns {index: result file}.

    frames: posed frames (readers' `Frame` interface, pinhole cameras); covisible images are chosen among
    all `frames`. descriptors [N, D] (optional) add retrieval to the covisibility. Results already in
    `work_dir` (same settings, same covisible set and pose) are reused.
    """
    conf = merge(conf)
    if models_dir is None:
        raise InputError("depth by triangulation needs a models folder (--models DIR) with the matcher's models")
    models_dir = Path(models_dir)
    if not (models_dir / "manifest.json").is_file():
        raise ModelError(f"models folder {models_dir} has no manifest.json (run `imloc export --out {models_dir}`)")
    frames = list(frames)
    for f in frames:
        if f.R is None or f.t is None:
            raise InputError(f"map frame {f.name} has no pose: depth by triangulation needs posed images")
        if f.camera.has_distortion:
            raise InputError(f"map frame {f.name}: camera {f.camera.model} has distortion; undistort the frames "
                             "first (imloc.maps.readers.undistort.undistort_frame; imloc pack does)")
    targets = list(range(len(frames))) if targets is None else list(targets)
    if conf["covisibility"]["depth_range"] is None:  # resolved once, so the cache keys hold the range used
        conf["covisibility"]["depth_range"] = scene_depth_range(frames, models_dir, conf, depth_size, work_dir,
                                                                workers, progress)
    covisible = covis_mod.covisible_images([f.camera for f in frames], [(f.R, f.t) for f in frames],
                                           conf["covisibility"], descriptors, targets)
    root = Path(work_dir) if work_dir is not None else models_dir.parent / "depth-cache"
    folder = root / settings_key(conf, depth_size, models_dir)
    folder.mkdir(parents=True, exist_ok=True)
    # Matches depend on fewer settings than the depth: cached apart, so triangulation options re-use them.
    match_conf = {k: conf[k] for k in ("matcher", "matching", "min_confidence", "covisibility")}
    match_folder = root / f"matches-{settings_key(match_conf, 0, models_dir)}"

    def file_of(base: Path, i: int) -> Path:
        return cache_file(base, frames[i].name, [frames[j].name for j in covisible[i]], (frames[i].R, frames[i].t))

    files = {i: file_of(folder, i) for i in targets}
    match_files = {i: file_of(match_folder, i) for i in targets}
    todo = [i for i in targets if not files[i].is_file()]
    from tqdm import tqdm

    bar = tqdm(total=len(targets), initial=len(targets) - len(todo), desc="depth by triangulation", unit="image",
               disable=not progress)
    _JOB.update(frames=frames, models_dir=models_dir, conf=conf, depth_size=depth_size, covisible=covisible,
                files=files, match_files=match_files, estimator=None)
    workers = max(1, min(workers or (os.cpu_count() or 1), len(todo) or 1))
    if not fork_pool_is_safe():
        workers = 1
    try:
        if workers == 1 or len(todo) < 2:
            results = map(_run_one, todo)
        else:
            ctx = multiprocessing.get_context("fork")
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
            # Contiguous chunks: neighbouring images share covisible views, whose features a worker caches.
            results = pool.map(_run_one, todo, chunksize=max(1, len(todo) // (4 * workers)))
        for _, stats in results:
            if stats["warning"]:
                warnings.warn(stats["warning"], stacklevel=2)
            bar.update(1)
    finally:
        bar.close()
        if workers > 1 and len(todo) >= 2:
            pool.shutdown(cancel_futures=True)
        _JOB.clear()
    return files


PROBE_IMAGES = 4  # images triangulated to find the scene depth when the poses do not tell it
# their covisibility sampling range in median camera spacings (scale-free: walls of a room walked in 9 deg steps are
# 12-20 spacings away, a handheld sequence's scene 20-60), with no parallax floor, which far samples would fail
PROBE_RANGE_SPACINGS = (1.0, 100.0)


def scene_depth_range(frames, models_dir, conf: dict, depth_size: int, work_dir, workers, progress) -> tuple:
    """The covisibility sampling range: around the scene depth the poses imply where the cameras' axes converge,
    else around the median triangulated depth of PROBE_IMAGES images matched with a wide, baseline-scaled range
    (a walk looking out at the walls), else covisibility's room fallback with a warning."""
    Rs = np.array([f.R for f in frames], np.float64)
    ts = np.array([f.t for f in frames], np.float64)
    near_far = covis_mod.depth_range_from_poses(Rs, ts)
    if near_far is not None or len(frames) < 2:
        return near_far or covis_mod.fallback_depth_range()
    centers = -np.einsum("nji,nj->ni", Rs, ts)
    # nearest-neighbour distance of up to 256 evenly spread cameras to all others: O(256 N), not O(N^2)
    some = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), 256)).round().astype(int))
    gaps = np.linalg.norm(centers[some, None] - centers[None], axis=2)
    gaps[np.arange(len(some)), some] = np.inf
    spacing = float(np.median(gaps.min(axis=1)))
    if not spacing > 0:
        return covis_mod.fallback_depth_range()
    # only the matching settings shape the probe (triangulation and fill options at their defaults), so changing
    # those re-uses the probe and the matches keyed by the range it gives
    probe_conf = merge({k: conf[k] for k in ("matcher", "matching", "min_confidence", "device", "threads")}
                       | {"covisibility": {**conf["covisibility"], "min_parallax_deg": 0.0,
                                           "depth_range": tuple(spacing * b for b in PROBE_RANGE_SPACINGS)}})
    probes = sorted({int(round(k)) for k in np.linspace(0, len(frames) - 1, min(PROBE_IMAGES, len(frames)))})
    probe_dir = Path(work_dir) / "probe" if work_dir is not None else None  # apart from the map's own results
    files = estimate_depths(frames, models_dir, depth_size, probe_conf, probe_dir, probes, workers=workers,
                            progress=progress)
    depths = np.concatenate([load_result(f)["keypoint_depth"] for f in files.values()])
    depths = depths[depths > 0]
    if len(depths) < 100:
        return covis_mod.fallback_depth_range()
    d = float(f"{np.median(depths):.3g}")  # rounded: the range is part of the cache keys
    return d / covis_mod.DEPTH_RANGE_FACTOR, d * covis_mod.DEPTH_RANGE_FACTOR


class _CachedDepth:
    """Picklable depth loader: the cached grid expanded to the camera's pixels."""

    def __init__(self, path: Path, width: int, height: int):
        self.path, self.width, self.height = path, width, height

    def __call__(self) -> np.ndarray:
        return expand_to_camera(load_result(self.path)["depth"], self.width, self.height)


def triangulated_frames(frames, models_dir=None, progress: bool = True, depth_size: int | None = None,
                        work_dir=None, conf: dict | None = None, workers: int | None = None,
                        stride: int = 1) -> list:
    """Frames whose `load_depth()` gives depth estimated by matching and triangulation (see module doc).

    depth_size: the preset's depth size (None: 560, the largest the budget ladder stores); the estimate is
    returned in the camera's grid such that the builder's downsizing to that size gives it back exactly.
    stride: the preset's frame stride: the frames it keeps (sorted by name, every stride-th) are estimated up
    front, all serve as covisible views; all frames are returned (the builder applies the stride).
    """
    frames = sorted(frames, key=lambda f: f.name)
    depth_size = int(depth_size or 560)
    targets = list(range(0, len(frames), max(1, int(stride))))
    files = estimate_depths(frames, models_dir, depth_size, conf, work_dir, targets, workers=workers,
                            progress=progress)
    out = []
    for i, f in enumerate(frames):
        if i in files:
            loader = _CachedDepth(files[i], f.camera.width, f.camera.height)
        else:  # the builder's stride drops these; estimated on demand should anything still ask
            loader = _LazyDepth(frames, i, dict(models_dir=models_dir, depth_size=depth_size, conf=conf,
                                                work_dir=work_dir))
        out.append(replace(f, depth_loader=loader))
    return out


class _LazyDepth:
    def __init__(self, frames, index: int, kwargs: dict):
        self.frames, self.index, self.kwargs = frames, index, kwargs

    def __call__(self) -> np.ndarray:
        files = estimate_depths(self.frames, targets=[self.index], workers=1, progress=False, **self.kwargs)
        f = self.frames[self.index]
        return _CachedDepth(files[self.index], f.camera.width, f.camera.height)()
