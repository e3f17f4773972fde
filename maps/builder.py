"""Packing dataset frames into a map: frame selection, per-frame encoding (in a process pool when
it pays), presets or a byte budget, and the atomic hand-over to `--out`. Torch-free.

Frames are anything with the readers' `Frame` interface: `name`, `camera`, `R`, `t`,
`load_image() -> uint8 HxWx3`, `load_depth() -> float32 HxW | None`, with pinhole cameras (distorted frames
are undistorted first: `imloc.maps.readers.undistort`; the map's `meta["created"]["undistorted"]` says which).
A frame whose `depth_loader` is a `GridDepth` (an estimate made on the stored grid, e.g. triangulated depth)
gives its depth at that grid instead of the camera's pixels; the builder stores it without resampling.
Encoding runs on a build engine (`imloc.maps.depth.engines`: the local fork pool by default, or Ray).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from imloc.core.atomic import fsync_dir
from imloc.core.errors import DatasetError, ImlocError, InputError
from imloc.core.geometry import Camera
from imloc.maps import codecs
from imloc.maps.container import HEADER, RECORD, EncodedImage, MapWriter, open_map
from imloc.maps.imagefile import REDUCTIONS
from imloc.maps.presets import (
    BudgetEstimator,
    MapSettings,
    budget_ladder,
    choose_settings,
    format_size,
    next_rung,
)
from imloc.maps.readers.base import Frame

MIN_FRAMES_FOR_POOL = 8  # below this, starting worker processes costs more than it saves
BUDGET_SAMPLES = 6  # frames encoded per candidate setting by the budget solver
META_ALLOWANCE = 4096  # bytes reserved for the header and JSON metadata in size estimates


@dataclass(frozen=True)
class PackResult:
    path: Path
    settings: MapSettings
    num_images: int
    num_bytes: int


class GridDepth:
    """Base of depth loaders whose depth is already on the map's stored grid: `loader()` -> float32 [h, w]
    metres (0 = invalid) with (w, h) = `codecs.stored_size(camera.width, camera.height, loader.depth_size)`.
    The builder takes it as is (downsampling it only where the settings store a smaller depth)."""

    depth_size: int

    def __call__(self) -> np.ndarray:
        raise NotImplementedError


def load_frame_depth(frame) -> np.ndarray | None:
    """The frame's depth: on its stored grid for a `GridDepth` loader (shape checked), else `frame.load_depth()`
    (the camera's pixels)."""
    loader = getattr(frame, "depth_loader", None)
    if not isinstance(loader, GridDepth):
        return frame.load_depth()
    depth = loader()
    w, h = codecs.stored_size(frame.camera.width, frame.camera.height, loader.depth_size)
    if depth.shape != (h, w):
        raise DatasetError(f"depth of {frame.name} is {depth.shape[1]}x{depth.shape[0]} but its stored grid at "
                           f"depth size {loader.depth_size} is {w}x{h}")
    return depth


def select_frames(frames: Sequence, stride: int = 1) -> list:
    """Frames sorted by name, keeping every `stride`-th (the first one included): the frames a map stores
    (the one frame selection; depth estimation picks its targets with it too)."""
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:3]
        raise DatasetError(f"duplicate frame names: {', '.join(dup)}")
    return sorted(frames, key=lambda f: f.name)[::stride]


def encode_arrays(
    name: str,
    camera: Camera,
    R: np.ndarray,
    t: np.ndarray,
    image: np.ndarray,
    depth: np.ndarray | None,
    settings: MapSettings,
) -> EncodedImage:
    """Resize and encode one image (and its depth, at the same field of view) for the map. `image`: at the camera's
    size, or decoded reduced at an exact 1/r of it (`Frame.load_image(min_side=)`)."""
    if camera.has_distortion:  # readers of the map take every stored camera as a pinhole (Camera.scaled)
        raise InputError(
            f"{name}: camera {camera.model} has distortion; the map stores pinhole images: undistort the frame "
            "first (imloc.maps.readers.undistort.undistort_frame; imloc pack does)"
        )
    h, w = image.shape[:2]
    if not any((w * r, h * r) == (camera.width, camera.height) for r in (1, *REDUCTIONS)):
        raise DatasetError(f"{name}: image is {w}x{h} but its camera is {camera.width}x{camera.height}")
    rgb = codecs.resize_rgb(image, settings.rgb_size, (camera.width, camera.height))
    enc = EncodedImage(name, camera, R, t, codecs.encode_rgb(rgb, settings.quality), (rgb.shape[1], rgb.shape[0]))
    if depth is not None:
        if depth.ndim != 2:
            raise DatasetError(f"{name}: depth must be HxW, got shape {depth.shape}")
        dw, dh = codecs.stored_size(depth.shape[1], depth.shape[0], settings.depth_size)
        small = codecs.resize_depth(depth, dw, dh)
        enc.depth_range = codecs.stored_depth_range(small, settings.depth_range)
        enc.depth, enc.depth_size, enc.depth_bits = (
            codecs.encode_depth(small, settings.depth_bits, enc.depth_range),
            (dw, dh),
            settings.depth_bits,
        )
    return enc


def encode_frame(frame, settings: MapSettings, require_depth: bool = True) -> EncodedImage:
    if frame.R is None or frame.t is None:
        raise DatasetError(f"map frame {frame.name} has no pose")
    depth = load_frame_depth(frame)
    if depth is None and require_depth:
        raise DatasetError(f"map frame {frame.name} has no depth (the dataset has no sensor depth?)")
    # decoded no larger than the stored RGB needs: a reader's 12 MP JPEG is reduced inside the decoder (other frames,
    # duck-typed ones included, give the image at their camera's size)
    image = frame.load_image(min_side=settings.rgb_size) if isinstance(frame, Frame) else frame.load_image()
    return encode_arrays(frame.name, frame.camera, frame.R, frame.t, image, depth, settings)


class EncodeTask:
    """Encoding `frames[i]`, as a build engine task (`imloc.maps.depth.engines`)."""

    def __init__(self, frames: Sequence, settings: MapSettings, require_depth: bool):
        self.frames, self.settings, self.require_depth = list(frames), settings, require_depth

    def worker_init(self) -> None:
        # Nothing: forked workers must not reconfigure OpenCV's thread pool (cv2.setNumThreads in a child of a
        # parent that used cv2 deadlocks).
        pass

    def name_of(self, index: int) -> str:
        return self.frames[index].name

    def __call__(self, index: int, state: dict) -> EncodedImage:
        return encode_frame(self.frames[index], self.settings, self.require_depth)


def default_workers(num_frames: int) -> int:
    return 1 if num_frames < MIN_FRAMES_FOR_POOL else max(1, min(os.cpu_count() or 1, 8))


def encode_frames(
    frames: Sequence, settings: MapSettings, workers: int | None = None, require_depth: bool = True, engine=None
) -> Iterator[EncodedImage]:
    """Encoded frames in input order, as they stream from `engine` (default: a local process pool of `workers`,
    by default by frame count)."""
    from imloc.maps.depth.engines import LocalEngine

    engine = engine or LocalEngine(workers)
    task = EncodeTask(frames, settings, require_depth)
    for _, encoded in engine.run(task, range(len(task.frames)), ordered=True,
                                 default_workers=default_workers(len(task.frames))):
        yield encoded


def pack(
    frames: Sequence,
    out: str | os.PathLike,
    settings: MapSettings,
    meta: dict | None = None,
    workers: int | None = None,
    progress: bool = True,
    require_depth: bool = True,
    finalize: Callable[[Path], None] | None = None,
    max_bytes: int | None = None,
    engine=None,
) -> PackResult:
    """Encode `frames` (every `settings.stride`-th by name) into a map at `out`.

    The map is built at a staging path beside `out`, then `finalize(staging)` may edit it (e.g. add
    descriptor sets); only when everything succeeded (and the file is within `max_bytes`, if given)
    does it replace `out`, so a failed pack leaves an existing map untouched. Deterministic: the same
    frames and settings give a byte-identical file, whatever the number of workers or the engine (encoded
    images stream into the container in map order; none are held beyond the engine's window).
    """
    from tqdm import tqdm

    out = Path(out)
    chosen = select_frames(frames, settings.stride)
    if not chosen:
        raise DatasetError("no map frames to pack")
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    meta = dict(meta or {})
    meta["settings"] = dict(meta.get("settings", {}), **settings.to_dict())
    from imloc.maps.readers.undistort import undistortion_record

    undistorted = undistortion_record(chosen)
    if undistorted is not None:  # the stored frames' provenance: which lenses were undistorted to pinholes
        meta["created"] = dict(meta.get("created") or {}, undistorted=undistorted)
    writer = MapWriter(staging, meta=meta)
    try:
        encoded = encode_frames(chosen, settings, workers, require_depth, engine)
        for im in tqdm(encoded, total=len(chosen), desc=f"pack {out.name}", unit="img", disable=not progress):
            writer.add_image(im)
        writer.commit()
        if finalize is not None:
            finalize(staging)
        size = staging.stat().st_size
        if max_bytes is not None and size > max_bytes:
            raise _OverBudget(size)
        with open_map(staging) as reader:
            reader.verify()
            n = reader.num_images
        os.replace(staging, out)
        fsync_dir(out.parent)
    finally:
        if staging.exists():
            staging.unlink()
    return PackResult(out, settings, n, size)


class _OverBudget(ImlocError):
    def __init__(self, size: int):
        super().__init__(f"map is {size} bytes")
        self.size = size


def sample_frames(frames: Sequence, k: int = BUDGET_SAMPLES) -> list:
    ordered = select_frames(frames)
    idx = np.unique(np.linspace(0, len(ordered) - 1, min(k, len(ordered))).round().astype(int))
    return [ordered[i] for i in idx]


def budget_estimator(frames: Sequence, descriptor_bytes_per_image: int = 0, depth_bits: int = 8) -> BudgetEstimator:
    """An estimator from a few evenly spread frames (their images and depths stay in memory)."""
    largest = max(s.rgb_size for s in budget_ladder(depth_bits))  # decoded no larger than the ladder stores
    samples = [(f.load_image(min_side=largest) if isinstance(f, Frame) else f.load_image(), load_frame_depth(f))
               for f in sample_frames(frames)]
    name_bytes = int(np.mean([len(f.name.encode("utf-8")) for f in frames]))
    per_image = RECORD.itemsize + name_bytes + descriptor_bytes_per_image
    return BudgetEstimator(samples, len(frames), per_image, HEADER.size + META_ALLOWANCE, depth_bits)


def pack_to_budget(
    frames: Sequence,
    out: str | os.PathLike,
    budget: int,
    meta: dict | None = None,
    workers: int | None = None,
    progress: bool = True,
    require_depth: bool = True,
    finalize: Callable[[Path], None] | None = None,
    descriptor_bytes_per_image: int = 0,
    depth_bits: int = 8,
    log: Callable[[str], None] = print,
    engine=None,
) -> PackResult:
    """Pick settings along the budget ladder from sample estimates, pack, and check the real size;
    one rung down (and on) while the map does not fit. InputError when nothing fits."""
    if not frames:
        raise DatasetError("no map frames to pack")
    estimator = budget_estimator(frames, descriptor_bytes_per_image, depth_bits)
    settings = choose_settings(estimator, budget)
    meta = dict(meta or {}, preset="budget")
    meta["settings"] = {"budget_bytes": int(budget)}
    while True:
        log(
            f"budget {format_size(budget)}: trying {settings.describe()} "
            f"(estimated {format_size(estimator.total(settings))})"
        )
        try:
            result = pack(frames, out, settings, meta, workers, progress, require_depth, finalize, max_bytes=budget,
                          engine=engine)
        except _OverBudget as e:
            lower = next_rung(settings)
            if lower is None:
                raise InputError(
                    f"budget {format_size(budget)} cannot fit this map: "
                    f"the smallest setting gives {format_size(e.size)}"
                ) from None
            log(f"  packed {format_size(e.size)}, over budget: one rung down")
            settings = choose_settings(estimator, budget, start=lower)
            continue
        log(f"budget {format_size(budget)}: chose {settings.describe()} -> {format_size(result.num_bytes)}")
        return result
