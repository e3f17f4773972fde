"""`imloc pack DATASET`: build a `.imloc` map from a dataset's mapping frames, at a preset
(full, micro, nano) or within a byte budget. The file at --out is replaced only on success.
Distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV) are undistorted once to the pinhole the map stores, for every
--depth source; the map's metadata records it (created.undistorted)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from imloc.core.errors import DatasetError, InputError
from imloc.maps.codecs import DEPTH_BITS_ALLOWED
from imloc.maps.engines import ENGINES, make_engine
from imloc.maps.presets import PRESETS, format_size, parse_size, preset
from imloc.maps.readers import read_dataset
from imloc.tools.common import DATASET_FORMATS

DEPTH_SOURCES = ("sensor", "triangulate", "fused")  # fused: triangulated where estimated, sensor elsewhere


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pack", help="build a map file from a dataset", description=__doc__)
    p.add_argument("path", help="dataset folder")
    p.add_argument("--format", required=True, metavar="|".join(DATASET_FORMATS), help="dataset format")
    p.add_argument("--split", default=None, help="dataset split (e.g. s25 for 7-Scenes)")
    size = p.add_mutually_exclusive_group(required=True)
    size.add_argument("--preset", metavar="|".join(PRESETS), help="storage preset")
    size.add_argument("--budget", metavar="SIZE", help="fit the map in SIZE bytes (e.g. 2MB, 500KB, 1.5MiB)")
    p.add_argument(
        "--depth",
        default="sensor",
        metavar="|".join(DEPTH_SOURCES),
        help="depth source (default sensor): sensor, triangulate (from the map images; needs --models) or fused "
        "(triangulated where estimated, sensor elsewhere; needs --models)",
    )
    p.add_argument("--depth-bits", type=int, default=8, metavar="7|8|16",
                   help="log-depth quantisation bits (default 8)")
    p.add_argument("--depth-range", default="image", metavar="image|fixed",
                   help="what the depth codes span: each image's own depth range (default) or the fixed 0.25-128 m "
                        "of format version 1 (presets only)")
    p.add_argument("--covisible-depths", type=float, nargs=2, default=None, metavar=("NEAR", "FAR"),
                   help="--depth triangulate/fused: scene depths to pick covisible views at (default: from the poses)")
    p.add_argument("--out", required=True, help="output map file (.imloc)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (local) or Ray actors (ray) for depth estimation and encoding "
                        "(default: local by frame count, ray one per cluster CPU)")
    p.add_argument("--engine", default="local", metavar="|".join(ENGINES),
                   help="where the per-image work runs: this machine's process pool (default) or a Ray cluster "
                        '(pip install -e ".[cluster]")')
    p.add_argument("--ray-address", default=None, metavar="auto|HOST:PORT",
                   help="--engine ray: the cluster to join (default: start a local Ray instance)")
    p.add_argument("--ray-gpus", action="store_true",
                   help="--engine ray: one actor per GPU (num_gpus=1), matching on CUDA (needs onnxruntime-gpu)")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="--depth triangulate/fused: folder for the per-image results, reachable by every worker; a "
                        "rerun resumes from it (default: OUT.depth-work beside the map)")
    p.add_argument("--models", default=None, help="models folder (retrieval descriptors, depth by triangulation)")
    p.add_argument(
        "--retrieval",
        default=None,
        help="retrieval model for global descriptors (needs --models; default: the models' default, 'none' to skip)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def load_map_frames(path: str, fmt: str, split: str | None) -> list:
    if fmt not in DATASET_FORMATS:
        raise InputError(f"unknown dataset format {fmt!r}; known: {', '.join(DATASET_FORMATS)}")
    if not Path(path).exists():
        raise DatasetError(f"dataset path {path} does not exist")
    dataset = read_dataset(path, fmt, split)
    if not dataset.mapping:
        raise DatasetError(f"{path}: split {split!r} has no mapping frames")
    from imloc.maps.readers.undistort import undistort_frame

    # The one undistortion step: every depth source (sensor, triangulated, fused) and the encoder see these
    # pinhole frames; the builder records it in the map (meta["created"]["undistorted"]).
    return [undistort_frame(f) for f in dataset.mapping]


def run(args: argparse.Namespace) -> int:
    from imloc.maps import builder

    out, budget, settings, mapping_conf = _checked_options(args)
    frames = load_map_frames(args.path, args.format, args.split)
    engine = make_engine(args.engine, args.workers, args.ray_address, args.ray_gpus)
    if args.ray_gpus:  # the actors hold a GPU each: the matcher's sessions run there
        mapping_conf["device"] = "cuda"
    if args.depth in ("triangulate", "fused"):
        from imloc.maps.depth.pipeline import mapping_conf as with_working_side

        mapping_conf = with_working_side(mapping_conf, settings.rgb_size if settings else None)
        frames = _estimated_depth_frames(args, frames, settings, out, mapping_conf, engine)

    finalize = None
    if args.models and args.retrieval != "none":  # describe with --retrieval, or the manifest's default model
        from imloc.maps.describe import describe_map

        def finalize(staging: Path) -> None:  # on the build engine: the cluster describes what it built
            describe_map(staging, args.models, name=args.retrieval, engine=engine, progress=not args.quiet)

    meta = {
        "preset": args.preset,
        "created": {
            "by": f"imloc-edge {_version()}",
            "source": {"path": str(args.path), "format": args.format, "split": args.split},
            "depth": args.depth,
        },
    }
    if "max_image_side" in mapping_conf:  # the size map images were matched at for their depth
        meta["created"]["mapping"] = {"max_image_side": mapping_conf["max_image_side"]}
    common = dict(workers=args.workers, progress=not args.quiet, finalize=finalize, engine=engine)
    try:
        if budget is not None:
            result = builder.pack_to_budget(frames, out, budget, meta=meta, depth_bits=args.depth_bits, **common)
        else:
            result = builder.pack(frames, out, settings, meta=meta, **common)
    finally:
        if engine.name == "ray":
            engine.close()
    _report(result, engine, described=finalize is not None)
    return 0


def _checked_options(args: argparse.Namespace) -> tuple[Path, int | None, object, dict]:
    """(output path, byte budget or None, the preset's settings or None, mapping config) after checking the
    options against each other (one InputError for a bad combination)."""
    if args.depth not in DEPTH_SOURCES:
        raise InputError(f"unknown depth source {args.depth!r}; known: {', '.join(DEPTH_SOURCES)}")
    if args.retrieval not in (None, "none") and not args.models:
        raise InputError("--retrieval needs --models DIR")
    out = Path(args.out)
    if out.is_dir():
        raise InputError(f"--out {out} is a folder; give a file name such as {out / 'scene.imloc'}")
    budget = parse_size(args.budget) if args.budget else None
    if args.depth_bits not in DEPTH_BITS_ALLOWED:
        raise InputError(f"--depth-bits must be one of {DEPTH_BITS_ALLOWED}, got {args.depth_bits}")
    if args.depth_range != "image" and not args.preset:
        raise InputError("--depth-range fixed needs --preset (the budget ladder stores each image's own range)")
    settings = replace(preset(args.preset), depth_bits=args.depth_bits, depth_range=args.depth_range) \
        if args.preset else None
    mapping_conf = {}
    if args.covisible_depths is not None:
        if args.depth == "sensor":
            raise InputError("--covisible-depths applies to --depth triangulate or fused")
        mapping_conf["covisibility"] = {"depth_range": tuple(args.covisible_depths)}
    if args.cache is not None and args.depth == "sensor":
        raise InputError("--cache applies to --depth triangulate or fused")
    return out, budget, settings, mapping_conf


def _estimated_depth_frames(args: argparse.Namespace, frames: list, settings, out: Path, mapping_conf: dict,
                            engine) -> list:
    """The frames with triangulated (or fused) depth behind their `load_depth()`."""
    from imloc.maps import depth as mapping

    # Contract (see docs/ARCHITECTURE.md, "Map format"): frames whose load_depth() gives estimated depth.
    estimated = mapping.triangulated_frames(
        frames,
        models_dir=args.models,
        progress=not args.quiet,
        depth_size=settings.depth_size if settings else None,
        stride=settings.stride if settings else 1,
        cache_dir=Path(args.cache) if args.cache else out.parent / f"{out.name}.depth-work",
        workers=args.workers,
        conf=mapping_conf,
        engine=engine,
    )
    if args.depth == "fused":  # imloc.maps.depth.fusion: why and what it measured
        from imloc.maps.depth.fusion import fused_frames

        estimated = fused_frames(frames, estimated)
    return estimated


def _report(result, engine, described: bool) -> None:
    if engine.name == "ray":  # the cluster's side of the build: actors, tasks, retries after a worker died
        print(f"imloc pack: {engine.summary()}", file=sys.stderr)
    per = result.num_bytes / max(result.num_images, 1)
    print(
        f"wrote {result.path}: {result.num_images} images, {format_size(result.num_bytes)} "
        f"({format_size(int(per))} per image); {result.settings.describe()}"
    )
    if not described:  # localize needs global descriptors: say so now, not at the first query
        print(f"imloc pack: warning: {result.path} has no retrieval descriptors (no --models, or --retrieval none); "
              f"`imloc localize` refuses it until `imloc describe {result.path} --models DIR` adds them",
              file=sys.stderr)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("imloc-edge")
    except Exception:  # not installed as a distribution (running from a checkout)
        return "unknown"
