"""`imloc bench ransac`: our LO-RANSAC (numpy, OpenCL) against PoseLib and OpenCV (USAC) on the same
synthetic absolute-pose problems, in one process. JSON: one entry per (case, method) with median
rotation / translation error, success rate and median wall time, plus ratios against PoseLib.

Success: rotation error < 5 deg and camera-centre error < 0.1 m (points lie 1-6 m away, so 0.1 m is
about 3 % of the mean depth); a failed estimate (no pose) counts as a failure with infinite error.
PoseLib and OpenCV take no confidences: on weighted cases they see the same points without weights.
`numpy_ws` (weighted cases only) is the numpy backend with confidence-proportional sampling.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import numpy as np
from imloc.core.errors import InputError
from imloc.core.geometry import pose_errors
from imloc.core.jsonio import emit_json
from imloc.runtime.pose import RansacOptions, estimate_absolute_pose
from imloc.tools.pose_problems import make_scene
from tqdm import tqdm

# numpy_ws: the numpy backend with confidence-proportional sampling; run on the weighted cases only.
METHODS = ("numpy", "opencl", "poselib", "opencv", "numpy_ws")
SUCCESS_ROT_DEG = 5.0
SUCCESS_TRANS_M = 0.1
FULL = {"n": (1_000, 10_000, 100_000), "outliers": (0.2, 0.5, 0.8, 0.9), "seeds": 5, "weighted_n": (10_000,)}
QUICK = {"n": (1_000, 10_000), "outliers": (0.5, 0.9), "seeds": 2, "weighted_n": (10_000,)}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ransac", help="LO-RANSAC: numpy / OpenCL vs PoseLib and OpenCV", description=__doc__)
    p.add_argument("--json", metavar="FILE", help="also write the JSON here")
    p.add_argument("--quick", action="store_true", help="fewer sizes, outlier ratios and seeds")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of " + ", ".join(METHODS))
    p.add_argument("--n", help="override the sizes, e.g. 1000,10000")
    p.add_argument("--outliers", help="override the outlier ratios, e.g. 0.5,0.9")
    p.add_argument("--seeds", type=int, help="override the number of seeds")
    p.add_argument("--no-weighted", action="store_true", help="skip the confidence-weighted cases")
    p.set_defaults(func=run)


def _opencv_estimate(scene, opt: RansacOptions):
    import cv2

    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        scene.points3d.astype(np.float64), scene.points2d.astype(np.float64), scene.camera.K, None,
        iterationsCount=opt.max_iterations, reprojectionError=opt.max_reproj_error,
        confidence=opt.success_prob, flags=cv2.USAC_MAGSAC,
    )
    if not ok or inliers is None:
        return None, None
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _run_method(method: str, scene, opt: RansacOptions) -> tuple[float, float, float]:
    """(wall time s, rotation error deg, translation error m) of one estimate; errors inf on failure."""
    t0 = time.perf_counter()
    if method == "opencv":
        R, t = _opencv_estimate(scene, opt)
    elif method == "numpy_ws":
        opt = dataclasses.replace(opt, weighted_sampling=True)
        res = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera, scene.weights, opt, "numpy")
        R, t = res.R, res.t
    else:
        res = estimate_absolute_pose(scene.points2d, scene.points3d, scene.camera, scene.weights, opt, method)
        R, t = res.R, res.t
    elapsed = time.perf_counter() - t0
    if R is None:
        return elapsed, float("inf"), float("inf")
    dt, dr = pose_errors(R, t, scene.R, scene.t)
    return elapsed, dr, dt


def _available(methods: list[str]) -> list[str]:
    out = []
    for m in methods:
        if m == "poselib":
            try:
                import poselib  # noqa: F401
            except ImportError:
                print("bench ransac: poselib not installed, skipped")
                continue
        out.append(m)
    return out


def _machine(methods: list[str]) -> dict:
    import cv2

    info = {
        "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "load_average_at_start": list(os.getloadavg()),
        "python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__,
    }
    try:
        import poselib

        info["poselib"] = getattr(poselib, "__version__", "?")
    except ImportError:
        pass
    if "opencl" in methods:
        from imloc.runtime.pose.backends import get_kernels

        info["opencl_backend"] = get_kernels("opencl").name
    return info


def run(args: argparse.Namespace) -> int:
    grid = dict(QUICK if args.quick else FULL)
    if args.n:
        grid["n"] = grid["weighted_n"] = tuple(_positive_ints(args.n, "--n"))
    if args.outliers:
        grid["outliers"] = tuple(_ratios(args.outliers))
    if args.seeds is not None:
        if args.seeds < 1:
            raise InputError(f"--seeds must be >= 1, got {args.seeds}")
        grid["seeds"] = args.seeds
    if args.no_weighted:
        grid["weighted_n"] = ()
    methods = _available([m.strip() for m in args.methods.split(",") if m.strip()])
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise InputError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    machine = _machine(methods)
    cases = [(n, o, False) for n in grid["n"] for o in grid["outliers"]]
    cases += [(n, o, True) for n in grid["weighted_n"] for o in grid["outliers"]]
    # Warm-up: OpenCL kernel build and first-call costs stay out of the timings.
    warm = make_scene(1000, 0.5, seed=999)
    for m in methods:
        _run_method(m, warm, RansacOptions(seed=0))  # (numpy_ws on an unweighted scene = uniform sampling)

    rows = []
    runs_per_seed = sum(len(_case_methods(methods, w)) for _, _, w in cases)
    bar = tqdm(total=runs_per_seed * grid["seeds"], desc="bench ransac", unit="run")
    for n, outlier_ratio, weighted in cases:
        case_methods = _case_methods(methods, weighted)
        measured = {m: [] for m in case_methods}
        for seed in range(grid["seeds"]):
            scene = make_scene(n, outlier_ratio, seed=seed, noise_px=1.0, weighted=weighted)
            opt = RansacOptions(seed=seed)
            for m in case_methods:
                measured[m].append(_run_method(m, scene, opt))
                bar.update(1)
        for m in case_methods:
            a = np.array(measured[m])
            success = (a[:, 1] < SUCCESS_ROT_DEG) & (a[:, 2] < SUCCESS_TRANS_M)
            rows.append({
                "n": n, "outlier_ratio": outlier_ratio, "weighted": weighted, "method": m,
                "time_s": float(np.median(a[:, 0])), "rot_err_deg": float(np.median(a[:, 1])),
                "trans_err": float(np.median(a[:, 2])), "success_rate": float(success.mean()),
                "runs": len(a),
            })
    bar.close()
    _add_ratios(rows)
    report = {
        "benchmark": "ransac", "quick": bool(args.quick),
        "success": {"rot_deg_below": SUCCESS_ROT_DEG, "trans_m_below": SUCCESS_TRANS_M},
        "options": RansacOptions().to_dict(), "cases": rows, "targets": _targets(rows), "machine": machine,
    }
    _print_table(rows)
    emit_json(report, args.json)
    return 0


def _case_methods(methods: list[str], weighted: bool) -> list[str]:
    return [m for m in methods if weighted or m != "numpy_ws"]


def _positive_ints(text: str, flag: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{flag} takes comma-separated integers, got {text!r}") from None
    if any(v < 4 for v in values):
        raise InputError(f"{flag}: sizes must be >= 4, got {text!r}")
    return values


def _ratios(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--outliers takes comma-separated ratios, got {text!r}") from None
    if any(not 0.0 <= v < 1.0 for v in values):
        raise InputError(f"--outliers: ratios must be in [0, 1), got {text!r}")
    return values


def _add_ratios(rows: list[dict]) -> None:
    ref = {(r["n"], r["outlier_ratio"], r["weighted"]): r for r in rows if r["method"] == "poselib"}
    for r in rows:
        p = ref.get((r["n"], r["outlier_ratio"], r["weighted"]))
        if p is None:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            r["time_vs_poselib"] = float(r["time_s"] / p["time_s"])
            r["rot_err_vs_poselib"] = float(np.divide(r["rot_err_deg"], p["rot_err_deg"]))
            r["trans_err_vs_poselib"] = float(np.divide(r["trans_err"], p["trans_err"]))


def _find(rows, method, n, o, weighted=False):
    for r in rows:
        if (r["method"], r["n"], r["outlier_ratio"], r["weighted"]) == (method, n, o, weighted):
            return r
    return None


def _targets(rows: list[dict]) -> dict:
    """The issue's targets, evaluated on this run's numbers (None where a case was not run)."""
    out = {}
    a = _find(rows, "numpy", 10_000, 0.5)
    if a and "time_vs_poselib" in a:
        out["numpy_not_slower_than_poselib_n10k_o50"] = a["time_vs_poselib"] <= 1.0
        out["numpy_errors_within_5pct_of_poselib_n10k_o50"] = (
            a["rot_err_vs_poselib"] <= 1.05 and a["trans_err_vs_poselib"] <= 1.05
        )
    for n in (1_000, 10_000, 100_000):
        a, p = _find(rows, "numpy", n, 0.9), _find(rows, "poselib", n, 0.9)
        if a and p:
            out[f"numpy_success_at_least_poselib_n{n}_o90"] = a["success_rate"] >= p["success_rate"]
    for o in (0.2, 0.5, 0.8, 0.9):
        c, a = _find(rows, "opencl", 100_000, o), _find(rows, "numpy", 100_000, o)
        if c and a:
            out[f"opencl_faster_than_numpy_n100k_o{int(o * 100)}"] = c["time_s"] < a["time_s"]
    return out


def _print_table(rows: list[dict]) -> None:
    import sys

    print(f"{'n':>7} {'out':>4} {'w':>1} {'method':>8} {'time ms':>9} {'x PL':>6} {'rot deg':>9} {'trans m':>9} "
          f"{'succ':>5}", file=sys.stderr)
    for r in rows:
        print(f"{r['n']:>7} {r['outlier_ratio']:>4} {int(r['weighted']):>1} {r['method']:>8} "
              f"{1000 * r['time_s']:>9.1f} {r.get('time_vs_poselib', float('nan')):>6.2f} "
              f"{r['rot_err_deg']:>9.4f} {r['trans_err']:>9.5f} {r['success_rate']:>5.2f}", file=sys.stderr)
