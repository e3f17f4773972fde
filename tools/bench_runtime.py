"""`imloc bench runtime`: end-to-end accuracy and per-stage latency of the torch-free localizer on
7-Scenes (default split s25, micro map, top-5 retrieval, the default matcher).

Packs the map (sensor depth, the models' default retrieval descriptors) and exports the models into
the work folder when they are missing. Map-side features are extracted for every map image before
timing (`--no-warm-up` times a cold cache instead); the warm-up time and cache size are reported.
Cold start (`cold_start`): a fresh Python process imports the runtime, creates the Localizer's sessions and
localizes the first query without warm-up (its map-side features extracted on the way), each step timed.
With PoseLib installed, its RANSAC runs on the very same 2D-3D sets for a time/accuracy ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, InputError
from imloc.tools.common import DEFAULT_DATA, RETRIEVAL, ensure_map, ensure_models, matcher_models

RECALL_THRESHOLDS = [(0.02, 2.0), (0.05, 5.0), (0.10, 10.0)]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runtime", help="localizer accuracy and per-stage latency on 7-Scenes", description=__doc__)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="7-Scenes scene folder")
    p.add_argument("--split", default="s25")
    p.add_argument("--preset", default="micro", help="map preset: full | micro | nano")
    p.add_argument("--topk", type=int, default=5)
    p.add_argument("--matcher", default=None, help="matching pipeline (default: the Localizer's)")
    p.add_argument("--work", type=Path, default=Path("out/bench-runtime"), help="folder for the map and models")
    p.add_argument("--models", type=Path, default=None, help="models folder (default WORK/models, exported if missing)")
    p.add_argument("--map", type=Path, default=None, help="map file (default WORK/7scenes-SPLIT-PRESET.imloc)")
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--config", default=None, help="extra Localizer config (JSON text or .json file)")
    p.add_argument("--limit", type=int, default=None, help="only the first N queries (evenly spread)")
    p.add_argument("--no-warm-up", action="store_true", help="time with a cold map-feature cache")
    p.add_argument("--no-poselib", action="store_true", help="skip the PoseLib comparison")
    p.add_argument("--no-cold-start", action="store_true", help="skip the cold-start run (a fresh process)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def _median(values) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


def poselib_ransac(corr: dict, max_error: float) -> tuple[np.ndarray, np.ndarray, float, int]:
    """PoseLib's LO-RANSAC on the same 2D-3D set: (R, t, seconds, inliers)."""
    import poselib

    cam = corr["camera"]
    K = cam.K
    camera = {"model": "PINHOLE", "width": cam.width, "height": cam.height,
              "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    t0 = time.perf_counter()
    pose, info = poselib.estimate_absolute_pose(corr["points2d"], corr["points3d"], camera,
                                                {"max_reproj_error": max_error}, {})
    dt = time.perf_counter() - t0
    return pose.R, pose.t, dt, int(info["num_inliers"])


# Run in a fresh interpreter, so that the import time is the one a device pays at start-up.
_COLD_START = """
import json, sys, time
t0 = time.perf_counter()
from imloc.core.geometry import Camera
from imloc.runtime.localizer import Localizer
t1 = time.perf_counter()
map_path, models, conf, image, camera = json.loads(sys.argv[1])
loc = Localizer(map_path, models, conf)
t2 = time.perf_counter()
res = loc.localize(image, Camera.from_dict(camera))
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "sessions_s": t2 - t1, "first_pose_s": t3 - t2, "total_s": t3 - t0,
                  "first_status": res.status, "first_times": res.times}))
"""


def measure_cold_start(map_path: Path, models: Path, conf: dict, image: Path, camera) -> dict:
    """Seconds a fresh process spends importing the runtime, creating the sessions and localizing one query
    (`image` with `camera`), plus the process start itself (`process_s`: interpreter start-up included)."""
    import subprocess
    import sys

    payload = json.dumps([str(map_path), str(models), conf, str(image), camera.to_dict()])
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _COLD_START, payload], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise InputError(f"cold-start run failed: {last}")
    return json.loads(proc.stdout.strip().splitlines()[-1]) | {"process_s": wall}


def run(args: argparse.Namespace) -> int:
    from imloc.core.geometry import pose_errors
    from imloc.core.jsonio import emit_json
    from imloc.maps.readers import read_dataset
    from imloc.runtime.localizer import STAGES, Localizer
    from imloc.tools.cmd_localize import load_config
    from imloc.tools.evaluation.metrics import threshold_key
    from tqdm import tqdm

    if not (args.data / "frames").is_dir():
        raise DatasetError(f"7-Scenes data not found at {args.data} (pass --data or set IMLOC_7SCENES)")
    models = args.models or args.work / "models"
    map_path = args.map or args.work / f"7scenes-{args.split}-{args.preset}.imloc"
    from imloc.runtime.localizer import default_conf

    ensure_models(models, [*matcher_models(args.matcher or default_conf["matcher"]), RETRIEVAL])
    ensure_map(map_path, args.data, "7scenes", args.split, args.preset, "sensor", models, args.quiet)

    conf = load_config(args.config)
    conf.update(device=args.device, threads=args.threads, keep_correspondences=True)
    conf.setdefault("retrieval", {})["topk"] = args.topk
    if args.matcher:
        conf["matcher"] = args.matcher
    dataset = read_dataset(args.data, "7scenes", args.split)
    queries = dataset.queries
    if args.limit:
        queries = [queries[i] for i in np.unique(np.linspace(0, len(queries) - 1, args.limit).round().astype(int))]

    cold = None
    if not args.no_cold_start and queries:  # before this process warms any cache: nothing shared but the disk's
        cold = measure_cold_start(map_path, models, {k: v for k, v in conf.items() if k != "keep_correspondences"},
                                  queries[0].image_path, queries[0].camera)
    t0 = time.perf_counter()
    localizer = Localizer(map_path, models, conf)
    load_s = time.perf_counter() - t0
    warm_s = None
    if not args.no_warm_up:
        t0 = time.perf_counter()
        localizer.warm_up()
        warm_s = time.perf_counter() - t0

    use_poselib = not args.no_poselib and _has_poselib()
    rows = []
    for q in tqdm(queries, desc=f"bench runtime {args.split}/{args.preset}", unit="query", disable=args.quiet):
        image = q.load_image()
        cpu0 = time.process_time()
        res = localizer.localize(image, q.camera)
        cpu_s = time.process_time() - cpu0
        dt, dr = pose_errors(res.R, res.t, q.R, q.t) if res.success else (np.inf, np.inf)
        row = {"name": q.name, "status": res.status, "trans_m": dt, "rot_deg": dr, "inliers": res.num_inliers,
               "inlier_ratio": res.inlier_ratio, "correspondences": res.num_correspondences, "times": res.times,
               "cpu_s": cpu_s}
        if use_poselib and res.correspondences is not None:
            R, t, secs, n_in = poselib_ransac(res.correspondences, localizer.conf["ransac"]["max_reproj_error"])
            row["poselib"] = {"trans_m": pose_errors(R, t, q.R, q.t)[0], "rot_deg": pose_errors(R, t, q.R, q.t)[1],
                              "ransac_s": secs, "inliers": n_in}
        rows.append(row)

    trans = np.array([r["trans_m"] for r in rows])
    rot = np.array([r["rot_deg"] for r in rows])
    stages = {s: _median([r["times"][s] for r in rows]) for s in STAGES}
    out = {
        "benchmark": "runtime",
        "dataset": f"7scenes-redkitchen/{args.split}",
        "preset": args.preset,
        "matcher": localizer.conf["matcher"],
        "retrieval_model": localizer.retrieval_model,
        "topk": args.topk,
        "num_queries": len(rows),
        "num_localized": int(sum(r["status"] == "ok" for r in rows)),
        "statuses": {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})},
        "median_trans_m": float(np.median(trans)) if len(rows) else None,
        "median_rot_deg": float(np.median(rot)) if len(rows) else None,
        "recall": {threshold_key(t, d): float(np.mean((trans <= t) & (rot <= d))) for t, d in RECALL_THRESHOLDS},
        "map_bytes": map_path.stat().st_size,
        "map_images": len(localizer.names),
        "stages_s": stages,
        "stages_mean_s": {s: float(np.mean([r["times"][s] for r in rows])) for s in STAGES},
        # CPU seconds (all threads) per query: independent of other jobs' load, unlike the wall-clock stages;
        # on an idle machine wall >= cpu / cores
        "cpu_s_per_query": _median([r["cpu_s"] for r in rows]),
        "cpu_cores": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "total_p90_s": float(np.percentile([r["times"]["total"] for r in rows], 90)) if rows else None,
        "load_s": load_s,
        "warm_up_s": warm_s,
        "cold_start": cold,
        "cache_bytes": localizer.cache_bytes(),
        "median_inliers": _median([r["inliers"] for r in rows]),
        "median_correspondences": _median([r["correspondences"] for r in rows]),
        "device": localizer.matcher.extractor.device if hasattr(localizer.matcher, "extractor") else None,
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "config": localizer.conf,
    }
    if use_poselib:
        pl = [r["poselib"] for r in rows if "poselib" in r]
        ours = [r["times"]["ransac"] for r in rows if "poselib" in r]
        out["poselib_same_correspondences"] = {
            "median_trans_m": _median([p["trans_m"] for p in pl]),
            "median_rot_deg": _median([p["rot_deg"] for p in pl]),
            "ransac_s": _median([p["ransac_s"] for p in pl]),
            "ransac_time_ratio_ours_over_poselib": (_median(ours) / _median([p["ransac_s"] for p in pl]))
            if pl else None,
        }
    out["per_query"] = [{k: v for k, v in r.items() if k != "times"} | {"total_s": r["times"]["total"]} for r in rows]
    emit_json(_finite(json.loads(json.dumps(out, default=str))), args.json)
    return 0


def _finite(o):
    """JSON has no infinity: failed queries' errors become null."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def _has_poselib() -> bool:
    try:
        import poselib  # noqa: F401
    except ImportError:
        return False
    return True
