"""`imloc bench accuracy DATASET --format F --split S`: the product's maps side by side with the baselines,
on the same queries, the same retrieval model and the same matcher.

Methods (`--methods`; matcher-dependent ones run once per `--matchers` entry, named METHOD/MATCHER):
  top1        pose of the top retrieved map image (structureless)
  interp      relative-pose interpolation from the top-K retrieved images (structureless)
  hloc        hloc-style structure-based map: pycolmap triangulation + 2D-3D pose (pycolmap, 12 px)
  full, micro, nano                the product's maps with the dataset's sensor depth
  full_tri, micro_tri, nano_tri    the product's maps with depth triangulated from the map images
  full_fused, micro_fused, nano_fused   triangulated depth where estimated, sensor depth elsewhere

One row per method: median translation / rotation error (failures count as infinite), recall at the
dataset's thresholds, false accepts (poses reported ok with an error above 5x the loosest threshold), map bytes,
median query time. Packed maps and exported models are cached in --work.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
from imloc.core.errors import ImlocError, InputError
from imloc.tools.common import DATASET_FORMATS, RETRIEVAL, ensure_map, ensure_models, matcher_models

BASELINES = ("top1", "interp", "hloc")
PRODUCT = ("full", "micro", "nano", "full_tri", "micro_tri", "nano_tri", "full_fused", "micro_fused", "nano_fused")
DEPTH_SUFFIXES = {"": "sensor", "tri": "triangulate", "fused": "fused"}
# full_fused: the most accurate full map on s25 and s50 (imloc.maps.depth.fusion, docs/RESULTS.md)
DEFAULT_METHODS = ["top1", "interp", "hloc", "full", "micro", "nano", "full_fused"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("accuracy", help="accuracy / map size of the product's maps vs baselines",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="dataset folder (or list file)")
    p.add_argument("--format", default="auto", help=f"dataset format ({', '.join(DATASET_FORMATS)})")
    p.add_argument("--split", default=None)
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, metavar="M",
                   help=f"of {', '.join(BASELINES + PRODUCT)} (default: {' '.join(DEFAULT_METHODS)})")
    p.add_argument("--matchers", nargs="+", default=["xfeat+mnn"], metavar="NAME",
                   help="matcher pipelines (default xfeat+mnn)")
    p.add_argument("--max-keypoints", type=int, default=None, help="keep the best N keypoints per image (all methods)")
    p.add_argument("--min-cossim", type=float, default=None, metavar="C",
                   help="mutual-NN matchers: minimum descriptor cosine similarity (all methods; default the matcher's)")
    p.add_argument("--topk", type=int, default=5, help="retrieved map images per query (default 5)")
    p.add_argument("--baseline-max-error", type=float, default=None, metavar="PX",
                   help="hloc baseline: query pose RANSAC threshold (default its 12 px)")
    p.add_argument("--max-queries", type=int, default=None, metavar="N", help="N queries spread over the split")
    p.add_argument("--work", type=Path, default=Path("out/bench-accuracy"), help="cache folder: maps, models, results")
    p.add_argument("--models", type=Path, default=None, help="models folder (default WORK/models, exported if missing)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="cumulative error curves of all methods")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def select_queries(queries: list, limit: int | None) -> list:
    if not limit or limit >= len(queries):
        return list(queries)
    return [queries[i] for i in np.unique(np.linspace(0, len(queries) - 1, limit).round().astype(int))]


def parse_methods(methods: list[str], matchers: list[str]) -> list[tuple[str, str | None]]:
    """[(method, matcher or None)] in the order given; unknown names are an InputError."""
    unknown = [m for m in methods if m not in BASELINES + PRODUCT]
    if unknown:
        raise InputError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(BASELINES + PRODUCT)}")
    out = []
    for m in dict.fromkeys(methods):
        out.extend([(m, None)] if m == "top1" else [(m, k) for k in matchers])
    return out


def needed_models(matchers: list[str], methods: list[str] = ()) -> list[str]:
    """The graphs the run needs: retrieval, the query matchers, and map building's (its fallback's too) where a
    method triangulates depth."""
    from imloc.maps.depth.config import default_conf as mapping
    from imloc.tools.cmd_export import fallback_models

    names = [n for m in matchers for n in matcher_models(m)]
    if any(DEPTH_SUFFIXES.get(m.partition("_")[2]) != "sensor" for m in methods if m in PRODUCT):
        names += [*matcher_models(mapping["matcher"]), *fallback_models()]
    return list(dict.fromkeys([RETRIEVAL, *names]))


def matching_options(args) -> dict:
    """Matcher options every method gets alike (product and baselines)."""
    out = {"max_keypoints": args.max_keypoints} if args.max_keypoints else {}
    if args.min_cossim is not None:  # one fixed threshold for every method: the product's strict pairs off
        out["min_cossim"] = args.min_cossim
        out["strict_cossim"] = None
    return out


def reuse_depth_work(tri_map: Path, fused_map: Path) -> None:
    """Copy the _tri map's triangulation cache (keyed by settings, covisible set and pose, so valid for
    the same preset and split) next to the fused map, which then skips re-estimating depth."""
    import shutil

    src, dst = Path(f"{tri_map}.depth-work"), Path(f"{fused_map}.depth-work")
    if src.is_dir() and not dst.exists() and not fused_map.exists():
        shutil.copytree(src, dst)


def run_product(method: str, matcher: str, args, dataset, queries: list, models: Path) -> dict:
    from imloc.runtime.localizer import Localizer
    from tqdm import tqdm

    preset, _, suffix = method.partition("_")
    depth = DEPTH_SUFFIXES[suffix]
    tag = _safe(f"{dataset.name}-{args.split or 'all'}-{preset}")
    map_path = args.work / "maps" / f"{tag}-{depth}.imloc"
    if depth == "fused":  # same triangulation as the _tri map: reuse its cached per-image estimates
        reuse_depth_work(args.work / "maps" / f"{tag}-triangulate.imloc", map_path)
    map_path = ensure_map(map_path, args.dataset, args.format, args.split, preset, depth, models, args.quiet)
    conf = {"device": args.device, "matcher": matcher, "retrieval": {"topk": args.topk}}
    if matching_options(args):
        conf["matching"] = matching_options(args)
    loc = Localizer(map_path, models, conf)
    t0, c0 = time.perf_counter(), time.process_time()
    loc.warm_up()  # map-side features once: per-query time is that of a running device
    warm_s, warm_cpu = time.perf_counter() - t0, time.process_time() - c0
    poses, times, cpu, statuses = {}, [], [], []
    for q in tqdm(queries, desc=f"{method}/{matcher}", unit="query", disable=args.quiet):
        image = q.load_image()
        c0 = time.process_time()
        res = loc.localize(image, q.camera)
        cpu.append(time.process_time() - c0)  # every thread's CPU seconds: what other jobs' load inflates least
        times.append(res.times["total"])
        statuses.append(res.status)
        if res.success:
            poses[q.name] = (res.R, res.t)
    return {"poses": poses, "times": times, "statuses": statuses, "map_bytes": map_path.stat().st_size,
            "map_images": len(loc.names), "extra": {"map": str(map_path), "warm_up_s": warm_s,
                                                    "warm_up_cpu_s": warm_cpu, "query_cpu_s": float(np.median(cpu))}}


def run_baselines(methods: list[str], matcher: str | None, args, dataset, queries: list, models: Path) -> dict:
    from imloc.tools.baselines.localizer import BaselineLocalizer
    from tqdm import tqdm

    conf = {"topk": args.topk, "matching": matching_options(args)}
    if args.baseline_max_error is not None:
        conf["structure"] = {"max_error_px": args.baseline_max_error}
    t0 = time.perf_counter()
    loc = BaselineLocalizer(dataset.mapping, models, matcher or "xfeat+mnn", tuple(methods), conf,
                            device=args.device, progress=not args.quiet)
    build_s = time.perf_counter() - t0
    runs = {m: {"poses": {}, "times": [], "statuses": []} for m in methods}
    label = "+".join(methods) + (f"/{matcher}" if matcher else "")
    for q in tqdm(queries, desc=label, unit="query", disable=args.quiet):
        for m, res in loc.localize(q.load_image(), q.camera).items():
            runs[m]["times"].append(res["time_s"])
            runs[m]["statuses"].append(res["status"])
            if res["status"] == "ok":
                runs[m]["poses"][q.name] = (res["R"], res["t"])
    for m in methods:
        sizes = loc.map_bytes(m)
        runs[m] |= {"map_bytes": sizes["total"], "map_images": len(dataset.mapping),
                    "extra": {"map_bytes_parts": sizes, "build_s": build_s}}
        if m == "hloc":
            c = loc.cloud
            runs[m]["extra"] |= {"points": c.num_points, "observations": c.num_observations,
                                 "mean_track_length": c.mean_track_length, "mean_reproj_px": c.mean_reproj_px,
                                 "map_pairs": len(c.pairs), "verified_matches": c.num_matches}
    return runs


def summarize_run(name: str, run: dict, dataset, queries: list) -> tuple[dict, object]:
    from imloc.tools.evaluation.metrics import compute_errors, summarize

    errors = compute_errors(run["poses"], [(q.name, q.R, q.t) for q in queries])
    s = summarize(errors, dataset.recall_thresholds or [(0.05, 5.0)])
    row = {"name": name, "median_trans_m": s["median_trans_m"], "median_rot_deg": s["median_rot_deg"],
           "recall": s["recall"], "map_bytes": int(run["map_bytes"]), "map_images": run["map_images"],
           "query_s": float(np.median(run["times"])) if run["times"] else None,
           "num_queries": s["num_queries"], "num_failed": s["num_missing"], "false_accepts": s["false_accepts"],
           "statuses": {k: run["statuses"].count(k) for k in sorted(set(run["statuses"]))}, **run["extra"],
           "per_query": {"names": errors.names, "trans_m": _finite(errors.trans_m), "rot_deg": _finite(errors.rot_deg),
                         "time_s": [float(t) for t in run["times"]]}}
    return row, errors


def run(args: argparse.Namespace) -> int:
    from imloc.core.geometry import scene_depth_from_poses
    from imloc.core.jsonio import emit_json
    from imloc.maps.readers import read_dataset

    check_options(args)
    plan = parse_methods(args.methods, args.matchers)
    dataset = read_dataset(args.dataset, args.format, args.split)
    args.format = dataset.format
    queries = select_queries(dataset.queries, args.max_queries)
    if not queries or not all(q.has_pose for q in queries):
        raise InputError(f"{args.dataset} split {args.split!r}: the benchmark needs queries with ground-truth poses")
    if not dataset.mapping:
        raise InputError(f"{args.dataset} split {args.split!r} has no mapping frames")
    models = args.models or args.work / "models"
    ensure_models(models, needed_models(args.matchers, args.methods), explicit=args.models is not None)

    runs: dict[str, dict] = {}
    for matcher in [None, *args.matchers]:  # baselines of one matcher share retrieval, features and matches
        group = [m for m, k in plan if m in BASELINES and k == matcher]
        if group:
            for m, r in run_baselines(group, matcher, args, dataset, queries, models).items():
                runs[m if matcher is None else f"{m}/{matcher}"] = r
    for method, matcher in plan:
        if method in PRODUCT:
            try:
                runs[f"{method}/{matcher}"] = run_product(method, matcher, args, dataset, queries, models)
            except ImlocError as e:  # e.g. a dataset without sensor depth: the row says why
                runs[f"{method}/{matcher}"] = {"error": str(e)}

    depth = scene_depth_from_poses(np.array([f.R for f in dataset.mapping]), np.array([f.t for f in dataset.mapping]))
    rows, curves = method_rows(plan, runs, args, dataset, queries, depth)
    out = {
        "benchmark": "accuracy",
        "dataset": dataset.name,
        "format": dataset.format,
        "split": args.split,
        "num_queries": len(queries),
        "num_map_images": len(dataset.mapping),
        "thresholds": [list(t) for t in dataset.recall_thresholds],
        "scene_depth": depth,  # from the map poses; median_trans_rel = median_trans_m / this
        "topk": args.topk,
        "matchers": args.matchers,
        "max_keypoints": args.max_keypoints,
        "min_cossim": args.min_cossim,
        "baseline_max_error_px": args.baseline_max_error,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, device {args.device}",
        "load_average": list(os.getloadavg()),
        "methods": rows,
    }
    if args.plot is not None:
        plot_cdf(curves, dataset, args.split, args.plot)
        out["plot"] = str(args.plot)
    print_table(rows, file=sys.stderr)
    emit_json(out, args.json)
    return 0


def check_options(args: argparse.Namespace) -> None:
    """One InputError for an option out of range or one that does not apply."""
    if args.min_cossim is not None and not -1.0 <= args.min_cossim <= 1.0:
        raise InputError(f"--min-cossim must be in [-1, 1], got {args.min_cossim}")
    if args.min_cossim is not None and any(m != "xfeat+mnn" for m in args.matchers):
        raise InputError("--min-cossim applies to the mutual-nearest-neighbour matcher (xfeat+mnn) only")
    if args.baseline_max_error is not None and not args.baseline_max_error > 0:
        raise InputError(f"--baseline-max-error must be positive, got {args.baseline_max_error}")
    if args.topk < 1:
        raise InputError(f"--topk must be at least 1, got {args.topk}")
    if args.max_queries is not None and args.max_queries < 1:
        raise InputError(f"--max-queries must be at least 1, got {args.max_queries}")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise InputError(f"--plot must name a .png file, got {args.plot}")


def method_rows(plan: list, runs: dict, args: argparse.Namespace, dataset, queries: list,
                depth: float | None) -> tuple[list[dict], dict]:
    """(one summary row per method, {method: per-query errors}); each method's poses written as hloc results."""
    from imloc.tools.evaluation.results import write_results

    rows, curves = [], {}
    options = "".join(f"-{k}{v}" for k, v in matching_options(args).items())  # keep runs with other options apart
    if args.baseline_max_error is not None:
        options += f"-baseline{args.baseline_max_error:g}px"
    results_dir = args.work / "results" / _safe(f"{dataset.name}-{args.split or 'all'}{options}")
    for method, matcher in plan:
        name = method if matcher is None else f"{method}/{matcher}"
        r = runs.get(name)
        if r is None and method == "top1":
            continue
        if "error" in r:
            rows.append({"name": name, "error": r["error"]})
            continue
        row, errors = summarize_run(name, r, dataset, queries)
        if depth and row["median_trans_m"] is not None:
            row["median_trans_rel"] = row["median_trans_m"] / depth
        path = results_dir / f"{_safe(name)}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_results(path, r["poses"])
        row["results"] = str(path)
        rows.append(row)
        curves[name] = errors
    return rows, curves


def _finite(values: np.ndarray) -> list:
    """JSON has no infinity: a failed query's error is null."""
    return [float(v) if np.isfinite(v) else None for v in values]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def print_table(rows: list[dict], file=sys.stdout) -> None:
    keys = next((list(r["recall"]) for r in rows if "recall" in r), [])
    head = f"{'method':<28} {'med dt':>9} {'rel':>7} {'med dR':>8} " + " ".join(f"{k:>12}" for k in keys) + \
        f" {'false ok':>8} {'map':>10} {'query':>8}"
    print(head, file=file)
    for r in rows:
        if "error" in r:
            print(f"{r['name']:<28} error: {r['error']}", file=file)
            continue
        dt = "-" if r["median_trans_m"] is None else f"{100 * r['median_trans_m']:.2f}cm"
        dr = "-" if r["median_rot_deg"] is None else f"{r['median_rot_deg']:.2f}°"
        rel = f"{100 * r['median_trans_rel']:.2f}%" if r.get("median_trans_rel") is not None else "-"
        rec = " ".join(f"{r['recall'][k]:>12.3f}" for k in keys)
        size = f"{r['map_bytes'] / 1e6:>8.3f}MB"
        print(f"{r['name']:<28} {dt:>9} {rel:>7} {dr:>8} {rec} {r['false_accepts']:>8} {size} {r['query_s']:>7.2f}s",
              file=file)


def plot_cdf(curves: dict, dataset, split: str | None, path: Path) -> None:
    """Cumulative translation and rotation error curves of every method (failures never count)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from imloc.tools.cmd_plot import error_axes

    thresholds = dataset.recall_thresholds or [(0.05, 5.0)]
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    finite_t = np.concatenate([e.trans_m[np.isfinite(e.trans_m)] for e in curves.values()] or [np.zeros(1)])
    finite_r = np.concatenate([e.rot_deg[np.isfinite(e.rot_deg)] for e in curves.values()] or [np.zeros(1)])
    max_t = max(2 * thresholds[0][0], float(np.percentile(finite_t, 90)) if len(finite_t) else 0)
    max_r = max(2 * thresholds[0][1], float(np.percentile(finite_r, 90)) if len(finite_r) else 0)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, err) in enumerate(curves.items()):
        n = len(err.names)
        # past the colour cycle (10 colours), change the line style so no two curves look alike
        style = {"color": colors[k % len(colors)], "linestyle": ("-", "--", ":")[(k // len(colors)) % 3]}
        for ax, values in ((ax_t, err.trans_m), (ax_r, err.rot_deg)):
            v = np.sort(values[np.isfinite(values)])
            y = np.arange(1, len(v) + 1) / n
            ax.step(np.r_[0, v, 1e9], np.r_[0, y, y[-1] if len(y) else 0], where="post", label=name, **style)
    error_axes(ax_t, ax_r, max_t, max_r, thresholds)
    ax_t.legend(loc="lower right", fontsize=7)
    n = len(next(iter(curves.values())).names) if curves else 0
    fig.suptitle(f"{dataset.name} {split or ''}: {n} queries")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)

