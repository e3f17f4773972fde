"""`imloc pack DATASET`: build a `.imloc` map from a dataset's mapping frames, at a preset
(full, micro, nano) or within a byte budget. The file at --out is replaced only on success (an existing file that
is not a map needs --force; an input, or a path inside the models folder or the dataset's image folders, is refused).
Distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV) are undistorted once to the pinhole the map stores, for every
--depth source; the map's metadata records it (created.undistorted). The same image file under two frame names is
an error. Triangulated depth is cached per image in OUT.depth-work while packing (a rerun after a failure or
Ctrl-C resumes from it) and removed once the map is written, unless --keep-cache or --cache DIR."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

from imloc.core.errors import DatasetError, InputError
from imloc.core.version import package_version
from imloc.maps.codecs import DEPTH_BITS_ALLOWED
from imloc.maps.engines import ENGINES, make_engine
from imloc.maps.presets import PRESETS, format_size, parse_size, preset
from imloc.maps.readers import read_dataset
from imloc.tools.common import DATASET_FORMATS
from imloc.tools.outputs import add_force_argument, check_output, claim, dataset_paths, file_id

DEPTH_SOURCES = ("sensor", "triangulate", "fused")  # fused: triangulated where estimated, sensor elsewhere
# what map building chose per image, named in the map as mapping.<key>_images: where the fallback matcher ran
# (mapping.fallback's thresholds), the fill took the few-view edge (mapping.densify), the depth was completed from
# covisible images (mapping.completion), the matches were taken larger (mapping.upsample)
CHOSEN = ("fallback", "wide_fill", "completed", "upsampled")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pack", help="build a map file from a dataset", description=__doc__)
    p.add_argument("path", help="dataset folder")
    p.add_argument("--format", required=True, metavar="|".join(DATASET_FORMATS), help="dataset format")
    p.add_argument("--split", default=None, metavar="SPLIT",
                   help="which images are queries, held out of the map. 7scenes: a folder of splits/ (s10, s25, "
                        "s50) with mapping.txt and queries.txt; colmap and kapture: a text file of query image names, "
                        "one per line (relative to DATA or absolute), every other image is mapped (without it a "
                        "COLMAP model goes into the map whole; a kapture's unposed records are the queries); "
                        "cambridge, list and kapture's mapping/ + query/ layout: none (train/test, roles or folders "
                        "say it)")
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
    p.add_argument("--max-image-side", type=int, default=None, metavar="PX",
                   help="--depth triangulate/fused: longest side map images are matched and triangulated at (default: "
                        "the preset's working side, 1.83x its RGB side: full 1024, micro 768; larger photos are "
                        "decoded reduced)")
    p.add_argument("--mapping", default=None, metavar="JSON",
                   help="--depth triangulate/fused: map-building options (imloc.maps.depth.config, checked strictly), "
                        'e.g. \'{"matcher": "disk+lightglue"}\' (a stronger matcher than queries use) or '
                        '\'{"covisibility": {"max_covisible": 10}}\'; the options above win over the same keys here')
    p.add_argument("--out", required=True, help="output map file (.imloc)")
    add_force_argument(p)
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
                        "rerun resumes from it, and it is kept (default: OUT.depth-work beside the map, removed once "
                        "the map is written)")
    p.add_argument("--keep-cache", action="store_true",
                   help="--depth triangulate/fused: keep OUT.depth-work after a successful pack (a later pack of "
                        "the same frames, another --depth included, re-uses its per-image results)")
    p.add_argument("--models", default=None, help="models folder (retrieval descriptors, depth by triangulation)")
    p.add_argument(
        "--retrieval",
        default=None,
        help="retrieval model for global descriptors (needs --models; default: the models' default, 'none' to skip)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def read_map_dataset(path: str, fmt: str, split: str | None):
    """The dataset to pack; DatasetError when it has no mapping frames or one image file under two names."""
    if fmt not in DATASET_FORMATS:
        raise InputError(f"unknown dataset format {fmt!r}; known: {', '.join(DATASET_FORMATS)}")
    if not Path(path).exists():
        raise DatasetError(f"dataset path {path} does not exist")
    dataset = read_dataset(path, fmt, split)
    if not dataset.mapping:
        raise DatasetError(f"{path}: split {split!r} has no mapping frames")
    check_distinct_images(dataset.mapping)
    if dataset.format == "colmap" and split is None:
        print(f"imloc pack: note: no --split: all {len(dataset.mapping)} registered images go into the map "
              "(--split FILE of query image names holds them out)", file=sys.stderr)
    return dataset


def load_map_frames(path: str, fmt: str, split: str | None) -> list:
    return undistorted(read_map_dataset(path, fmt, split).mapping)


def undistorted(frames: list) -> list:
    from imloc.maps.readers.undistort import undistort_frame

    # The one undistortion step: every depth source (sensor, triangulated, fused) and the encoder see these
    # pinhole frames; the builder records it in the map (meta["created"]["undistorted"]).
    return [undistort_frame(f) for f in frames]


def check_distinct_images(frames: list) -> None:
    """The same image file (by device and inode: links and other spellings count) under two frame names would be
    stored twice, with two poses: an error naming both."""
    seen: dict = {}
    for f in frames:
        key = file_id(f.image_path) or str(Path(f.image_path).resolve())
        if key in seen:
            raise DatasetError(f"map frames {seen[key].name} and {f.name} are the same image file "
                               f"({seen[key].image_path}, {f.image_path}); a map stores each image once: drop one")
        seen[key] = f


def run(args: argparse.Namespace) -> int:
    if args.depth not in DEPTH_SOURCES:
        raise InputError(f"unknown depth source {args.depth!r}; known: {', '.join(DEPTH_SOURCES)}")
    if args.retrieval not in (None, "none") and not args.models:
        raise InputError("--retrieval needs --models DIR")
    out = Path(args.out)
    if out.is_dir():
        raise InputError(f"--out {out} is a folder; give a file name such as {out / 'scene.imloc'}")
    if args.keep_cache and args.depth == "sensor":
        raise InputError("--keep-cache applies to --depth triangulate or fused")
    budget = parse_size(args.budget) if args.budget else None
    if args.depth_bits not in DEPTH_BITS_ALLOWED:
        raise InputError(f"--depth-bits must be one of {DEPTH_BITS_ALLOWED}, got {args.depth_bits}")
    if args.depth_range != "image" and not args.preset:
        raise InputError("--depth-range fixed needs --preset (the budget ladder stores each image's own range)")
    settings = replace(preset(args.preset), depth_bits=args.depth_bits, depth_range=args.depth_range) \
        if args.preset else None
    mapping_conf = mapping_options(args.mapping, args.depth)
    if args.covisible_depths is not None:
        if args.depth == "sensor":
            raise InputError("--covisible-depths applies to --depth triangulate or fused")
        mapping_conf["covisibility"] = {**mapping_conf.get("covisibility", {}),
                                        "depth_range": tuple(args.covisible_depths)}
    if args.max_image_side is not None:
        if args.depth == "sensor":
            raise InputError("--max-image-side applies to --depth triangulate or fused")
        if args.max_image_side < 32:
            raise InputError(f"--max-image-side must be at least 32 px, got {args.max_image_side}")
        mapping_conf["max_image_side"] = args.max_image_side
    if args.cache is not None and args.depth == "sensor":
        raise InputError("--cache applies to --depth triangulate or fused")
    dataset = read_map_dataset(args.path, args.format, args.split)
    inputs, folders = dataset_paths(dataset, args.path)
    folders.append(("models folder", args.models))
    cache = None
    if args.depth != "sensor":
        cache = Path(args.cache) if args.cache else out.parent / f"{out.name}.depth-work"
        check_output(cache, "cache", inputs, folders, option="--cache")
    with claim([(out, "map", "--out")], inputs, folders, args.force):
        engine = make_engine(args.engine, args.workers, args.ray_address, args.ray_gpus)
        try:
            result = _pack(args, out, undistorted(dataset.mapping), cache, settings, budget, mapping_conf, engine)
        except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the workers are stopped; say what is left
            kept = f"; the depth results so far stay in {cache} for a rerun" if cache and cache.is_dir() else ""
            raise type(e)(f"{out} {'is unchanged' if out.exists() else 'was not written'}{kept}") from None
        finally:
            if engine.name == "ray":
                engine.close()
    if engine.name == "ray":  # the cluster's side of the build: actors, tasks, retries after a worker died
        print(f"imloc pack: {engine.summary()}", file=sys.stderr)
    if not args.models or args.retrieval == "none":  # localize needs global descriptors: say so now
        print(f"imloc pack: warning: {result.path} has no retrieval descriptors (no --models, or --retrieval none); "
              f"`imloc localize` refuses it until `imloc describe {result.path} --models DIR` adds them",
              file=sys.stderr)
    per = result.num_bytes / max(result.num_images, 1)
    print(f"wrote {result.path}: {result.num_images} images, {format_size(result.num_bytes)} "
          f"({format_size(int(per))} per image); {result.settings.describe()}{_cache_note(args, cache)}")
    return 0


def mapping_options(text: str | None, depth: str) -> dict:
    """The `--mapping` JSON as a dict, checked against the map-building options now (an InputError naming the key),
    so a typo fails before any work."""
    if text is None:
        return {}
    if depth == "sensor":
        raise InputError("--mapping applies to --depth triangulate or fused")
    try:
        conf = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"--mapping: not JSON ({e.msg})") from None
    if not isinstance(conf, dict):
        raise InputError(f"--mapping must be a JSON object, got {text!r}")
    from imloc.maps.depth.config import merge

    merge(conf)
    return conf


def _pack(args: argparse.Namespace, out: Path, frames: list, cache: Path | None, settings, budget: int | None,
          mapping_conf: dict, engine):
    from imloc.maps import builder

    if args.ray_gpus:  # the actors hold a GPU each: the matcher's sessions run there
        mapping_conf["device"] = "cuda"

    if args.depth in ("triangulate", "fused"):
        from imloc.maps import depth as mapping
        from imloc.maps.depth.config import merge
        from imloc.maps.depth.pipeline import fallback_matcher, images_with
        from imloc.maps.depth.pipeline import mapping_conf as with_working_side

        mapping_conf = with_working_side(mapping_conf, settings.rgb_size if settings else None)
        if args.models is not None:  # decided once, so the map records what the build ran (without: one-line error)
            mapping_conf["fallback"] = {**mapping_conf.get("fallback", {}),
                                        "matcher": fallback_matcher(merge(mapping_conf), args.models)}

        # Contract (see docs/ARCHITECTURE.md, "Map format"): frames whose load_depth() gives estimated depth.
        estimated = mapping.triangulated_frames(
            frames,
            models_dir=args.models,
            progress=not args.quiet,
            depth_size=settings.depth_size if settings else None,
            stride=settings.stride if settings else 1,
            cache_dir=cache,
            workers=args.workers,
            conf=mapping_conf,
            engine=engine,
        )
        chosen = images_with(estimated, CHOSEN)
        if args.depth == "fused":  # imloc.maps.depth.fusion: why and what it measured
            from imloc.maps.depth.fusion import fused_frames

            estimated = fused_frames(frames, estimated)
        frames = estimated

    finalize = None
    if args.models and args.retrieval != "none":  # describe with --retrieval, or the manifest's default model
        from imloc.maps.describe import describe_map

        def finalize(staging: Path) -> None:  # on the build engine: the cluster describes what it built
            describe_map(staging, args.models, name=args.retrieval, engine=engine, progress=not args.quiet)

    meta = {
        "preset": args.preset,
        "created": {
            "by": f"imloc-edge {package_version()}",
            "source": {"path": str(args.path), "format": args.format, "split": args.split},
            "depth": args.depth,
        },
    }
    if "max_image_side" in mapping_conf:  # the size map images were matched at for their depth
        meta["created"]["mapping"] = {"max_image_side": mapping_conf["max_image_side"]}
    if args.depth in ("triangulate", "fused"):  # what map building chose where the models decide it
        meta["created"].setdefault("mapping", {})["fallback_matcher"] = mapping_conf["fallback"]["matcher"]
        meta["created"]["mapping"].update({f"{k}_images": chosen[k] for k in CHOSEN})
    if args.mapping:  # the options the user set, as given (the rest are the defaults of this version)
        meta["created"].setdefault("mapping", {})["options"] = json.loads(args.mapping)
    common = dict(workers=args.workers, progress=not args.quiet, finalize=finalize, engine=engine)
    if budget is not None:
        return builder.pack_to_budget(frames, out, budget, meta=meta, depth_bits=args.depth_bits, **common)
    return builder.pack(frames, out, settings, meta=meta, **common)


def _cache_note(args: argparse.Namespace, cache: Path | None) -> str:
    """The end of pack's last line: where the per-image depth cache went (removed unless kept or given)."""
    if cache is None or not cache.is_dir():
        return ""
    if args.cache or args.keep_cache:
        size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
        return f"; depth cache kept in {cache} ({format_size(size)})"
    shutil.rmtree(cache, ignore_errors=True)
    return f"; depth cache {cache} removed (--keep-cache keeps it)"
