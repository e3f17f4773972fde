"""`imloc bench depth`: map depth estimated from RGB alone (matching + 1-DoF triangulation) on 7-Scenes.

1. Depth quality on the first split's map images: the estimate against the Kinect depth (registered to the
   colour camera by the reader, downsized to the same grid by the builder's rule): median relative error
   where both are valid, completeness (share of the sensor-valid grid cells that got an estimate), and the
   same error at the triangulated keypoints before the grid fill. Time per image and per stage.
2. Localization per split with two maps that differ only in their depth (sensor vs triangulated), both
   through the runtime `Localizer` (same preset, matcher, retrieval): median errors and recalls.

Depth results are cached in WORK/depth-work (resumable); `--fresh` recomputes them so the timing is real.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np
from imloc.maps.errors import DatasetError, InputError

from .bench_runtime import DEFAULT_DATA, RECALL_THRESHOLDS, _finite, ensure_models


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("depth", help="depth by triangulation: quality vs Kinect, localization vs sensor depth",
                       description=__doc__)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="7-Scenes scene folder")
    p.add_argument("--splits", default="s25,s50", help="comma-separated splits (the first one is used for quality)")
    p.add_argument("--preset", default="micro", help="map preset: full | micro | nano")
    p.add_argument("--matcher", default=None, help="mapping matcher (default: imloc.runtime.mapping's)")
    p.add_argument("--max-covisible", type=int, default=None, help="matched views per map image")
    p.add_argument("--fill", default=None, help="depth grid fill: mesh | cells")
    p.add_argument("--min-inliers", type=int, default=None, help="inlier observations a depth needs")
    p.add_argument("--max-edge", type=float, default=None, help="mesh fill: longest triangle edge (image pixels)")
    p.add_argument("--topk", type=int, default=5, help="retrieval top-K of the localizer")
    p.add_argument("--loc-matcher", default=None, help="localizer matcher (default: the Localizer's)")
    p.add_argument("--loc-max-keypoints", type=int, default=None, help="localizer keypoints per image")
    p.add_argument("--work", type=Path, default=Path("out/bench-depth"), help="folder for maps, models, cache")
    p.add_argument("--models", type=Path, default=None, help="models folder (default WORK/models, exported if missing)")
    p.add_argument("--workers", type=int, default=None, help="processes for depth estimation (default: cores)")
    p.add_argument("--limit", type=int, default=None, help="only N queries per split (evenly spread)")
    p.add_argument("--no-localization", action="store_true", help="depth quality only")
    p.add_argument("--fresh", action="store_true", help="recompute cached depth (for honest timings)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def _mapping_conf(args) -> dict:
    conf: dict = {}
    if args.matcher:
        conf["matcher"] = args.matcher
    if args.max_covisible:
        conf["covisibility"] = {"max_covisible": args.max_covisible}
    if args.fill or args.max_edge:
        conf["densify"] = {k: v for k, v in (("fill", args.fill), ("max_edge", args.max_edge)) if v}
    if args.min_inliers:
        conf["triangulation"] = {"min_inliers": args.min_inliers}
    return conf


def depth_quality(frames, files: dict, stats: list[dict], wall_s: float, computed: int) -> dict:
    """Estimated vs sensor depth over the map images in `files` (index -> cached result)."""
    from imloc.maps import codecs
    from imloc.runtime.mapping import load_result

    rel, krel, completeness = [], [], []
    for i, path in files.items():
        res = load_result(path)
        est = res["depth"]
        h, w = est.shape
        sensor_full = frames[i].load_depth()
        sensor = codecs.resize_depth(sensor_full, w, h)
        both, have = (est > 0) & (sensor > 0), sensor > 0
        rel.append(np.abs(est[both] - sensor[both]) / sensor[both])
        completeness.append(both.sum() / max(have.sum(), 1))
        kp, kd = res["keypoints"], res["keypoint_depth"]
        ks = sensor_full[np.clip(np.rint(kp[:, 1]).astype(int), 0, sensor_full.shape[0] - 1),
                         np.clip(np.rint(kp[:, 0]).astype(int), 0, sensor_full.shape[1] - 1)] if len(kp) else kd
        ok = (kd > 0) & (ks > 0)
        krel.append(np.abs(kd[ok] - ks[ok]) / ks[ok])
    rel_all = np.concatenate(rel) if rel else np.zeros(0)
    krel_all = np.concatenate(krel) if krel else np.zeros(0)
    stage = {k: float(np.mean([s["times"][k] for s in stats])) for k in stats[0]["times"]} if stats else {}
    return {
        "median_rel_err": float(np.median(rel_all)) if len(rel_all) else None,
        "p90_rel_err": float(np.percentile(rel_all, 90)) if len(rel_all) else None,
        "within_5pct": float(np.mean(rel_all < 0.05)) if len(rel_all) else None,
        "completeness": float(np.mean(completeness)) if completeness else None,
        "keypoints": {"median_rel_err": float(np.median(krel_all)) if len(krel_all) else None,
                      "p90_rel_err": float(np.percentile(krel_all, 90)) if len(krel_all) else None,
                      "count_per_image": float(len(krel_all) / max(len(files), 1))},
        "grid_size": list(load_result(next(iter(files.values())))["depth"].shape[::-1]) if files else None,
        "images": len(files),
        "computed_now": computed,
        "s_per_image": wall_s / computed if computed else None,
        "stages_mean_s": stage,
        "dominant_stage": max(stage, key=stage.get) if stage else None,
        "mean_covisible": float(np.mean([s["covisible"] for s in stats])) if stats else None,
        "mean_matches": float(np.mean([s["matches"] for s in stats])) if stats else None,
    }


def _pack(frames, out: Path, preset_name: str, models: Path, quiet: bool, tag: str) -> None:
    from imloc.maps import builder
    from imloc.maps.presets import preset
    from imloc.runtime.retrieval import compute_map_descriptors

    if out.is_file():
        return
    out.parent.mkdir(parents=True, exist_ok=True)

    def finalize(staging: Path) -> None:
        compute_map_descriptors(staging, models, progress=not quiet)

    builder.pack(frames, out, preset(preset_name), meta={"preset": preset_name, "created": {"depth": tag}},
                 progress=not quiet, finalize=finalize)


def localize_all(map_path: Path, models: Path, queries, loc_conf: dict, quiet: bool, label: str) -> dict:
    from imloc.maps.geometry import pose_errors
    from imloc.maps.metrics import threshold_key
    from imloc.runtime.localizer import Localizer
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


def run(args: argparse.Namespace) -> int:
    import warnings

    from imloc.maps.readers import read_dataset
    from imloc.runtime.mapping import estimate_depths, load_result, merge, triangulated_frames
    from imloc.runtime.mapping.pipeline import depth_grid_size
    from imloc.tools.jsonout import emit_json

    if not (args.data / "frames").is_dir():
        raise DatasetError(f"7-Scenes data not found at {args.data} (pass --data or set IMLOC_7SCENES)")
    from imloc.maps.presets import PRESETS, preset

    if args.preset not in PRESETS:
        raise InputError(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}")
    settings = preset(args.preset)
    splits = [s for s in args.splits.split(",") if s]
    models = args.models or args.work / "models"
    conf = _mapping_conf(args)
    from imloc.runtime.localizer import default_conf as localizer_defaults

    for matcher in {merge(conf)["matcher"], args.loc_matcher or localizer_defaults["matcher"]}:
        ensure_models(models, matcher)
    depth_work = args.work / "depth-work"
    if args.fresh and depth_work.exists():
        shutil.rmtree(depth_work)

    out: dict = {"benchmark": "depth", "dataset": "7scenes-redkitchen", "preset": args.preset,
                 "depth_size": settings.depth_size, "mapping_conf": merge(conf),
                 "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "localization": []}
    loc_conf: dict = {"retrieval": {"topk": args.topk}}
    if args.loc_matcher:
        loc_conf["matcher"] = args.loc_matcher
    if args.loc_max_keypoints:
        loc_conf["matching"] = {"max_keypoints": args.loc_max_keypoints}
    out["localizer_conf"] = loc_conf
    jobs = []
    for k, split in enumerate(splits):
        ds = read_dataset(args.data, "7scenes", split)
        frames = sorted(ds.mapping, key=lambda f: f.name)
        targets = list(range(0, len(frames), settings.stride))
        # Results cached already (resume) are not re-timed: the wall time covers the images computed now.
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            before = set(depth_work.rglob("*.npz")) if depth_work.exists() else set()
            files = estimate_depths(frames, models, settings.depth_size, conf, depth_work, targets,
                                    workers=args.workers, progress=not args.quiet)
            computed = sum(p not in before for p in files.values())
        wall = time.perf_counter() - t0
        stats = [load_result(p)["stats"] for p in files.values()]
        if k == 0:
            out["depth"] = depth_quality(frames, files, stats, wall, computed) | {
                "split": split, "warnings": [str(w.message) for w in caught][:20]}
            w, h = depth_grid_size(frames[0].camera, settings.depth_size)
            out["depth"]["grid_size"] = [w, h]
        if args.no_localization:
            continue
        queries = ds.queries
        if args.limit:
            idx = np.unique(np.linspace(0, len(queries) - 1, args.limit).round().astype(int))
            queries = [queries[i] for i in idx]
        key = Path(next(iter(files.values()))).parent.name
        maps = {"sensor": args.work / f"7scenes-{split}-{args.preset}-sensor.imloc",
                "triangulate": args.work / f"7scenes-{split}-{args.preset}-triangulate-{key}.imloc"}
        _pack(frames, maps["sensor"], args.preset, models, args.quiet, "sensor")
        tri_frames = triangulated_frames(frames, models, progress=False, depth_size=settings.depth_size,
                                         work_dir=depth_work, conf=conf, stride=settings.stride)
        _pack(tri_frames, maps["triangulate"], args.preset, models, args.quiet, "triangulate")
        jobs.append((split, queries, maps))
    # Localization last: the Localizer's ONNX Runtime threads must not exist when the packer forks its pool.
    for split, queries, maps in jobs:
        for source, path in maps.items():
            row = localize_all(path, models, queries, loc_conf, args.quiet, f"{split}/{source}")
            out["localization"].append({"split": split, "depth": source} | row)
    targets_met = {}
    for split in splits:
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
    emit_json(_finite(out), args.json)
    return 0
