"""`imloc bench depth`: map depth estimated from RGB alone (matching + 1-DoF triangulation) against exact or
sensor depth, and (7-Scenes) localization with it.

Datasets: `--data DIR --format 7scenes|list|colmap|...` (the map images' depth is the reference: Kinect depth
on 7-Scenes, a list file's DEPTH column), or `--synthetic --scales 0.1,1,10` (the synthetic room, exact
depth; at scale s the world is s times larger: the scale-1 renders with translations and depths times s,
which is exactly what a uniformly scaled room renders to).

1. Depth quality per dataset (and scale), at each `--grids` preset's stored depth grid (the builder's
   downsizing rule): completeness (share of the reference-valid cells with an estimate) and relative error
   (median, p90, share under 1/2/5 %) for the cells holding a triangulated keypoint and for the fill between
   them, for the stored 8-bit log code, and for quantization alone (reference quantized and decoded); the
   keypoints themselves before any grid; each also per distance band (factors of the scene's median depth, or
   `--band-metres`). The covisible views the fixed `covisibility.depth_range` selects, judged at the true
   surface, beside those a range from the reference depth selects. `--plot`: error CDFs per band.
2. 7-Scenes only, per split: localization with two maps that differ only in their depth (sensor vs
   triangulated), both through the runtime `Localizer` (same preset, matcher, retrieval).

Depth results are cached in WORK/depth-work (resumable); `--fresh` recomputes them so the timing is real.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, InputError
from imloc.tools.bench_runtime import RECALL_THRESHOLDS, _finite
from imloc.tools.common import DEFAULT_DATA, RETRIEVAL, ensure_models, matcher_models


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("depth", help="triangulated map depth vs exact / sensor depth (+ 7-Scenes localization)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="dataset folder or list file (default 7-Scenes)")
    p.add_argument("--format", default="7scenes", help="dataset format: 7scenes, list, colmap, kapture, ..., auto")
    p.add_argument("--splits", default=None,
                   help="comma-separated splits (7-Scenes default s25,s50; the first one is used for quality)")
    p.add_argument("--synthetic", action="store_true", help="the synthetic room instead of --data")
    p.add_argument("--scales", default="0.1,1,10,100", help="synthetic room scales (1: a 6 x 5 x 3 m room)")
    p.add_argument("--synthetic-images", type=int, default=40, help="synthetic map images")
    p.add_argument("--synthetic-loop", type=int, default=40,
                   help="synthetic map images per loop of the room (40: 9 deg apart)")
    p.add_argument("--synthetic-size", default="640x480", help="synthetic image size WxH")
    p.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    p.add_argument("--grids", default="full,micro", help="presets whose stored depth grid the quality is measured at")
    p.add_argument("--band-factors", default="0.71,0.84,1,1.19,1.41",
                   help="distance band edges as factors of the scene's median reference depth")
    p.add_argument("--band-metres", default=None, help="distance band edges in metres instead (e.g. 1,2,4)")
    p.add_argument("--max-images", type=int, default=None, help="quality on N map images (evenly spread)")
    p.add_argument("--depth-range", default=None, metavar="MIN,MAX|scene",
                   help="covisibility depth range for the estimation (scene: reference depth's 2-98th percentile)")
    p.add_argument("--preset", default="micro", help="map preset of the 7-Scenes localization: full | micro | nano")
    p.add_argument("--matcher", default=None, help="mapping matcher (default: imloc.maps.depth's)")
    p.add_argument("--max-covisible", type=int, default=None, help="matched views per map image")
    p.add_argument("--fill", default=None, help="depth grid fill: mesh | cells")
    p.add_argument("--min-inliers", type=int, default=None, help="inlier observations a depth needs")
    p.add_argument("--inlier-deg", type=float, default=None,
                   help="triangulation inlier angle instead of the sparse default's 4 px (the method's rule: "
                        "--min-inliers 4 --inlier-deg 2)")
    p.add_argument("--max-edge", type=float, default=None, help="mesh fill: longest triangle edge (image pixels)")
    p.add_argument("--topk", type=int, default=5, help="retrieval top-K of the localizer")
    p.add_argument("--loc-matcher", default=None, help="localizer matcher (default: the Localizer's)")
    p.add_argument("--loc-max-keypoints", type=int, default=None, help="localizer keypoints per image")
    p.add_argument("--work", type=Path, default=Path("out/bench-depth"), help="folder for maps, models, cache")
    p.add_argument("--models", type=Path, default=None, help="models folder (default WORK/models, exported if missing)")
    p.add_argument("--workers", type=int, default=None, help="processes for depth estimation (default: cores)")
    p.add_argument("--limit", type=int, default=None, help="only N queries per split (evenly spread)")
    p.add_argument("--no-localization", action="store_true", help="depth quality only (always so off 7-Scenes)")
    p.add_argument("--fresh", action="store_true", help="recompute cached depth (for honest timings)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="error CDFs per distance band")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{what} must be comma-separated numbers, got {text!r}") from None


def _mapping_conf(args) -> dict:
    conf: dict = {}
    if args.matcher:
        conf["matcher"] = args.matcher
    if args.max_covisible:
        conf["covisibility"] = {"max_covisible": args.max_covisible}
    if args.fill or args.max_edge:
        conf["densify"] = {k: v for k, v in (("fill", args.fill), ("max_edge", args.max_edge)) if v}
    tri = {k: v for k, v in (("min_inliers", args.min_inliers), ("inlier_threshold_deg", args.inlier_deg)) if v}
    if tri:
        conf["triangulation"] = tri
    return conf


def _pack(frames, out: Path, preset_name: str, models: Path, quiet: bool, tag: str) -> None:
    from imloc.maps import builder
    from imloc.maps.describe import describe_map
    from imloc.maps.presets import preset

    if out.is_file():
        return
    out.parent.mkdir(parents=True, exist_ok=True)

    def finalize(staging: Path) -> None:
        describe_map(staging, models, progress=not quiet)

    builder.pack(frames, out, preset(preset_name), meta={"preset": preset_name, "created": {"depth": tag}},
                 progress=not quiet, finalize=finalize)


def localize_all(map_path: Path, models: Path, queries, loc_conf: dict, quiet: bool, label: str) -> dict:
    from imloc.core.geometry import pose_errors
    from imloc.runtime.localizer import Localizer
    from imloc.tools.evaluation.metrics import threshold_key
    from tqdm import tqdm

    loc = Localizer(map_path, models, loc_conf)
    loc.warm_up()
    trans, rot, statuses, secs = [], [], [], []
    for q in tqdm(queries, desc=f"localize {label}", unit="query", disable=quiet):
        res = loc.localize(q.load_image(), q.camera)
        dt, dr = pose_errors(res.R, res.t, q.R, q.t) if res.success else (np.inf, np.inf)
        trans.append(dt)
        rot.append(dr)
        statuses.append(res.status)
        secs.append(res.times["total"])
    trans, rot = np.array(trans), np.array(rot)
    return {
        "num_queries": len(queries),
        "num_localized": int(sum(s == "ok" for s in statuses)),
        "median_trans_m": float(np.median(trans)) if len(trans) else None,
        "median_rot_deg": float(np.median(rot)) if len(rot) else None,
        "recall": {threshold_key(t, d): float(np.mean((trans <= t) & (rot <= d))) for t, d in RECALL_THRESHOLDS},
        "median_query_s": float(np.median(secs)) if secs else None,
        "map_bytes": map_path.stat().st_size,
        "matcher": loc.conf["matcher"],
    }


class _ScaledDepth:
    """Depth loader of a frame in a world `scale` times larger."""

    def __init__(self, loader, scale: float):
        self.loader, self.scale = loader, scale

    def __call__(self) -> np.ndarray:
        return self.loader() * np.float32(self.scale)


def synthetic_frames(args) -> list:
    """Map frames (sorted by name) of the synthetic room at scale 1, rendered once into WORK (cached)."""
    from imloc.maps.readers import read_dataset
    from imloc.tools import synthetic

    try:
        w, h = (int(v) for v in args.synthetic_size.lower().split("x"))
    except ValueError:
        raise InputError(f"--synthetic-size must be WxH, got {args.synthetic_size!r}") from None
    n = int(args.synthetic_images)
    if n < 2:
        raise InputError(f"--synthetic-images must be at least 2, got {n}")
    loop = int(args.synthetic_loop)
    if loop < 2:
        raise InputError(f"--synthetic-loop must be at least 2, got {loop}")
    # Every 4th trajectory frame is a map image; texels matched to the resolution (300 per metre at 640 px).
    conf = {"frames_per_loop": 4 * loop, "texels_per_metre": round(300 * w / 640)}
    folder = args.work / f"synthetic-seed{args.seed}-{n}of{loop}-{w}x{h}"
    path = synthetic.make_synthetic_scene(folder, seed=args.seed, num_frames=4 * n, size=(w, h), conf=conf,
                                          progress=not args.quiet)
    return sorted(read_dataset(path, "list").mapping, key=lambda f: f.name)


def scaled(frames: list, scale: float) -> list:
    """The same views of a world `scale` times larger: translations and depths times scale, images as they are."""
    return [replace(f, t=np.asarray(f.t, np.float64) * scale, depth_loader=_ScaledDepth(f.depth_loader, scale))
            for f in frames]


def _datasets(args) -> list[tuple[str, list, dict]]:
    """[(name, map frames sorted by name, facts)] the quality is measured on."""
    if args.synthetic:
        scales = _floats(args.scales, "--scales")
        if not scales or min(scales) <= 0:
            raise InputError(f"--scales must be positive numbers, got {args.scales!r}")
        base = synthetic_frames(args)
        return [(f"synthetic-room@{s:g}", scaled(base, s), {"scale": s, "reference": "exact (rendered)"})
                for s in scales]
    from imloc.maps.readers import read_dataset

    split = _splits(args)[0]
    ds = read_dataset(args.data, args.format, split)
    frames = sorted(ds.mapping, key=lambda f: f.name)
    if not frames:
        raise DatasetError(f"dataset {args.data} has no map images")
    if any(f.depth_loader is None for f in frames):
        raise DatasetError(f"dataset {args.data} has map images without depth; the bench needs reference depth")
    name = f"{ds.name}-{split}" if split else ds.name
    return [(name, frames, {"reference": "sensor" if args.format == "7scenes" else "dataset depth"})]


def _splits(args) -> list[str | None]:
    if args.splits:
        return [s for s in args.splits.split(",") if s]
    return ["s25", "s50"] if args.format == "7scenes" else [None]


def _depth_range(text: str | None, refs: dict[int, np.ndarray]) -> tuple[float, float] | None:
    if text is None:
        return None
    if text == "scene":
        return _scene_range(refs)
    r = _floats(text, "--depth-range")
    if len(r) != 2 or not 0 < r[0] < r[1]:
        raise InputError(f"--depth-range must be MIN,MAX with 0 < MIN < MAX, or 'scene'; got {text!r}")
    return r[0], r[1]


def _scene_range(refs: dict[int, np.ndarray]) -> tuple[float, float]:
    """2nd-98th percentile of the valid reference depths (every 4th pixel)."""
    d = np.concatenate([r[::4, ::4][r[::4, ::4] > 0] for r in refs.values()])
    return float(np.percentile(d, 2)), float(np.percentile(d, 98))


def measure_dataset(name: str, frames: list, facts: dict, args, models: Path, conf: dict, grids: list[str],
                    depth_work: Path) -> tuple[dict, tuple]:
    """One dataset's quality report (JSON part) and its plot row."""
    from imloc.maps.depth import estimate_depths, load_result, merge
    from imloc.maps.depth.estimator import depth_grid_size
    from imloc.maps.depth.pipeline import scene_depth_range
    from imloc.maps.presets import preset
    from imloc.tools.depth_quality import DepthQuality, _range_json, band_edges, band_labels, covisibility_check
    from tqdm import tqdm

    targets = list(range(len(frames)))
    if args.max_images and args.max_images < len(frames):
        targets = np.unique(np.linspace(0, len(frames) - 1, args.max_images).round().astype(int)).tolist()
    refs = {i: frames[i].load_depth() for i in tqdm(targets, desc=f"{name}: reference depth", unit="image",
                                                     disable=args.quiet)}
    all_ref = np.concatenate([r[r > 0] for r in refs.values()])
    if not len(all_ref):
        raise DatasetError(f"{name}: the reference depth of the map images is all invalid")
    median = float(np.median(all_ref))
    conf = dict(conf)
    rng = _depth_range(args.depth_range, refs)
    if rng is None:  # what map building would use (poses, else a probe triangulation), resolved once for all grids
        rng = scene_depth_range(frames, models, merge(conf), preset(grids[0]).depth_size, depth_work, args.workers,
                                not args.quiet)
    conf["covisibility"] = {**conf.get("covisibility", {}), "depth_range": rng}
    merged = merge(conf)
    metres = _floats(args.band_metres, "--band-metres") if args.band_metres else None
    edges = band_edges(median, _floats(args.band_factors, "--band-factors"), metres)
    quality = DepthQuality(edges)
    covis = covisibility_check(frames, refs, merged["covisibility"],
                               {"used": merged["covisibility"]["depth_range"], "scene": _scene_range(refs)})
    timing, caught_all = {}, []
    for k, grid in enumerate(grids):
        settings = preset(grid)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            before = set(depth_work.rglob("*.npz")) if depth_work.exists() else set()
            files = estimate_depths(frames, models, settings.depth_size, conf, depth_work, targets,
                                    workers=args.workers, progress=not args.quiet)
            computed = sum(p not in before for p in files.values())
        caught_all += [str(w.message) for w in caught]
        wall = time.perf_counter() - t0
        stats = []
        for i, path in files.items():
            res = load_result(path)
            stats.append(res["stats"])
            gw, gh = depth_grid_size(frames[i].camera, settings.depth_size)
            if res["depth"].shape != (gh, gw):
                raise DatasetError(f"{frames[i].name}: depth grid {res['depth'].shape} is not the preset's {gh}x{gw}")
            if k == 0:  # keypoints are the same for every grid (only the fill depends on its size)
                quality.add_keypoints(refs[i], res["keypoints"], res["keypoint_depth"])
            quality.add_grid(grid, res["depth"], refs[i], res["keypoints"], res["keypoint_depth"])
        stage = {s: float(np.mean([st["times"][s] for st in stats])) for s in stats[0]["times"]} if stats else {}
        timing[grid] = {"computed_now": computed, "s_per_image": wall / computed if computed else None,
                        "stages_mean_s": stage}
    report = quality.report(None if metres else median)
    report["grids"] = {g: report["grids"][g] | {"depth_size": preset(g).depth_size, "timing": timing[g]}
                       for g in grids}
    first = [load_result(p)["stats"] for p in files.values()]
    out = {"dataset": name, **facts, "images": len(targets), "median_depth_m": median,
           "depth_p2_p98_m": list(_scene_range(refs)), "depth_bits": 8,
           "stored_range": "per image: min..max of its valid depth (codecs.stored_depth_range)",
           "covisibility_depth_range_m": _range_json(merged["covisibility"]["depth_range"]),
           "mean_covisible": float(np.mean([s["covisible"] for s in first])) if first else None,
           "mean_matches": float(np.mean([s["matches"] for s in first])) if first else None,
           "covisibility_check": covis, **report, "warnings": caught_all[:20]}
    return out, (name, quality.curves(), band_labels(edges, None if metres else median))


def summary_table(rows: list[dict]) -> str:
    """Markdown: one line per dataset and grid (errors are medians of |relative error|, in %)."""
    lines = ["| dataset | grid | completeness (kp cells + fill) | keypoints: median / p90 / <1 % | "
             "kp cells median | fill median / p90 | stored median | quantization median / p90 | views |",
             "|---|---|---|---|---|---|---|---|---|"]

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f}"

    for r in rows:
        kp = r["keypoints"]["error"]
        for g, q in r["grids"].items():
            lines.append(
                f"| {r['dataset']} | {g} {q['grid_size'][0]}x{q['grid_size'][1]} | {pct(q['completeness'])} "
                f"({pct(q['completeness_keypoint_cells'])} + {pct(q['completeness_fill_cells'])}) | "
                f"{pct(kp['median'])} / {pct(kp['p90'])} / {pct(kp['under_1pct'])} | "
                f"{pct(q['keypoint_cells']['median'])} | {pct(q['fill_cells']['median'])} / "
                f"{pct(q['fill_cells']['p90'])} | {pct(q['stored']['median'])} | {pct(q['quantization']['median'])} "
                f"/ {pct(q['quantization']['p90'])} | {r['mean_covisible'] or 0:.1f} |")
    return "\n".join(lines)


def band_table(rows: list[dict], grid: str) -> str:
    """Markdown: per dataset and distance band at one grid: completeness, median |relative error| (%) of the
    keypoints, of the grid estimate, of quantization alone."""
    lines = [f"| dataset | band | keypoints: triangulated / median | {grid}: completeness / median / p90 | "
             "quantization median |", "|---|---|---|---|---|"]

    def pct(v):
        return "-" if v is None else f"{100 * v:.2f}"

    for r in rows:
        q = r["grids"].get(grid)
        if q is None:
            continue
        for band, kp, g in zip(r["bands"], r["keypoints"]["bands"], q["bands"]):
            if not g["reference_cells"]:
                continue
            lines.append(f"| {r['dataset']} | {band['band']} | {pct(kp['triangulated_share'])} / "
                         f"{pct(kp['error']['median'])} | {pct(g['completeness'])} / {pct(g['estimate']['median'])} / "
                         f"{pct(g['estimate']['p90'])} | {pct(g['quantization']['median'])} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import cv2
    from imloc.core.jsonio import emit_json
    from imloc.maps.depth import merge
    from imloc.maps.presets import PRESETS, preset

    if not args.synthetic and args.format == "7scenes" and not (args.data / "frames").is_dir():
        raise DatasetError(f"7-Scenes data not found at {args.data} (pass --data or set IMLOC_7SCENES)")
    grids = [g for g in args.grids.split(",") if g]
    for name in [args.preset, *grids]:
        if name not in PRESETS:
            raise InputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    if not grids:
        raise InputError("--grids needs at least one preset")
    models = args.models or args.work / "models"
    conf = _mapping_conf(args)
    localize = not (args.no_localization or args.synthetic or args.format != "7scenes")
    # No OpenCV thread pool in this process (rendering, depth registration): the depth pool forks it, and a
    # child that inherits a live pool hangs in cv2.setNumThreads (seen on the second estimate_depths call).
    cv2.setNumThreads(1)
    datasets = _datasets(args)  # read (or render) first: a dataset error comes before any model export
    from imloc.runtime.localizer import default_conf as localizer_defaults

    for matcher in {merge(conf)["matcher"], *([args.loc_matcher or localizer_defaults["matcher"]] * localize)}:
        ensure_models(models, [*matcher_models(matcher), RETRIEVAL])
    depth_work = args.work / "depth-work"
    if args.fresh and depth_work.exists():
        shutil.rmtree(depth_work)
    out: dict = {"benchmark": "depth", "data": "synthetic room" if args.synthetic else str(args.data),
                 "format": None if args.synthetic else args.format, "grids": grids, "mapping_conf": merge(conf),
                 "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "datasets": []}
    plot_rows = []
    for name, frames, facts in datasets:
        row, curves = measure_dataset(name, frames, facts, args, models, conf, grids, depth_work)
        out["datasets"].append(row)
        plot_rows.append(curves)
    if args.plot:
        from imloc.tools.depth_quality import plot_cdfs

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_cdfs(plot_rows, args.plot)
        out["plot"] = str(args.plot)
    if localize:
        out |= localization(args, models, conf, depth_work, preset(args.preset))
    emit_json(_finite(out), args.json)
    if not args.quiet:
        print(summary_table(out["datasets"]), file=sys.stderr)
        print(band_table(out["datasets"], grids[-1]), file=sys.stderr)
    return 0


def localization(args, models: Path, conf: dict, depth_work: Path, settings) -> dict:
    """7-Scenes: per split, sensor-depth vs triangulated-depth maps through the runtime Localizer."""
    from imloc.maps.depth import estimate_depths, triangulated_frames
    from imloc.maps.readers import read_dataset

    loc_conf: dict = {"retrieval": {"topk": args.topk}}
    if args.loc_matcher:
        loc_conf["matcher"] = args.loc_matcher
    if args.loc_max_keypoints:
        loc_conf["matching"] = {"max_keypoints": args.loc_max_keypoints}
    out: dict = {"preset": args.preset, "localizer_conf": loc_conf, "localization": []}
    jobs = []
    for split in _splits(args):
        ds = read_dataset(args.data, "7scenes", split)
        frames = sorted(ds.mapping, key=lambda f: f.name)
        targets = list(range(0, len(frames), settings.stride))
        files = estimate_depths(frames, models, settings.depth_size, conf, depth_work, targets,
                                workers=args.workers, progress=not args.quiet)
        queries = ds.queries
        if args.limit:
            idx = np.unique(np.linspace(0, len(queries) - 1, args.limit).round().astype(int))
            queries = [queries[i] for i in idx]
        key = Path(next(iter(files.values()))).parent.name
        maps = {"sensor": args.work / f"7scenes-{split}-{args.preset}-sensor.imloc",
                "triangulate": args.work / f"7scenes-{split}-{args.preset}-triangulate-{key}.imloc"}
        _pack(frames, maps["sensor"], args.preset, models, args.quiet, "sensor")
        tri_frames = triangulated_frames(frames, models, progress=False, depth_size=settings.depth_size,
                                         cache_dir=depth_work, conf=conf, stride=settings.stride)
        _pack(tri_frames, maps["triangulate"], args.preset, models, args.quiet, "triangulate")
        jobs.append((split, queries, maps))
    # Localization last: the Localizer's ONNX Runtime threads must not exist when the packer forks its pool.
    for split, queries, maps in jobs:
        for source, path in maps.items():
            row = localize_all(path, models, queries, loc_conf, args.quiet, f"{split}/{source}")
            out["localization"].append({"split": split, "depth": source} | row)
    targets_met = {}
    for split in _splits(args):
        rows = {r["depth"]: r for r in out["localization"] if r["split"] == split}
        if len(rows) == 2 and rows["sensor"]["median_trans_m"] is not None:
            s, t = rows["sensor"], rows["triangulate"]
            targets_met[split] = {
                "trans_ratio_triangulate_over_sensor": t["median_trans_m"] / s["median_trans_m"],
                "rot_ratio_triangulate_over_sensor": t["median_rot_deg"] / s["median_rot_deg"],
                "at_least_as_accurate": bool(t["median_trans_m"] <= s["median_trans_m"]
                                             and t["median_rot_deg"] <= s["median_rot_deg"]),
            }
    out["targets"] = targets_met
    return out
