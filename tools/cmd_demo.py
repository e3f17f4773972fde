"""`imloc demo`: the whole pipeline on a synthetic room with exact ground truth, from a bare install.

Steps (each cached in the work folder, so a second run only localizes again):
  1. scene        render the synthetic room (`imloc.tools.synthetic`) as a `list` dataset
  2. models       export the shipped models if the models folder lacks them (`imloc.export`)
  3. pack         micro and nano maps of the mapping frames (`imloc.maps.builder`)
  4. retrieval    global descriptors of every map image (`imloc.runtime.retrieval`)
  5. localize     held-out query frames against each map (`imloc.runtime.localizer.Localizer`)
  6. evaluate     results files (hloc format) scored against the exact poses like `imloc eval` does, a table,
                  an error-CDF PNG (`imloc plot cdf`) and a PNG of one query's matches

Outputs in the work folder: summary.json, results/{micro,nano}.txt, synthetic_room_queries.txt (the localized
queries as a `list` dataset: `imloc eval results/micro.txt synthetic_room_queries.txt --format list` reproduces
the table), error_cdf.png, matches.png.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from imloc.core.atomic import atomic_open
from imloc.core.errors import ImlocError, InputError
from imloc.core.jsonio import emit_json
from imloc.tools import common
from imloc.tools.outputs import add_force_argument, claim

default_conf = {
    "frames": 160,  # rendered frames: every 4th is a mapping image, those at offset 2 are queries
    "queries": 20,  # held-out queries localized per map (spread evenly over the trajectory)
    "size": (640, 480),
    "seed": 0,
    "presets": ("micro", "nano"),
    "matcher": None,  # None: the Localizer's default (what `imloc localize` runs), like every other option
    "export_keypoints": 1024,  # keypoints of an extractor the demo exports itself (its scene is small and sharp)
    "recall": (0.05, 5.0),  # metres, degrees
}




def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on a synthetic scene and print its accuracy",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default=None,
                   help=f"work folder, all cached there (default {default_workdir()})")
    p.add_argument("--matcher", default=None, help="matcher pipeline (default: the localizer's, xfeat+mnn)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="ONNX Runtime device (default %(default)s)")
    p.add_argument("--models", default=None, help="models folder to use (default: WORKDIR/models, exported if missing)")
    p.add_argument("--frames", type=int, default=default_conf["frames"], help="rendered frames (default %(default)s)")
    p.add_argument("--queries", type=int, default=default_conf["queries"], help="queries per map (default %(default)s)")
    p.add_argument("--size", default="640x480", help="image size WxH (default %(default)s)")
    p.add_argument("--keypoints", type=int, default=default_conf["export_keypoints"],
                   help="keypoints of the extractor the demo exports (default %(default)s; ignored with --models)")
    p.add_argument("--seed", type=int, default=default_conf["seed"], help="scene seed (default %(default)s)")
    p.add_argument("--json", default=None, help="also write the summary to this JSON file")
    add_force_argument(p)
    p.set_defaults(func=run)


def default_workdir() -> Path:
    """The user's cache folder ($XDG_CACHE_HOME or ~/.cache, /imloc/demo): the demo writes about 140 MB,
    which belongs neither in the current folder nor in a checkout."""
    from imloc.core.userdirs import user_cache

    return user_cache("demo")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must look like 640x480, got {text!r}") from None
    if w < 64 or h < 64:
        raise InputError(f"--size {text} is too small (at least 64x64)")
    return w, h


def _step(title: str) -> None:
    print(f"[demo] {title}", flush=True)


def run(args: argparse.Namespace) -> int:
    from imloc.runtime.localizer import default_conf as localizer_defaults
    from imloc.runtime.sessions import select_providers

    conf = {**default_conf, "frames": args.frames, "queries": args.queries, "size": _parse_size(args.size),
            "seed": args.seed, "matcher": args.matcher or localizer_defaults["matcher"],
            "topk": localizer_defaults["retrieval"]["topk"], "export_keypoints": args.keypoints}
    if conf["export_keypoints"] < 64:
        raise InputError(f"--keypoints must be at least 64, got {conf['export_keypoints']}")
    if conf["frames"] < 8 or conf["queries"] < 1:
        raise InputError(f"--frames must be at least 8 and --queries at least 1, "
                         f"got {conf['frames']} and {conf['queries']}")
    select_providers(args.device)  # an unusable device fails now
    work = Path(args.workdir) if args.workdir else default_workdir()
    # a folder of the user's that is not a demo work folder is not written into without --force
    outputs = [(work, "demo", "--workdir"), (args.json, "json", "--json")]
    with claim(outputs, folders=[("models folder", args.models)], force=args.force):
        return run_demo(args, conf, work)


def run_demo(args: argparse.Namespace, conf: dict, work: Path) -> int:
    print(f"[demo] work folder {work}, matcher {conf['matcher']}, top-{conf['topk']} retrieval", flush=True)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    _step("1/6 synthetic scene")
    scene_list = make_scene(work, conf)

    _step("2/6 models")
    models_dir = Path(args.models) if args.models else work / "models"
    ensure_models(models_dir, conf["matcher"], explicit=args.models is not None, keypoints=conf["export_keypoints"])

    _step("3/6 pack maps")
    maps = {preset: pack_map(scene_list, work / "maps" / f"{preset}.imloc", preset) for preset in conf["presets"]}

    _step("4/6 retrieval descriptors")
    for path in maps.values():
        ensure_descriptors(path, models_dir, args.device)

    _step("5/6 localize queries")
    queries_list = work / "synthetic_room_queries.txt"  # its stem titles the CDF plot
    queries = select_queries(scene_list, conf["queries"], queries_list)
    runs, localizers = {}, {}
    for preset, path in maps.items():
        localizers[preset], runs[preset] = localize_all(path, models_dir, queries.queries, conf, args.device, preset)

    _step("6/6 evaluate")
    result_files = write_results(runs, work / "results")
    summary = evaluate(runs, result_files, queries, maps, conf)
    print_table(summary)
    first = conf["presets"][0]
    plots = write_plots(work, result_files, queries_list, localizers[first], runs[first])
    summary["plots"] = {k: str(v) for k, v in plots.items()}
    summary["total_seconds"] = time.perf_counter() - t_start
    out = work / "summary.json"
    for path in {out, Path(args.json) if args.json else out}:
        emit_json(summary, path, echo=False)
    print(f"plots: {', '.join(str(p) for p in plots.values())}; summary: {out} "
          f"({summary['total_seconds']:.0f} s in all)")
    return 0


# ---------------------------------------------------------------- steps


def make_scene(work: Path, conf: dict) -> Path:
    from imloc.tools.synthetic import make_synthetic_scene

    # A fixed walking speed (one loop per 160 frames): fewer frames cover less of the room, at the same baselines.
    return make_synthetic_scene(work / "scene", seed=conf["seed"], num_frames=conf["frames"], size=conf["size"],
                                conf={"frames_per_loop": 160})


def missing_models(models_dir: Path, matcher: str) -> list[str]:
    """Models the demo needs that `models_dir` lacks: the matcher pipeline's graphs and a retrieval model."""
    return common.missing_models(models_dir, [*common.matcher_models(matcher), common.RETRIEVAL])


def ensure_models(models_dir: Path, matcher: str, explicit: bool, keypoints: int = default_conf["export_keypoints"]):
    """Export what the demo needs into `models_dir` unless it is there already (a given --models must be
    complete). Extractors get `keypoints` keypoints: the matcher's cost grows with K^2."""
    common.ensure_models(models_dir, [*common.matcher_models(matcher), common.RETRIEVAL], explicit=explicit,
                         keypoints=keypoints, why=f" for matcher {matcher}")


def pack_map(scene_list: Path, out: Path, preset: str) -> Path:
    """Pack the scene's mapping frames at `preset`; an existing map newer than the scene is reused."""
    if out.is_file() and out.stat().st_mtime >= scene_list.stat().st_mtime:
        return out
    from imloc.maps import builder, presets, readers
    frames = readers.read_dataset(scene_list, "list").mapping
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"preset": preset, "created": {"by": "imloc demo", "source": {"path": str(scene_list), "format": "list"}}}
    # One process: the frames are few and small, and forking after the export loaded torch can hang.
    builder.pack(frames, out, presets.preset(preset), meta=meta, workers=1, progress=True)
    return out


def ensure_descriptors(map_path: Path, models_dir: Path, device: str) -> None:
    from imloc.maps.describe import describe_map
    from imloc.runtime import retrieval
    from imloc.runtime.manifest import read_manifest
    from imloc.runtime.mapfile.reader import open_map

    with open_map(map_path) as reader:
        have = set(reader.descriptor_sets)
    name = retrieval.default_retrieval_name(read_manifest(models_dir))
    if name not in have:
        describe_map(map_path, models_dir, name, progress=True, providers=device)


def select_queries(scene_list: Path, num: int, out: Path):
    """`num` query frames spread evenly over the trajectory, also written as a `list` dataset of their own
    (`out`), so that `imloc eval` and `imloc plot cdf` score exactly the queries the demo localized."""
    from imloc.maps import readers
    frames = readers.read_dataset(scene_list, "list").queries
    if not frames:
        raise ImlocError(f"synthetic scene {scene_list} has no query frames")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(num, len(frames))).round().astype(int))
    names = {frames[i].name for i in pick}
    prefix = os.path.relpath(scene_list.parent, out.parent)
    lines = []
    for line in scene_list.read_text().splitlines():
        f = line.split()
        if len(f) > 3 and f[0] == "query" and f[1] in names:  # image (3rd) and depth (last) paths move
            f[2], f[-1] = os.path.join(prefix, f[2]), os.path.join(prefix, f[-1])
            lines.append(" ".join(f))
    with atomic_open(out) as f:
        f.write("# queries localized by imloc demo (list format)\n" + "\n".join(lines) + "\n")
    return readers.read_dataset(out, "list")


def localize_all(map_path: Path, models_dir: Path, queries: list, conf: dict, device: str, label: str):
    """(localizer, [(query frame, Result)]) for every query against one map."""
    from imloc.runtime import localizer
    from tqdm import tqdm
    loc = localizer.Localizer(map_path, models_dir, {"device": device, "matcher": conf["matcher"]})
    loc.warm_up()  # map-side features once, so per-query times are those of a running device
    results = []
    for frame in tqdm(queries, desc=f"localize on {label}", unit="query"):
        results.append((frame, loc.localize(frame.load_image(), frame.camera)))
    return loc, results


def write_results(runs: dict, folder: Path) -> dict[str, Path]:
    """One hloc-style results file per map (localized queries only: failures are missing lines)."""
    from imloc.tools.evaluation import results as results_mod
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for preset, results in runs.items():
        paths[preset] = folder / f"{preset}.txt"
        results_mod.write_results(paths[preset], {f.name: (r.R, r.t) for f, r in results if r.success})
    return paths


def evaluate(runs: dict, result_files: dict, queries, maps: dict, conf: dict) -> dict:
    """Per map: size, median errors, recall and median time per query (failures count as infinite errors),
    scored from the results files the way `imloc eval` scores them."""
    from imloc.tools import cmd_eval
    from imloc.tools.evaluation import metrics
    threshold = tuple(conf["recall"])
    rows = {}
    for preset, results in runs.items():
        errors = cmd_eval.evaluate_file(result_files[preset], queries)
        summary = metrics.summarize(errors, [threshold])
        rows[preset] = {
            "map_kb": maps[preset].stat().st_size / 1000,
            "num_images": _num_images(maps[preset]),
            **summary,
            "recall_at_threshold": summary["recall"][metrics.threshold_key(*threshold)],
            "median_time_s": float(np.median([r.times["total"] for _, r in results])),
            "statuses": {s: sum(r.status == s for _, r in results) for s in sorted({r.status for _, r in results})},
            "names": errors.names,
            "trans_m": errors.trans_m.tolist(),
            "rot_deg": errors.rot_deg.tolist(),
            "results": str(result_files[preset]),
            "failed": {f.name: r.status for f, r in results if not r.success},
        }
    return {"recall_threshold": list(threshold), "matcher": conf["matcher"], "topk": conf["topk"], "maps": rows}


def _num_images(path: Path) -> int:
    from imloc.runtime.mapfile.reader import open_map

    with open_map(path) as reader:
        return len(reader.images)


def print_table(summary: dict) -> None:
    max_dt, max_dr = summary["recall_threshold"]
    recall_head = f"recall {max_dt * 100:g}cm/{max_dr:g}deg"
    print(f"matcher {summary['matcher']}, top-{summary['topk']} retrieval (the localizer's defaults unless given)")
    head = (f"{'map':<6} {'images':>6} {'size KB':>9} {'localized':>9} {'median dt':>10} {'median dR':>10} "
            f"{recall_head:>17} {'time/query':>10}")
    print(head)
    print("-" * len(head))
    for preset, r in summary["maps"].items():
        dt = "-" if r["median_trans_m"] is None else f"{r['median_trans_m'] * 100:.2f} cm"
        dr = "-" if r["median_rot_deg"] is None else f"{r['median_rot_deg']:.2f} deg"
        ms = f"{r['median_time_s'] * 1000:.0f} ms"
        done = f"{r['num_queries'] - len(r['failed'])}/{r['num_queries']}"
        print(f"{preset:<6} {r['num_images']:>6} {r['map_kb']:>9.1f} {done:>9} {dt:>10} {dr:>10} "
              f"{r['recall_at_threshold']:>17.2f} {ms:>10}")
    for preset, r in summary["maps"].items():
        if r["failed"]:  # failures count as infinite errors above; say which and why
            print(f"{preset}: not localized: " + ", ".join(f"{n} ({s})" for n, s in r["failed"].items()))
    print("(KB = 1000 bytes; '-': half or more of the queries failed (infinite median); time: median per query)")


def write_plots(work: Path, result_files: dict, queries_list: Path, loc, results: list) -> dict[str, Path]:
    """Error CDF of every map (`imloc plot cdf`), and one query's matches to its top map image."""
    from imloc.tools import cmd_plot  # the command itself, not the CLI (which imports every command, this one too)

    cdf = work / "error_cdf.png"
    argv = ["plot", "cdf", *map(str, result_files.values()), "--dataset", str(queries_list), "--format", "list",
            "--labels", *result_files, "--out", str(cdf)]
    parser = argparse.ArgumentParser(prog="imloc")
    cmd_plot.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    args.func(args)  # errors propagate as ImlocError, like every other step
    frame, result = next(((f, r) for f, r in results if r.success), results[0])
    return {"error_cdf": cdf, "matches": draw_query_matches(loc, frame, result, work / "matches.png")}


def draw_query_matches(loc, frame, result, path: Path) -> Path:
    """Match the query to its best retrieved map image again and draw the matches; inliers are those the
    estimated pose reprojects within the RANSAC threshold (none when the query was not localized)."""
    from imloc.runtime import lifting
    from imloc.runtime.matching import rescale_xy
    from imloc.tools import demo_plots

    image, camera = loc.prepare(frame.load_image(), frame.camera)
    if not result.retrieved:
        raise ImlocError(f"query {frame.name} retrieved no map image: nothing to draw")
    index = loc.names.index(result.retrieved[0][0])
    matches = loc.matcher.match(loc.matcher.extract_query(image), index)
    im = loc.reader.images[index]
    points, valid = lifting.lift(matches.map_xy, loc.maps.depth(index), loc.reader.rgb_camera(index),
                                 loc.reader.depth_camera(index), im.R, im.t, loc.conf["lifting"])
    inliers = np.zeros(len(matches), bool)
    if result.success and valid.any():
        cam = (points[valid] @ np.asarray(result.R).T) + np.asarray(result.t)
        proj = cam[:, :2] / cam[:, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
        err = np.linalg.norm(proj - matches.query_xy[valid], axis=1)
        inliers[np.nonzero(valid)[0]] = (cam[:, 2] > 0) & (err < loc.conf["ransac"]["max_reproj_error"])
    caption = (f"query {frame.name} -> map {im.name}: {int(inliers.sum())} inliers of {len(matches)} matches "
               f"({result.status})")
    photo = frame.load_image()  # drawn as taken: the matches go back from the working size to its pixels
    query_xy = rescale_xy(matches.query_xy, image.shape[1::-1], photo.shape[1::-1])
    return demo_plots.draw_matches(photo, loc.maps.rgb(index), query_xy, matches.map_xy, inliers, path, caption)
