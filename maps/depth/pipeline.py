"""Map depth from RGB alone, for a whole map: covisible views -> per-image estimates (`estimator`) -> result files.

`estimate_depths(frames, models_dir, ..., cache_dir)` runs `DepthEstimator` per map image on a build engine
(`engines`: the local fork pool, or Ray actors), with one progress bar; each image's result is written to the
cache folder (`cache`) as soon as it is done, so an interrupted run resumes without redoing finished images.
`triangulated_frames(...)` is the `imloc pack --depth triangulate` hook: every frame the preset keeps is
estimated up front, and its depth loader returns the estimate on the stored grid, which the builder takes as is.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from imloc.core.errors import InputError, ModelError
from imloc.maps.builder import GridDepth, select_frames
from imloc.maps.depth import covisibility as covis_mod
from imloc.maps.depth.cache import ResultCache, load_result, load_stats, save_result
from imloc.maps.depth.completion import check as check_completion
from imloc.maps.depth.config import AFTER_ESTIMATES, merge
from imloc.maps.depth.estimator import DepthEstimator
from imloc.maps.engines import LocalEngine


@dataclass
class DepthTask:
    """One build's per-image depth work, as an engine task (picklable; a worker keeps its estimator)."""

    frames: list
    models_dir: Path
    conf: dict
    depth_size: int
    covisible: dict[int, list[int]]
    files: dict[int, Path]
    match_files: dict[int, Path]
    fallback_match_files: dict[int, Path | None]

    def worker_init(self) -> None:
        import cv2

        cv2.setNumThreads(1)

    def name_of(self, index: int) -> str:
        return self.frames[index].name

    def __call__(self, index: int, state: dict) -> dict:
        """Estimate, write the result file, return its stats (what travels back to the driver)."""
        key = json.dumps([str(self.models_dir), self.depth_size, self.conf], sort_keys=True, default=str)
        if state.get("depth_key") != key:  # the ONNX sessions, opened by a worker's first image
            state["depth_estimator"] = DepthEstimator(self.frames, self.models_dir, self.conf, self.depth_size)
            state["depth_key"] = key
        result = state["depth_estimator"].estimate(index, self.covisible[index], self.match_files[index],
                                                   self.fallback_match_files[index])
        save_result(self.files[index], result)
        return result["stats"]


@dataclass
class CovisibleTask:
    """Covisible-view selection for one block of target images, as an engine task: on a cluster the selection runs
    beside the matching (each target's list depends only on the poses, so blocks give the whole run's lists)."""

    cameras: list
    poses: list
    conf: dict
    descriptors: np.ndarray | None
    blocks: list[list[int]]

    def worker_init(self) -> None:
        pass

    def name_of(self, index: int) -> str:
        return f"covisibility block {index}"

    def __call__(self, index: int, state: dict) -> dict[int, list[int]]:
        return covis_mod.covisible_images(self.cameras, self.poses, self.conf, self.descriptors, self.blocks[index])


COVISIBLE_BLOCK = 256  # targets per covisibility task: each task builds the camera grid once (O(N))


def covisible_views(frames, conf: dict, descriptors, targets: list[int], engine) -> dict[int, list[int]]:
    """{target: covisible frame indices, best first}: in this process for the local engine, in blocks on the
    engine's workers otherwise (the same lists either way)."""
    cameras, poses = [f.camera for f in frames], [(f.R, f.t) for f in frames]
    if engine.name == "local":
        found = covis_mod.covisible_images(cameras, poses, conf, descriptors, targets)
        return {i: list(found[i]) for i in targets}
    blocks = [targets[k:k + COVISIBLE_BLOCK] for k in range(0, len(targets), COVISIBLE_BLOCK)]
    task = CovisibleTask(cameras, poses, conf, descriptors, blocks)
    out: dict[int, list[int]] = {}
    for _, found in engine.run(task, range(len(blocks)), ordered=False):
        out.update({i: list(v) for i, v in found.items()})
    return {i: out[i] for i in targets}


def estimate_depths(frames, models_dir, depth_size: int = 560, conf: dict | None = None, cache_dir=None,
                    targets: list[int] | None = None, descriptors: np.ndarray | None = None,
                    workers: int | None = None, progress: bool = True, engine=None,
                    desc: str = "depth by triangulation") -> dict[int, Path]:
    """{index: result file} of `estimate_views`."""
    return estimate_views(frames, models_dir, depth_size, conf, cache_dir, targets, descriptors, workers, progress,
                          engine, desc).files


@dataclass
class Estimates:
    """What one `estimate_views` run left: the per-image result files, and the covisibility options it used (the
    scene depth range resolved)."""

    files: dict[int, Path]
    covisibility: dict


def estimate_views(frames, models_dir, depth_size: int = 560, conf: dict | None = None, cache_dir=None,
                   targets: list[int] | None = None, descriptors: np.ndarray | None = None,
                   workers: int | None = None, progress: bool = True, engine=None,
                   desc: str = "depth by triangulation") -> Estimates:
    """Estimate the depth of `frames[i]` for i in `targets` (default all); returns the result files by index and the
    covisibility options used (`Estimates`).

    frames: posed frames (readers' `Frame` interface, pinhole cameras); covisible images are chosen among
    all `frames`. descriptors [N, D] (optional) add retrieval to the covisibility. cache_dir: where the
    per-image results go (`cache`); results already there (same settings, covisible set and pose) are reused.
    engine: `engines.LocalEngine` (default, `workers` processes) or `engines.RayEngine`.
    """
    conf = merge(conf)
    if models_dir is None:
        raise InputError("depth by triangulation needs a models folder (--models DIR) with the matcher's models")
    if cache_dir is None:
        raise InputError("depth by triangulation needs a cache folder for its per-image results "
                         "(imloc pack uses OUT.depth-work beside the map, or --cache DIR)")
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
    # matched and triangulated at a bounded size: a 12 MP photo is decoded reduced and its camera scaled, so the
    # pixel thresholds and the cost are those of the working size, whatever the camera took
    frames = [f.at_size(conf["max_image_side"]) for f in frames]
    conf["fallback"]["matcher"] = fallback_matcher(conf, models_dir)
    engine = engine or LocalEngine(workers)
    if conf["covisibility"]["depth_range"] is None:  # resolved once, so the cache keys hold the range used
        conf["covisibility"]["depth_range"] = scene_depth_range(frames, models_dir, conf, depth_size, cache_dir,
                                                                workers, progress, engine)
    covisible = covisible_views(frames, conf["covisibility"], descriptors, targets, engine)
    conf = {k: v for k, v in conf.items() if k not in AFTER_ESTIMATES}  # results do not depend on them
    cache = ResultCache(cache_dir, frames, covisible, conf, depth_size, models_dir, targets)
    cache.folder.mkdir(parents=True, exist_ok=True)
    todo = cache.todo()
    from tqdm import tqdm

    bar = tqdm(total=len(targets), initial=len(targets) - len(todo), desc=f"{desc} ({engine.name})",
               unit="image", disable=not progress, postfix="first images also load the models" if todo else None)
    task = DepthTask(frames, models_dir, conf, depth_size, covisible, cache.files, cache.match_files,
                     cache.fallback_match_files)
    try:
        for k, (_, stats) in enumerate(engine.run(task, todo, ordered=False, default_workers=os.cpu_count(),
                                                  chunked=True)):
            if stats["warning"]:
                warnings.warn(stats["warning"], stacklevel=2)
            _advance(bar, k)
            if engine.retried:
                bar.set_postfix(retried=len(engine.retried), refresh=False)
    finally:
        bar.close()
    return Estimates(cache.files, conf["covisibility"])


def _advance(bar, k: int) -> None:
    """Result `k` (0-based) of this run is in. The rate and ETA count from the first one on: it also paid for the
    workers opening their models, which made the first ETA 15-20x the real one (a 2-minute pack first said 30)."""
    if k:
        bar.update(1)
        return
    done = bar.n + 1
    bar.set_postfix_str("", refresh=False)
    bar.reset()
    bar.initial = bar.n = bar.last_print_n = done
    bar.refresh()


def fallback_matcher(conf: dict, models_dir) -> str | None:
    """The fallback matcher this build runs (`conf` merged): its own, or None with a warning where the models folder
    lacks its graphs (a folder exported for queries only), so the cache keys and the map say what ran."""
    from imloc.runtime.manifest import read_manifest
    from imloc.runtime.matching import pipeline_models

    name = conf["fallback"]["matcher"]
    if name is None:
        return None
    try:
        graphs = pipeline_models(name)
    except InputError as e:
        raise InputError(f"mapping.fallback.matcher: {e}") from None
    missing = [g for g in graphs if g not in read_manifest(models_dir, verify=False)["models"]]
    if missing:
        warnings.warn(f"models folder {models_dir} lacks {', '.join(missing)}: images with few triangulated keypoints "
                      f"keep the first matcher's depth (`imloc export {' '.join(missing)} --out {models_dir}` adds "
                      f"the fallback matcher {name}; mapping.fallback.matcher null silences this)", stacklevel=3)
        return None
    return name


PROBE_IMAGES = 4  # images triangulated to find the scene depth when the poses do not tell it
# their covisibility sampling range in median camera spacings (scale-free: walls of a room walked in 9 deg steps are
# 12-20 spacings away, a handheld sequence's scene 20-60), with no parallax floor, which far samples would fail
PROBE_RANGE_SPACINGS = (1.0, 100.0)


def scene_depth_range(frames, models_dir, conf: dict, depth_size: int, cache_dir, workers: int | None = None,
                      progress: bool = True, engine=None) -> tuple:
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
    probe_conf = merge({k: conf[k] for k in ("matcher", "max_image_side", "matching", "min_confidence", "device",
                                             "threads")}
                       | {"covisibility": {**conf["covisibility"], "min_parallax_deg": 0.0,
                                           "depth_range": tuple(spacing * b for b in PROBE_RANGE_SPACINGS)},
                          "fallback": {"matcher": None}})  # a median depth needs no stronger matcher
    probes = sorted({int(round(k)) for k in np.linspace(0, len(frames) - 1, min(PROBE_IMAGES, len(frames)))})
    probe_dir = Path(cache_dir) / "probe"  # apart from the map's own results
    files = estimate_depths(frames, models_dir, depth_size, probe_conf, probe_dir, probes, workers=workers,
                            progress=progress, engine=engine, desc="scene depth probe")
    depths = np.concatenate([load_result(f)["keypoint_depth"] for f in files.values()])
    depths = depths[depths > 0]
    if len(depths) < 100:
        return covis_mod.fallback_depth_range()
    d = float(f"{np.median(depths):.3g}")  # rounded: the range is part of the cache keys
    return d / covis_mod.DEPTH_RANGE_FACTOR, d * covis_mod.DEPTH_RANGE_FACTOR


def mapping_conf(conf: dict | None, rgb_size: int | None) -> dict:
    """`conf` with `max_image_side` filled in from the preset's RGB size (the working side of its queries)."""
    from imloc.runtime.matching import working_side_cap

    conf = dict(conf or {})
    conf.setdefault("max_image_side", working_side_cap(int(rgb_size or 560)))
    return conf


class _CachedDepth(GridDepth):
    """Depth loader: a cached estimate, on the stored grid of `depth_size` (picklable, for worker processes)."""

    def __init__(self, path: Path, depth_size: int):
        self.path, self.depth_size = path, depth_size

    def __call__(self) -> np.ndarray:
        return load_result(self.path)["depth"]


class _CompletedDepth(_CachedDepth):
    """Depth loader: a cached estimate with its empty cells completed from its covisible images' cached estimates
    (`completion.complete_depth`; `view` and each of `views`' second entry: (camera on the grid, R, t))."""

    def __init__(self, path: Path, depth_size: int, view: tuple, views: list[tuple[Path, tuple]], conf: dict):
        super().__init__(path, depth_size)
        self.view, self.views, self.conf = view, views, conf

    def __call__(self) -> np.ndarray:
        from imloc.maps.depth.completion import complete_depth

        own = load_result(self.path)
        if not completes(self.conf, own["stats"]):
            return own["depth"]
        others = [(load_result(p)["depth"], *v) for p, v in self.views]
        return complete_depth(own["depth"], *self.view, others, self.conf)[0]


def completes(completion: dict, stats: dict) -> bool:
    """Whether an image with these cached stats is completed from its covisible images (mapping.completion)."""
    return completion["max_views"] > 0 and stats["triangulated"] < completion["below_keypoints"]


class _NotEstimated(GridDepth):
    """Depth loader of a frame the preset's stride drops: nothing was estimated, so asking for it is an error."""

    def __init__(self, name: str, depth_size: int, stride: int):
        self.name, self.depth_size, self.stride = name, depth_size, stride

    def __call__(self) -> np.ndarray:
        raise InputError(f"map frame {self.name} is not among those the preset keeps (1 of every {self.stride}); "
                         "its depth was not estimated")


def triangulated_frames(frames, models_dir=None, progress: bool = True, depth_size: int | None = None,
                        cache_dir=None, conf: dict | None = None, workers: int | None = None,
                        stride: int = 1, engine=None, rgb_size: int | None = None) -> list:
    """Frames (sorted by name) whose depth loader gives depth estimated by matching and triangulation, on the
    stored grid of `depth_size` (a `builder.GridDepth`, which the builder takes without resampling).

    depth_size: the preset's depth size (None: 560, the largest the budget ladder stores). stride: the preset's
    frame stride: the frames the builder keeps (`builder.select_frames`) are estimated up front, all serve as
    covisible views; the others are returned too, with a loader that refuses (the builder never asks for them).
    rgb_size: the preset's RGB size: unless `conf` sets `max_image_side`, images are matched at most at
    `runtime.matching.working_side_cap(rgb_size)`, the size queries will be matched at (None: 560).
    """
    ordered = select_frames(frames)
    depth_size = int(depth_size or 560)
    conf = mapping_conf(conf, rgb_size)
    position = {f.name: i for i, f in enumerate(ordered)}
    targets = [position[f.name] for f in select_frames(ordered, stride)]
    completion = merge(conf)["completion"]
    check_completion(completion)  # before any matching: a bad option fails in a second, not after the build
    run = estimate_views(ordered, models_dir, depth_size, conf, cache_dir, targets, workers=workers,
                         progress=progress, engine=engine)
    files = run.files
    views = completion_views(ordered, targets, run.covisibility, completion) if completion["max_views"] else {}

    def loader(i: int) -> GridDepth:
        if i not in files:
            return _NotEstimated(ordered[i].name, depth_size, stride)
        if not views.get(i):
            return _CachedDepth(files[i], depth_size)
        return _CompletedDepth(files[i], depth_size, grid_view(ordered[i], depth_size),
                               [(files[j], grid_view(ordered[j], depth_size)) for j in views[i]], completion)

    return [replace(f, depth_loader=loader(i)) for i, f in enumerate(ordered)]


def completion_views(frames, targets: list[int], covisibility: dict, completion: dict) -> dict[int, list[int]]:
    """{target: the estimated frames whose depth completes its own, best first}: covisibility's shared view volume
    with completion's view angle and no parallax floor (a view beside this one transfers depth best)."""
    conf = {**covisibility, "max_covisible": len(frames), "min_parallax_deg": 0.0,
            "max_view_angle_deg": completion["max_view_angle_deg"]}
    found = covis_mod.covisible_images([f.camera for f in frames], [(f.R, f.t) for f in frames], conf,
                                       targets=targets)
    estimated = set(targets)
    return {i: [j for j in found[i] if j in estimated][: completion["max_views"]] for i in targets}


def grid_view(frame, depth_size: int) -> tuple:
    """(camera, R, t) of `frame` on its stored depth grid at `depth_size`."""
    from imloc.maps.depth.estimator import depth_grid_size

    return frame.camera.scaled(*depth_grid_size(frame.camera, depth_size)), frame.R, frame.t


def images_with(frames, stats: tuple[str, ...]) -> dict[str, list[str]]:
    """{stat: sorted names of the `triangulated_frames` whose cached stats set it}, each file read once ("fallback":
    the fallback matcher ran too; "wide_fill": the fill's few-view edge was used; "completed": its depth is completed
    from its covisible images, `mapping.completion`; "upsampled": matched at `mapping.upsample.factor` x its side)."""
    out: dict[str, list[str]] = {k: [] for k in stats}
    for f in frames:
        if isinstance(f.depth_loader, _CachedDepth):
            cached = load_stats(f.depth_loader.path)
            for k in stats:
                if k == "completed":
                    hit = isinstance(f.depth_loader, _CompletedDepth) and completes(f.depth_loader.conf, cached)
                else:
                    hit = cached.get(k)
                if hit:
                    out[k].append(f.name)
    return {k: sorted(v) for k, v in out.items()}
