"""`imloc bench footprint DATA --map MAP --models DIR [--precision fp32 int8 ...] [--json FILE]`: what localization
costs a device: cold start, steady latency, peak memory, model and map bytes, per model precision.

Every measurement runs in a fresh Python process, so imports, session creation and arenas are paid as on a device:
- `api` child, per precision and thread count (`--threads`, default 1 and 2): imports the localize path, opens the
  map, creates the Localizer's sessions, localizes the queries in order without warm-up (the first one extracts its
  map images' features on the way). Reported: the cold-start split (interpreter, import, map open, sessions, first
  query; `first_pose_s` from the spawn to the first pose), the median steady per-query latency (queries after the
  first), the child's peak resident memory (`ru_maxrss` from `wait4`), RSS growth while the sessions are created
  (`model_rss_bytes`), map bytes read per query (RGB and depth blobs), and accuracy against the ground truth.
  These children start with an empty store of persisted map features (`runtime.feature_store`, a fresh
  IMLOC_FEATURE_CACHE each), as a device whose map was never used.
- `prepared` child: the same with the store filled first (`Localizer.warm_up`, what `imloc localize --warm-up` does
  once where the map is deployed): `first_pose_prepared_s` is the first pose of a device that ships its map's
  features (no map image is extracted).
- `cli` child (unless `--no-cli`): `imloc localize ... --limit 1` and the whole query set, as a user runs it:
  wall time to exit and peak resident memory.
- `large_query` (unless `--no-large-query`): the first query as a camera's photo, upsampled to `--large-size`
  (default 4000x3000, 12 MP) and saved as a JPEG (quality 92) with its intrinsics scaled, against the same query
  at its own size: `imloc localize` on each alone (wall time to exit, peak RSS) and, in a fresh process, the decode
  time (`read_query` at the localizer's working side) and the warm query time of each, with their ratios.
The JSON holds, per precision, at least `peak_rss_bytes`, `first_pose_s`, `query_s: {"1": .., "2": ..}` and
`model_bytes` (extractor + retrieval graph files); `load_avg` says how busy the machine was.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from imloc.core.errors import ImlocError, InputError

PRECISIONS = ("fp32", "int8", "fp16")
THRESHOLDS = [(0.02, 2.0), (0.05, 5.0), (0.10, 10.0)]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("footprint", help="cold start, latency, peak memory, model/map bytes per model precision",
                       description=__doc__)
    p.add_argument("data", type=Path, help="dataset with the queries (e.g. ../shared/data/7scenes-redkitchen)")
    p.add_argument("--format", default="auto", help="dataset format (default auto)")
    p.add_argument("--split", default=None, help="dataset split (e.g. s25)")
    p.add_argument("--map", required=True, type=Path, help="map file (.imloc)")
    p.add_argument("--models", required=True, type=Path, help="models folder")
    p.add_argument("--precision", nargs="+", default=["fp32"], choices=PRECISIONS,
                   help="model precisions to measure (each needs its graphs in --models: imloc export --int8/--fp16)")
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2], help="ONNX Runtime threads per session")
    p.add_argument("--limit", type=int, default=None, help="only the first N queries")
    p.add_argument("--config", default=None, help="extra Localizer config (JSON text or .json file)")
    p.add_argument("--no-cli", action="store_true", help="skip the `imloc localize` children")
    p.add_argument("--no-heap-limit", action="store_true",
                   help="API children: leave glibc's mmap threshold alone (imloc localize fixes it)")
    p.add_argument("--no-large-query", action="store_true", help="skip the 12 MP photo measurement")
    p.add_argument("--large-size", type=int, nargs=2, default=[4000, 3000], metavar=("W", "H"),
                   help="size of the large query photo (default 4000 3000)")
    p.add_argument("--python", default=sys.executable,
                   help="interpreter for the children (another checkout's venv measures that code: a baseline)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE")
    p.set_defaults(func=run)


# Run in a fresh interpreter (python -c CHILD ARGS_JSON); prints one JSON line. Wall-clock stamps (time.time) are
# compared with the parent's spawn stamp; durations use perf_counter.
CHILD = r"""
import json, sys, time
wall_start = time.time()
t0 = time.perf_counter()
args = json.loads(sys.argv[1])

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * __import__("os").sysconf("SC_PAGE_SIZE")

rss0 = rss()
heap = False
if args["limit_heap"]:
    from imloc.runtime.memory import limit_heap_growth  # what `imloc localize` does first
    heap = limit_heap_growth()
from imloc.core.geometry import Camera
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer
t1 = time.perf_counter()
with open_map(args["map"]) as reader:
    n_images = len(reader.images)
t2 = time.perf_counter()
rss1 = rss()
loc = Localizer(args["map"], args["models"], args["config"])
t3 = time.perf_counter()
rss2 = rss()
touched = [0]
blob = loc.reader.blob
def counting_blob(offset, nbytes, expected, what):
    touched[0] += nbytes
    return blob(offset, nbytes, expected, what)
loc.reader.blob = counting_blob  # map bytes read per query (RGB and depth blobs; the TOC is read at open)
runs = [0]
class CountingExtractor:  # extractor runs per query: 1 (the query) when its map images' features are at hand
    def __init__(self, model):
        self.model = model
    def __call__(self, **feeds):
        runs[0] += 1
        return self.model(**feeds)
    def __getattr__(self, name):
        return getattr(self.model, name)
if hasattr(loc.matcher, "extractor"):
    loc.matcher.extractor = CountingExtractor(loc.matcher.extractor)
queries, first_wall, first_s = [], None, None
for name, path, camera in args["queries"]:
    touched[0] = runs[0] = 0
    q0 = time.perf_counter()
    res = loc.localize(*read_query(path, Camera.from_dict(camera), min_side=loc.query_side))
    dt = time.perf_counter() - q0
    if first_wall is None:
        first_wall, first_s = time.time(), dt
        usage = __import__("resource").getrusage(__import__("resource").RUSAGE_SELF)
        first_cpu = usage.ru_utime + usage.ru_stime  # CPU seconds since the interpreter started
    queries.append({"name": name, "s": dt, "map_bytes": touched[0], "extractions": runs[0], "status": str(res.status),
                    "R": None if res.R is None else res.R.tolist(), "t": None if res.t is None else res.t.tolist()})
models = {"extractor": str(loc.matcher.extractor.path), "retrieval": str(loc.retriever.model.path)}
image, _ = loc.prepare(path, Camera.from_dict(camera))  # the last query: each model alone, steady
model_s = {"extractor": [], "retrieval": []}
for _ in range(args["repeats"]):
    m0 = time.perf_counter()
    loc.matcher.extract_query(image)
    m1 = time.perf_counter()
    loc.retriever.describe(image)
    model_s["extractor"].append(m1 - m0)
    model_s["retrieval"].append(time.perf_counter() - m1)
print(json.dumps({"wall_start": wall_start, "import_s": t1 - t0, "map_open_s": t2 - t1, "sessions_s": t3 - t2,
                  "first_query_s": first_s, "first_pose_wall": first_wall, "first_pose_cpu_s": first_cpu,
                  "rss_after_import": rss1,
                  "model_rss_bytes": rss2 - rss1, "rss_start": rss0, "heap_limited": heap,
                  "models": models, "map_images": n_images, "queries": queries, "model_s": model_s}))
"""


def _spawn(cmd: list[str], env: dict | None = None) -> tuple[float, int, str, str, float, float]:
    """Run `cmd`; (spawn wall stamp, child's peak RSS in bytes (ru_maxrss of wait4), stdout, stderr, wall s,
    CPU s of the child). Without `env`, the child gets an empty store of persisted map features (a device that never
    used the map), so no figure depends on what an earlier run left in the user's cache."""
    if env is None:
        with tempfile.TemporaryDirectory() as store:
            return _spawn(cmd, {**os.environ, "IMLOC_FEATURE_CACHE": store})
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        spawn = time.time()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.time() - spawn
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if proc.returncode != 0:
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        raise ImlocError(f"footprint child {' '.join(cmd[:3])}... failed ({proc.returncode}): {last}")
    cpu = usage.ru_utime + usage.ru_stime
    return spawn, int(usage.ru_maxrss) * 1024, stdout, stderr, wall, cpu  # ru_maxrss is in KiB on Linux


def api_child(map_path: Path, models: Path, config: dict, queries: list, limit_heap: bool = True,
              python: str = sys.executable, repeats: int = 10, feature_cache: Path | None = None) -> dict:
    """The `api` child's figures; `feature_cache`: the persisted-features folder it uses (None: a fresh empty one)."""
    payload = json.dumps({"map": str(map_path), "models": str(models), "config": config, "queries": queries,
                          "limit_heap": limit_heap, "repeats": repeats})
    env = {**os.environ, "IMLOC_FEATURE_CACHE": str(feature_cache)} if feature_cache else None
    spawn, peak, stdout, _, wall, cpu = _spawn([python, "-c", CHILD, payload], env)
    child = json.loads(stdout.strip().splitlines()[-1])
    steady = [q["s"] for q in child["queries"][1:]]
    return {
        "peak_rss_bytes": peak,
        "first_pose_s": child["first_pose_wall"] - spawn,
        # CPU seconds to the first pose: what a busy machine inflates least (with 1 thread ~ the idle wall time)
        "first_pose_cpu_s": child["first_pose_cpu_s"],
        "cold_start": {"interpreter_s": child["wall_start"] - spawn, "import_s": child["import_s"],
                       "map_open_s": child["map_open_s"], "sessions_s": child["sessions_s"],
                       "first_query_s": child["first_query_s"]},
        "query_s": float(np.median(steady)) if steady else None,
        "query_p90_s": float(np.percentile(steady, 90)) if steady else None,
        "rss_after_import_bytes": child["rss_after_import"],
        "model_rss_bytes": child["model_rss_bytes"],
        "map_bytes_per_query": {"first": child["queries"][0]["map_bytes"],
                                "median": float(np.median([q["map_bytes"] for q in child["queries"]]))},
        "first_query_extractions": child["queries"][0]["extractions"],  # 1: the query's own, no map image's
        "map_images": child["map_images"],
        "heap_limited": child["heap_limited"],
        # each model alone on the last query, median of `repeats` (extractor: resize + graph + keypoint filtering)
        "extractor_s": float(np.median(child["model_s"]["extractor"])),
        "retrieval_s": float(np.median(child["model_s"]["retrieval"])),
        "models": child["models"],
        "wall_s": wall,
        "cpu_s": cpu,
        "queries": child["queries"],
    }


# A fresh interpreter: decode (as `imloc localize` does: reduced at decode to the working side) and localize one
# photo `repeats` times after a warm-up query; prints one JSON line.
LARGE_CHILD = r"""
import json, sys, time
args = json.loads(sys.argv[1])
from imloc.core.geometry import Camera
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer
loc = Localizer(args["map"], args["models"], args["config"])
out = {}
for key, path, camera in args["photos"]:
    loc.localize(*read_query(path, Camera.from_dict(camera), min_side=loc.query_side))  # map features cached
    decode, query = [], []
    for _ in range(args["repeats"]):
        t0 = time.perf_counter()
        image, cam = read_query(path, Camera.from_dict(camera), min_side=loc.query_side)
        t1 = time.perf_counter()
        res = loc.localize(image, cam)
        decode.append(t1 - t0)
        query.append(time.perf_counter() - t1)
    out[key] = {"decode_s": sorted(decode)[len(decode) // 2], "query_s": sorted(query)[len(query) // 2],
                "decoded_size": list(image.shape[1::-1]), "status": str(res.status)}
print(json.dumps(out))
"""


def large_query(args: argparse.Namespace, config: dict, frame, repeats: int = 5) -> dict:
    """The first query as a large JPEG photo against itself at its own size (see the module docstring)."""
    import cv2
    from imloc.runtime.images import read_image
    from imloc.tools.evaluation.results import write_query_list

    width, height = args.large_size
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        small = read_image(frame.image_path)
        large = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(folder / "large.jpg"), cv2.cvtColor(large, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        cv2.imwrite(str(folder / "small.png"), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
        cams = {"large": frame.camera.scaled(width, height), "small": frame.camera}
        files = {"large": folder / "large.jpg", "small": folder / "small.png"}
        out: dict = {"size": [width, height], "file_bytes": files["large"].stat().st_size}
        payload = json.dumps({"map": str(args.map), "models": str(args.models), "config": config, "repeats": repeats,
                              "photos": [(k, str(files[k]), cams[k].to_dict()) for k in ("small", "large")]})
        _, peak, stdout, _, _, _ = _spawn([args.python, "-c", LARGE_CHILD, payload])
        api = json.loads(stdout.strip().splitlines()[-1])
        for key in ("small", "large"):
            write_query_list(folder / f"{key}.txt", [(files[key].name, cams[key])])
            cmd = [args.python, "-m", "imloc.tools.cli", "localize", str(folder), "--queries",
                   str(folder / f"{key}.txt"), "--map", str(args.map), "--models", str(args.models),
                   "--config", json.dumps(config), "--quiet", "--out", str(folder / f"{key}-results.txt")]
            _, cli_peak, _, _, wall, cpu = _spawn(cmd)
            out[key] = api[key] | {"cli_wall_s": wall, "cli_cpu_s": cpu, "cli_peak_rss_bytes": cli_peak}
    out["api_peak_rss_bytes"] = peak
    out["query_ratio"] = out["large"]["query_s"] / out["small"]["query_s"]
    out["decode_plus_query_ratio"] = ((out["large"]["decode_s"] + out["large"]["query_s"])
                                      / (out["small"]["decode_s"] + out["small"]["query_s"]))
    out["cli_wall_ratio"] = out["large"]["cli_wall_s"] / out["small"]["cli_wall_s"]
    return out


# A fresh interpreter that fills a store of persisted map features for every map image (as `--warm-up` does).
PREPARE_CHILD = r"""
import json, sys
from imloc.runtime.localizer import Localizer
args = json.loads(sys.argv[1])
Localizer(args["map"], args["models"], args["config"]).warm_up()
"""


def prepared_child(args: argparse.Namespace, config: dict, queries: list) -> dict:
    """The `api` child with the map's features persisted beforehand (a deployed map): its first pose."""
    with tempfile.TemporaryDirectory() as store:
        env = {**os.environ, "IMLOC_FEATURE_CACHE": store}
        _spawn([args.python, "-c", PREPARE_CHILD, json.dumps({"map": str(args.map), "models": str(args.models),
                                                                "config": config})], env)
        row = api_child(args.map, args.models, config, queries, not args.no_heap_limit, args.python,
                        feature_cache=Path(store))
    return {k: row[k] for k in ("first_pose_s", "first_pose_cpu_s", "cold_start", "query_s", "peak_rss_bytes",
                                "first_query_extractions")}


def cli_child(args: argparse.Namespace, config: dict, limit: int | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [args.python, "-m", "imloc.tools.cli", "localize", str(args.data), "--format", args.format,
               "--map", str(args.map), "--models", str(args.models), "--config", json.dumps(config), "--quiet",
               "--out", str(Path(tmp) / "results.txt")]
        cmd += (["--split", args.split] if args.split else []) + (["--limit", str(limit)] if limit else [])
        _, peak, _, _, wall, cpu = _spawn(cmd)
    return {"wall_s": wall, "cpu_s": cpu, "peak_rss_bytes": peak, "queries": limit}


def accuracy(queries: list[dict], ground_truth: list) -> dict:
    from imloc.tools.evaluation.metrics import compute_errors, summarize

    est = {q["name"]: (np.array(q["R"]), np.array(q["t"])) for q in queries if q["status"] == "ok"}
    return summarize(compute_errors(est, ground_truth), THRESHOLDS)


def config(base: dict, precision: str) -> dict:
    """Localizer config for `precision` (fp32 is the default: left out, so that older checkouts run too)."""
    return base if precision == "fp32" else {**base, "precision": precision}


def run(args: argparse.Namespace) -> int:
    from imloc.core.jsonio import emit_json
    from imloc.maps.readers import read_dataset
    from imloc.tools.cmd_localize import load_config

    if any(t < 1 for t in args.threads):
        raise InputError(f"--threads must be positive, got {args.threads}")
    for path in (args.map, args.models):
        if not path.exists():
            raise InputError(f"not found: {path}")
    dataset = read_dataset(args.data, args.format, args.split)
    frames = [q for q in dataset.queries if q.has_pose][: args.limit]
    if not frames:
        raise InputError(f"dataset {args.data} has no posed queries" + ("" if args.split else " (pass --split?)"))
    queries = [(q.name, str(q.image_path), q.camera.to_dict()) for q in frames]
    ground_truth = [(q.name, q.R, q.t) for q in frames]
    base = load_config(args.config)
    report = {"python": args.python, "heap_limit": not args.no_heap_limit,
              "map": str(args.map), "map_bytes": args.map.stat().st_size, "models": str(args.models),
              "queries": len(queries), "load_avg": list(os.getloadavg()), "cpu_count": os.cpu_count(),
              "precisions": {}}
    for precision in args.precision:
        rows = {}
        for threads in args.threads:
            print(f"[{precision}] {threads} thread(s): {len(queries)} queries in a fresh process", file=sys.stderr)
            rows[threads] = api_child(args.map, args.models, {**config(base, precision), "threads": threads},
                                      queries, not args.no_heap_limit, args.python)
        main = rows[max(args.threads)]
        models = main.pop("models")
        entry = {
            "peak_rss_bytes": max(r["peak_rss_bytes"] for r in rows.values()),
            "first_pose_s": main["first_pose_s"],
            "first_pose_cpu_s": {str(t): r["first_pose_cpu_s"] for t, r in rows.items()},
            "query_s": {str(t): r["query_s"] for t, r in rows.items()},
            "extractor_s": {str(t): r["extractor_s"] for t, r in rows.items()},
            "retrieval_s": {str(t): r["retrieval_s"] for t, r in rows.items()},
            "model_bytes": sum(Path(p).stat().st_size for p in models.values()),
            "model_files": {k: {"file": Path(p).name, "bytes": Path(p).stat().st_size} for k, p in models.items()},
            "accuracy": accuracy(main["queries"], ground_truth),
            "per_threads": {str(t): {k: v for k, v in r.items() if k not in ("queries", "models")}
                            for t, r in rows.items()},
        }
        poses = [rows[t]["queries"] for t in args.threads]
        entry["same_poses_across_threads"] = all(
            [(q["R"], q["t"]) for q in p] == [(q["R"], q["t"]) for q in poses[0]] for p in poses)
        print(f"[{precision}] the same with the map's features persisted first", file=sys.stderr)
        entry["prepared"] = prepared_child(args, {**config(base, precision), "threads": max(args.threads)}, queries)
        entry["first_pose_prepared_s"] = entry["prepared"]["first_pose_s"]
        if not args.no_cli:
            print(f"[{precision}] imloc localize: first query, then all queries", file=sys.stderr)
            cfg = config(base, precision)
            entry["cli"] = {"first": cli_child(args, cfg, 1), "all": cli_child(args, cfg, args.limit)}
        report["precisions"][precision] = entry
    if not args.no_large_query:
        print(f"large query: {args.large_size[0]}x{args.large_size[1]} JPEG against the same query at its size",
              file=sys.stderr)
        report["large_query"] = large_query(args, base, frames[0])
    report["load_avg_end"] = list(os.getloadavg())
    emit_json(report, args.json)
    return 0
