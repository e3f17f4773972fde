"""`imloc bench runtime`: end-to-end accuracy and per-stage latency of the torch-free localizer on
7-Scenes (default split s25, micro map, top-5 retrieval, the default matcher).

Packs the map (sensor depth, the models' default retrieval descriptors) and exports the models into
the work folder when they are missing. Map-side features are extracted for every map image before
timing (`--no-warm-up` times a cold cache instead); the warm-up time and cache size are reported.
Cold start (`cold_start`): a fresh Python process imports the runtime, creates the Localizer's sessions and
localizes the first query without warm-up (its map-side features extracted on the way), each step timed.
With PoseLib installed, its RANSAC runs on the very same 2D-3D sets for a time/accuracy ratio.

Modes (`--mode`, one per run; the query set is the same for every mode given the same options):
- `global`: `Localizer.localize` per query.
- `track`: `Localizer.track` over the queries in time order, the motion between consecutive queries being the
  ground-truth relative motion plus noise (`--motion-noise-m` per axis, `--motion-noise-deg` about a random axis;
  a stand-in for VIO). Forced losses: `--wrong-motion-every M` feeds every M-th frame a motion off by 0.5 m and
  20 deg; `--gap-every M --gap-frames K` drops K frames after every M-th and gives the next one no motion.
- `rig`: virtual two-camera rigs, frame k and frame k + `--rig-offset` of the sequence (calibration from their
  ground-truth relative pose, rig frame = frame k), against `Localizer.localize` of frame k alone (`single_camera`).
  With `--synthetic`: the synthetic room (rendered and packed into the work folder), each query a rig of
  `--rig-cameras` cameras yawed 0, +70, -70, 180 deg, the second with other intrinsics and size; `--blank-camera K`
  shows camera K a uniform image.
Queries: the split's (default), or `--every N [--offset O]`: frames O, O + N, ... of the sequence that are not
map images (the stream `track` runs on).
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
MODES = ("global", "track", "rig")
WRONG_MOTION = (0.5, 20.0)  # metres, degrees added to the motion of a --wrong-motion-every frame
SYNTHETIC_YAWS = (0.0, 70.0, -70.0, 180.0)  # degrees, camera k of a synthetic rig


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
    p.add_argument("--limit", type=int, default=None, help="only N queries (evenly spread; with --every the first N)")
    p.add_argument("--no-warm-up", action="store_true", help="time with a cold map-feature cache")
    p.add_argument("--no-poselib", action="store_true", help="skip the PoseLib comparison")
    p.add_argument("--no-cold-start", action="store_true", help="skip the cold-start run (a fresh process)")
    p.add_argument("--mode", default="global", choices=MODES, help="global | track | rig (see above)")
    p.add_argument("--every", type=int, default=None, help="queries: every N-th frame (not the split)")
    p.add_argument("--offset", type=int, default=0, help="first frame with --every")
    p.add_argument("--motion-noise-m", type=float, default=0.01, help="track: motion noise per axis (m, std)")
    p.add_argument("--motion-noise-deg", type=float, default=0.5, help="track: motion rotation noise (deg, std)")
    p.add_argument("--no-motion", action="store_true", help="track: no motion at all (predict the previous pose)")
    p.add_argument("--wrong-motion-every", type=int, default=0, help="track: every M-th frame a wrong motion")
    p.add_argument("--gap-every", type=int, default=0, help="track: after every M-th frame drop --gap-frames")
    p.add_argument("--gap-frames", type=int, default=3)
    p.add_argument("--tracking", default=None, help="track: tracking options (JSON; imloc.runtime.tracking)")
    p.add_argument("--compare-global", action="store_true",
                   help="track: also localize each frame globally right after tracking it (paired latencies)")
    p.add_argument("--rig-offset", type=int, default=10, help="rig: second camera = frame k + this")
    p.add_argument("--synthetic", action="store_true", help="rig: the synthetic room instead of 7-Scenes")
    p.add_argument("--rig-cameras", type=int, default=3, help="rig --synthetic: cameras per rig (2-4)")
    p.add_argument("--blank-camera", type=int, default=None, help="rig: camera K sees a uniform grey image")
    p.add_argument("--seed", type=int, default=0, help="motion noise seed")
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
    from imloc.core.jsonio import emit_json
    from imloc.maps.readers import read_dataset
    from imloc.runtime.localizer import Localizer, default_conf
    from imloc.tools.cmd_localize import load_config

    _check_args(args)
    synthetic = args.mode == "rig" and args.synthetic
    conf = load_config(args.config)
    conf.update(device=args.device, threads=args.threads, keep_correspondences=args.mode == "global")
    conf.setdefault("retrieval", {})["topk"] = args.topk
    if args.matcher:
        conf["matcher"] = args.matcher
    models = args.models or args.work / "models"
    ensure_models(models, [*matcher_models(args.matcher or default_conf["matcher"]), RETRIEVAL])
    if synthetic:
        map_path, queries, frames, map_names = _synthetic_room(args, models)
        dataset_name = "synthetic-room"
    else:
        if not (args.data / "frames").is_dir():
            raise DatasetError(f"7-Scenes data not found at {args.data} (pass --data or set IMLOC_7SCENES)")
        map_path = args.map or args.work / f"7scenes-{args.split}-{args.preset}.imloc"
        ensure_map(map_path, args.data, "7scenes", args.split, args.preset, "sensor", models, args.quiet)
        dataset = read_dataset(args.data, "7scenes", args.split)
        map_names = {f.name for f in dataset.mapping}
        frames = None
        if args.every or args.mode == "rig":
            frames = {f.name: f for f in read_dataset(args.data, "7scenes", None).mapping}  # every frame, posed
        queries = _stream(list(frames.values()), map_names, args) if args.every else dataset.queries
        if args.limit and args.every:  # a stream stays contiguous: its first N frames
            queries = queries[: args.limit]
        elif args.limit:
            queries = [queries[i] for i in np.unique(np.linspace(0, len(queries) - 1, args.limit).round().astype(int))]
        dataset_name = f"7scenes-redkitchen/{args.split}"

    cold = None
    if args.mode == "global" and not args.no_cold_start and queries:  # before this process warms any cache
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

    extra = {}
    if args.mode == "global":
        rows = _global_rows(localizer, queries, args)
    elif args.mode == "track":
        rows, extra = _track_rows(localizer, queries, args)
    elif synthetic:
        rows, extra = _rig_rows(localizer, queries, args)
    else:
        rigs = _virtual_rigs(queries, frames, map_names, args.rig_offset)
        rows, extra = _rig_rows(localizer, rigs, args)
    out = _summary(rows, args, localizer) | {
        "dataset": dataset_name, "preset": args.preset, "map_bytes": map_path.stat().st_size, "load_s": load_s,
        "warm_up_s": warm_s, "cold_start": cold} | extra
    if args.mode == "global" and not args.no_poselib and _has_poselib():
        pl = [r["poselib"] for r in rows if "poselib" in r]
        ours = [r["times"]["ransac"] for r in rows if "poselib" in r]
        out["poselib_same_correspondences"] = {
            "median_trans_m": _median([p["trans_m"] for p in pl]),
            "median_rot_deg": _median([p["rot_deg"] for p in pl]),
            "ransac_s": _median([p["ransac_s"] for p in pl]),
            "ransac_time_ratio_ours_over_poselib": (_median(ours) / _median([p["ransac_s"] for p in pl]))
            if pl else None,
        }
    out["config"] = localizer.conf
    out["per_query"] = [{k: v for k, v in r.items() if k != "times"} | {"total_s": r["times"]["total"]} for r in rows]
    emit_json(_finite(json.loads(json.dumps(out, default=str))), args.json)
    return 0


def _check_args(args: argparse.Namespace) -> None:
    for name in ("every", "rig_offset", "gap_frames"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise InputError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
    for name in ("wrong_motion_every", "gap_every", "offset"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')} must be >= 0")
    if args.motion_noise_m < 0 or args.motion_noise_deg < 0:
        raise InputError("motion noise must be >= 0")
    if not 2 <= args.rig_cameras <= len(SYNTHETIC_YAWS):
        raise InputError(f"--rig-cameras must be 2 to {len(SYNTHETIC_YAWS)}, got {args.rig_cameras}")
    if args.synthetic and args.mode != "rig":
        raise InputError("--synthetic is for --mode rig")
    ncam = args.rig_cameras if args.synthetic else 2
    if args.blank_camera is not None and not 0 <= args.blank_camera < ncam:
        raise InputError(f"--blank-camera must name one of the rig's {ncam} cameras (0-{ncam - 1})")


def _stream(frames: list, map_names: set, args: argparse.Namespace) -> list:
    """Frames offset, offset + every, ... in time order (7-Scenes names sort by time), map images left out."""
    frames = sorted(frames, key=lambda f: f.name)
    return [f for f in frames[args.offset:: args.every] if f.name not in map_names]


def _errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    from imloc.core.geometry import pose_errors

    return pose_errors(R, t, R_gt, t_gt) if R is not None else (np.inf, np.inf)


def _global_rows(localizer, queries, args) -> list[dict]:
    from tqdm import tqdm

    use_poselib = not args.no_poselib and _has_poselib()
    rows = []
    for q in tqdm(queries, desc="bench runtime global", unit="query", disable=args.quiet):
        image = q.load_image()
        cpu0 = time.process_time()
        res = localizer.localize(image, q.camera)
        cpu_s = time.process_time() - cpu0
        dt, dr = _errors(res.R, res.t, q.R, q.t) if res.success else (np.inf, np.inf)
        row = {"name": q.name, "status": res.status, "trans_m": dt, "rot_deg": dr, "inliers": res.num_inliers,
               "inlier_ratio": res.inlier_ratio, "correspondences": res.num_correspondences, "times": res.times,
               "cpu_s": cpu_s, "served_without_retrieval": False}
        if use_poselib and res.correspondences is not None:
            R, t, secs, n_in = poselib_ransac(res.correspondences, localizer.conf["ransac"]["max_reproj_error"])
            row["poselib"] = {"trans_m": _errors(R, t, q.R, q.t)[0], "rot_deg": _errors(R, t, q.R, q.t)[1],
                              "ransac_s": secs, "inliers": n_in}
        rows.append(row)
    return rows


def noisy_motion(R_prev, t_prev, R_cur, t_cur, sigma_m: float, sigma_deg: float, rng: np.random.Generator,
                 extra: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """current_from_previous camera motion from ground truth, perturbed: translation N(0, sigma_m^2) per axis plus
    `extra[0]` m along a random direction, rotation by N(0, sigma_deg^2) + extra[1] deg about a random axis."""
    import cv2

    Rm = R_cur @ R_prev.T
    tm = t_cur - Rm @ t_prev
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.normal() * sigma_deg + extra[1])
    dR = cv2.Rodrigues(axis * angle)[0]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return dR @ Rm, tm + rng.normal(size=3) * sigma_m + extra[0] * direction


def _track_rows(localizer, queries, args) -> tuple[list[dict], dict]:
    from imloc.tools.cmd_localize import load_config
    from tqdm import tqdm

    rng = np.random.default_rng(args.seed)
    localizer.start_tracking(load_config(args.tracking))
    rows, prev, since_gap, i = [], None, 0, 0
    kept = []  # (frame, forced) after the gaps
    while i < len(queries):
        forced = ""
        if prev is not None and args.gap_every and since_gap == args.gap_every:
            i += args.gap_frames  # dropped: the camera was off, no motion across the gap
            since_gap, forced = 0, f"gap_{args.gap_frames}"
            if i >= len(queries):
                break
        kept.append((queries[i], forced))
        prev, since_gap, i = queries[i], since_gap + 1, i + 1
    prev = None
    for n, (q, forced) in enumerate(tqdm(kept, desc="bench runtime track", unit="frame", disable=args.quiet)):
        motion = None
        if prev is not None and not args.no_motion and not forced:
            wrong = args.wrong_motion_every and n % args.wrong_motion_every == 0
            forced = "wrong_motion" if wrong else ""
            motion = noisy_motion(prev.R, prev.t, q.R, q.t, args.motion_noise_m, args.motion_noise_deg, rng,
                                  WRONG_MOTION if wrong else (0.0, 0.0))
        image = q.load_image()
        cpu0 = time.process_time()
        res = localizer.track(image, q.camera, motion)
        cpu_s = time.process_time() - cpu0
        dt, dr = _errors(res.R, res.t, q.R, q.t) if res.success else (np.inf, np.inf)
        rows.append({"name": q.name, "status": res.status, "trans_m": dt, "rot_deg": dr, "inliers": res.num_inliers,
                     "inlier_ratio": res.inlier_ratio, "correspondences": res.num_correspondences,
                     "times": res.times, "cpu_s": cpu_s, "served_without_retrieval": res.served_without_retrieval,
                     "mode": res.mode, "lost_reason": res.lost_reason, "forced": forced,
                     "selected": [n_ for n_, _ in res.selected]})
        if args.compare_global:  # the same frame, a moment later: the pair sees (nearly) the same load
            cpu0 = time.process_time()
            g = localizer.localize(image, q.camera)
            eg = _errors(g.R, g.t, q.R, q.t) if g.success else (np.inf, np.inf)
            rows[-1]["global"] = {"status": g.status, "trans_m": eg[0], "rot_deg": eg[1], "total_s": g.times["total"],
                                  "cpu_s": time.process_time() - cpu0}
        prev = q
    losses = [r for r in rows if r["lost_reason"] and r["lost_reason"] != "no_previous_pose"]
    forced_rows = [r for r in rows if r["forced"]]
    good = lambda r: r["status"] == "ok" and r["trans_m"] <= 0.05 and r["rot_deg"] <= 5.0  # noqa: E731
    extra = {
        "tracking": localizer.tracker.conf,
        "motion_noise": {"trans_m_per_axis": args.motion_noise_m, "rot_deg": args.motion_noise_deg,
                         "none": args.no_motion, "wrong_motion": list(WRONG_MOTION)},
        "losses": {
            "num_lost": len(losses),
            "reasons": {k: sum(r["lost_reason"].split(":")[0] == k for r in losses)
                        for k in sorted({r["lost_reason"].split(":")[0] for r in losses})},
            "recovered_same_frame": sum(good(r) for r in losses),  # the global fallback localized the frame
            "forced": len(forced_rows),
            "forced_detected": sum(bool(r["lost_reason"]) for r in forced_rows),
            "forced_good": sum(good(r) for r in forced_rows),  # tracked or recovered within 5 cm / 5 deg
            # frames after a forced event that were tracked again (the stream resumed without retrieval)
            "tracked_after_forced": sum(rows[k + 1]["mode"] == "track" for k, r in enumerate(rows[:-1]) if r["forced"]),
        },
    }
    if args.compare_global and rows:
        g = [r["global"] for r in rows]
        gt, gr = np.array([x["trans_m"] for x in g]), np.array([x["rot_deg"] for x in g])
        extra["global_same_frames"] = {
            "median_trans_m": float(np.median(gt)), "median_rot_deg": float(np.median(gr)), "recall": _recall(gt, gr),
            "median_total_s": _median([x["total_s"] for x in g]), "cpu_s_per_query": _median([x["cpu_s"] for x in g]),
            # per frame: global's wall time over track's, then the median over frames
            "median_latency_ratio_global_over_track": _median([x["total_s"] / r["times"]["total"]
                                                               for x, r in zip(g, rows)]),
        }
    return rows, extra


def _virtual_rigs(queries, frames: dict, map_names: set, offset: int) -> list[dict]:
    """Rigs of frame k (the rig frame) and frame k + offset: rig_from_camera1 = cam_k_from_world @ world_from_cam1."""
    rigs = []
    ordered = sorted(frames)
    position = {n: i for i, n in enumerate(ordered)}
    for q in queries:
        j = position[q.name] + offset
        if j >= len(ordered) or ordered[j] in map_names:
            continue
        f1 = frames[ordered[j]]
        T0, T1 = _se3(q.R, q.t), _se3(f1.R, f1.t)
        rigs.append({"name": q.name, "frames": [q, f1], "rig_from_cameras": [np.eye(4), T0 @ np.linalg.inv(T1)],
                     "R": q.R, "t": q.t})
    return rigs


def _se3(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rig_rows(localizer, rigs: list[dict], args) -> tuple[list[dict], dict]:
    from tqdm import tqdm

    rows, single = [], []
    for rig in tqdm(rigs, desc="bench runtime rig", unit="rig", disable=args.quiet):
        images = [rig["images"][k] if "images" in rig else f.load_image() for k, f in enumerate(rig["frames"])]
        if args.blank_camera is not None:
            images[args.blank_camera] = np.full_like(images[args.blank_camera], 128)
        cameras = rig.get("cameras") or [f.camera for f in rig["frames"]]
        cpu0 = time.process_time()
        res = localizer.localize_rig(images, cameras, rig["rig_from_cameras"])
        cpu_s = time.process_time() - cpu0
        dt, dr = _errors(res.R, res.t, rig["R"], rig["t"]) if res.success else (np.inf, np.inf)
        rows.append({"name": rig["name"], "status": res.status, "trans_m": dt, "rot_deg": dr,
                     "inliers": res.num_inliers, "inlier_ratio": res.inlier_ratio,
                     "correspondences": res.num_correspondences, "times": res.times, "cpu_s": cpu_s,
                     "served_without_retrieval": False, "solver": res.solver,
                     "inliers_per_camera": [c.num_inliers for c in res.cameras]})
        one = localizer.localize(images[0], cameras[0])  # camera 0 alone (the rig frame): same query
        e = _errors(one.R, one.t, rig["R"], rig["t"]) if one.success else (np.inf, np.inf)
        single.append({"status": one.status, "trans_m": e[0], "rot_deg": e[1], "total_s": one.times["total"]})
        rows[-1]["single_camera"] = single[-1]
    trans, rot = np.array([s["trans_m"] for s in single]), np.array([s["rot_deg"] for s in single])
    extra = {"rig_cameras": len(rigs[0]["frames"]) if rigs else 0, "blank_camera": args.blank_camera,
             "single_camera": {
                 "camera": 0, "num_localized": sum(s["status"] == "ok" for s in single),
                 "median_trans_m": float(np.median(trans)) if len(single) else None,
                 "median_rot_deg": float(np.median(rot)) if len(single) else None,
                 "recall": _recall(trans, rot), "median_total_s": _median([s["total_s"] for s in single])}}
    if not args.synthetic:
        extra["rig_offset_frames"] = args.rig_offset
    return rows, extra


def _recall(trans: np.ndarray, rot: np.ndarray) -> dict:
    from imloc.tools.evaluation.metrics import threshold_key

    return {threshold_key(t, d): float(np.mean((trans <= t) & (rot <= d))) if len(trans) else None
            for t, d in RECALL_THRESHOLDS}


def _summary(rows: list[dict], args, localizer) -> dict:
    stages = sorted({k for r in rows for k in r["times"]}, key=lambda k: (k == "total", k))
    trans = np.array([r["trans_m"] for r in rows])
    rot = np.array([r["rot_deg"] for r in rows])
    return {
        "benchmark": "runtime",
        "mode": args.mode,
        "matcher": localizer.conf["matcher"],
        "retrieval_model": localizer.retrieval_model,
        "topk": args.topk,
        "num_queries": len(rows),
        "queries": f"every {args.every} from frame {args.offset}" if args.every else "split",
        "num_localized": int(sum(r["status"] == "ok" for r in rows)),
        "statuses": {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})},
        "median_trans_m": float(np.median(trans)) if len(rows) else None,
        "median_rot_deg": float(np.median(rot)) if len(rows) else None,
        "recall": _recall(trans, rot),
        "served_without_retrieval": float(np.mean([r["served_without_retrieval"] for r in rows])) if rows else None,
        "map_images": len(localizer.names),
        # median seconds per stage over the queries (a stage a query did not run counts 0)
        "stages_s": {s: _median([r["times"].get(s, 0.0) for r in rows]) for s in stages},
        "stages_mean_s": {s: float(np.mean([r["times"].get(s, 0.0) for r in rows])) for s in stages} if rows else {},
        # CPU seconds (all threads) per query: independent of other jobs' load, unlike the wall-clock stages;
        # on an idle machine wall >= cpu / cores
        "cpu_s_per_query": _median([r["cpu_s"] for r in rows]),
        "cpu_cores": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "total_p90_s": float(np.percentile([r["times"]["total"] for r in rows], 90)) if rows else None,
        "cache_bytes": localizer.cache_bytes(),
        "median_inliers": _median([r["inliers"] for r in rows]),
        "median_correspondences": _median([r["correspondences"] for r in rows]),
        "device": localizer.matcher.extractor.device if hasattr(localizer.matcher, "extractor") else None,
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
    }


def _synthetic_room(args, models: Path):
    """Render and pack the synthetic room (640x480, 64 frames: 16 map images, 16 queries) into WORK/room; each
    query becomes a rig of --rig-cameras cameras yawed by SYNTHETIC_YAWS (camera 1: 512x400, f 400)."""
    from imloc.core.geometry import Camera
    from imloc.maps.readers import read_dataset
    from imloc.tools.synthetic import build_scene, make_synthetic_scene, render

    listing = make_synthetic_scene(args.work / "room", seed=0, num_frames=64, size=(640, 480), progress=not args.quiet)
    map_path = args.map or args.work / f"room-{args.preset}.imloc"
    ensure_map(map_path, listing, "list", None, args.preset, "sensor", models, args.quiet)
    dataset = read_dataset(listing, "list")
    scene = build_scene(0)
    queries = dataset.queries[: args.limit] if args.limit else dataset.queries
    rigs = []
    for q in queries:
        images, cameras, rig_from = [], [], []
        for k in range(args.rig_cameras):
            a = np.radians(SYNTHETIC_YAWS[k])
            Rk = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about camera y
            tk = np.array([0.08 * np.sign(SYNTHETIC_YAWS[k]), 0.0, 0.0])  # camera_from_rig
            cam = q.camera if k != 1 else Camera("PINHOLE", 512, 400, (400.0, 400.0, 255.5, 199.5))
            images.append(q.load_image() if k == 0 else render(scene, Rk @ q.R, Rk @ q.t + tk, cam)[0])
            cameras.append(cam)
            rig_from.append(np.linalg.inv(_se3(Rk, tk)))
        rigs.append({"name": q.name, "frames": [q] * args.rig_cameras, "images": images, "cameras": cameras,
                     "rig_from_cameras": rig_from, "R": q.R, "t": q.t})
    return map_path, rigs, None, {f.name for f in dataset.mapping}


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
