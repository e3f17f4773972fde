"""`imloc localize --map MAP --models DIR PATH... [--out results.txt]`: localize query images against a map.

PATH is one of: image files (one's own photos: .jpg, .png, ...), whose intrinsics come from their EXIF (focal
length with the focal-plane resolution, or the 35 mm equivalent focal length); a dataset (folder, or list file)
and its queries (`--format`, `--split`); or the folder the images of an hloc query list are relative to
(`--queries list.txt`, lines `name MODEL width height params...`, COLMAP convention).

Writes hloc results (`name qw qx qy qz tx ty tz`, world-to-camera) for the localized queries only, to --out
(default: stdout); per-query status, inliers, retrieved images and stage times go to a JSON sidecar
(`OUT.json` or `--status-json`). Exit status: 0 when every query image was read, localized or not (the
summary line counts them); 1 when some query image is missing, empty, too large, undecodable or has no
intrinsics (each reported on stderr; the other queries are still localized and written); 2 for an error
that stops the run (bad map, models, options).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, ImlocError, InputError
from imloc.tools.common import DATASET_FORMATS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="localize query images against a map", description=__doc__)
    p.add_argument("path", type=Path, nargs="+", metavar="PATH",
                   help="image files (EXIF intrinsics), a dataset, or the folder --queries images are relative to")
    p.add_argument("--map", required=True, type=Path, help="map file (.imloc)")
    p.add_argument("--models", required=True, type=Path, help="models folder (manifest.json + ONNX graphs)")
    p.add_argument("--out", type=Path, default=None, help="results file to write (default: print the results)")
    p.add_argument("--format", default="auto", metavar="|".join(DATASET_FORMATS), help="dataset format (default auto)")
    p.add_argument("--split", default=None, help="dataset split (e.g. s25 for 7-Scenes)")
    p.add_argument("--queries", type=Path, default=None, help="hloc query list 'name MODEL w h params...'")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | tensorrt | openvino | coreml | directml")
    p.add_argument("--topk", type=int, default=None, help="map images retrieved per query (default 5)")
    p.add_argument("--matcher", default=None, help="matching pipeline (default xfeat+mnn)")
    p.add_argument("--threads", type=int, default=0, help="ONNX Runtime threads per session (0: its default)")
    p.add_argument("--workers", type=int, default=1, help="queries localized concurrently (one shared Localizer)")
    p.add_argument("--config", default=None, help="Localizer config as JSON text or a .json file (merged strictly)")
    p.add_argument("--status-json", type=Path, default=None, help="sidecar JSON (default: OUT.json)")
    p.add_argument("--limit", type=int, default=None, help="localize only the first N queries")
    p.add_argument("--warm-up", action="store_true",
                   help="extract every map image's features before the first query (time reported in the sidecar)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def load_config(text: str | None) -> dict:
    if not text:
        return {}
    path = Path(text)
    try:
        raw = path.read_text() if path.suffix == ".json" and path.is_file() else text
        conf = json.loads(raw)
    except (OSError, ValueError) as e:
        raise InputError(f"--config is neither a JSON object nor a readable .json file: {e}") from None
    if not isinstance(conf, dict):
        raise InputError("--config must be a JSON object")
    return conf


def config_from_args(args: argparse.Namespace) -> dict:
    conf = load_config(args.config)
    conf.setdefault("device", args.device)
    conf.setdefault("threads", args.threads)
    if args.topk is not None:
        if args.topk < 1:
            raise InputError(f"--topk must be at least 1, got {args.topk}")
        conf.setdefault("retrieval", {})["topk"] = args.topk
    if args.matcher:
        conf["matcher"] = args.matcher
    return conf


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".jxl")


def query_jobs(args: argparse.Namespace) -> list[tuple[str, Path, object]]:
    """[(name, image path, Camera or None for EXIF intrinsics)] from image files, a query list or a dataset."""
    paths = list(args.path)
    dataset_options = args.queries is not None or args.format != "auto" or args.split is not None
    if not dataset_options and all(p.suffix.lower() in IMAGE_SUFFIXES for p in paths):
        # a missing file is a bad query (reported, exit status 1), not an error that stops the others
        return [(str(p), p, None) for p in paths]
    if len(paths) != 1:
        raise InputError(f"give one dataset (folder or list file) or only image files ({', '.join(IMAGE_SUFFIXES)}); "
                         f"got {len(paths)} paths")
    path = paths[0]
    if args.queries is not None:
        from imloc.tools.evaluation.results import read_query_list

        if not path.is_dir():
            raise DatasetError(f"{path} is not a folder (query list images are relative to it)")
        return [(name, path / name, cam) for name, cam in read_query_list(args.queries)]
    from imloc.maps.readers import read_dataset

    dataset = read_dataset(path, args.format, args.split)
    if not dataset.queries:
        raise DatasetError(f"dataset {path} has no queries" + ("" if args.split else " (pass --split?)"))
    return [(q.name, q.image_path, q.camera) for q in dataset.queries]


# glibc's mmap threshold grows with every large block freed (up to 32 MB), after which the per-query numpy arrays
# (MNN similarity, images) come from the heap and stay resident as fragments. Fixed at 256 KB, big blocks go back to
# the system when freed: peak RSS on s25 micro, 10 queries 240 -> 212 MB, poses identical (notes/footprint.md).
M_MMAP_THRESHOLD = -3  # mallopt parameter number (malloc.h)
MMAP_THRESHOLD_BYTES = 256 * 1024


def limit_heap_growth() -> bool:
    """Fix glibc's mmap threshold for this process (a no-op elsewhere, or when MALLOC_MMAP_THRESHOLD_ is set).
    Returns whether it was applied."""
    import ctypes
    import ctypes.util
    import os

    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False


def run(args: argparse.Namespace) -> int:
    import time

    from imloc.core.jsonio import emit_json
    from imloc.runtime.images import read_query
    from imloc.runtime.localizer import STAGES, Localizer
    from imloc.tools.evaluation.results import format_result_line, write_results
    from tqdm import tqdm

    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    limit_heap_growth()
    jobs = query_jobs(args)[: args.limit]
    localizer = Localizer(args.map, args.models, config_from_args(args))
    warm_s = None
    if args.warm_up:
        t0 = time.perf_counter()
        localizer.warm_up()
        warm_s = time.perf_counter() - t0
    sidecar = args.status_json or (args.out.with_name(args.out.name + ".json") if args.out else None)
    max_pixels = localizer.conf["image"]["max_pixels"]

    results: dict[str, dict] = {}
    counts: Counter = Counter()
    lock = threading.Lock()
    bar = tqdm(total=len(jobs), desc="localize", unit="query", disable=args.quiet, file=sys.stderr)

    def one(job):
        name, path, camera = job
        try:
            image, camera = read_query(path, camera, max_pixels)
            res = localizer.localize(image, camera).to_dict()
        except InputError as e:  # one bad image must not abort a whole run; bad input goes to stderr
            res = {"status": "invalid_input", "message": str(e), "R": None, "t": None}
            with lock:
                bar.write(f"imloc localize: {name}: {e}", file=sys.stderr)
        with lock:
            results[name] = res
            counts[res["status"]] += 1
            bar.set_postfix(ok=counts["ok"], failed=sum(counts.values()) - counts["ok"])
            bar.update(1)

    with ThreadPoolExecutor(args.workers) as pool:
        list(pool.map(one, jobs))
    bar.close()

    ordered = {name: results[name] for name, _, _ in jobs}
    poses = {n: (np.array(r["R"]), np.array(r["t"])) for n, r in ordered.items() if r["status"] == "ok"}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_results(args.out, poses)
    else:  # results alone on stdout (pipeable), the summary on stderr
        for name, (R, t) in poses.items():
            print(format_result_line(name, R, t))
    timed = [r["times"] for r in ordered.values() if "times" in r]
    invalid = counts["invalid_input"]
    summary = {
        "num_queries": len(jobs),
        "num_localized": len(poses),
        "num_invalid_input": invalid,
        "statuses": dict(counts),
        "warm_up_s": warm_s,
        "stages_median_s": {s: float(np.median([t[s] for t in timed])) if timed else None for s in STAGES},
    }
    report = {"map": str(args.map), "models": str(args.models), "results": str(args.out or "-"),
              "config": localizer.conf, "retrieval_model": localizer.retrieval_model, "summary": summary,
              "queries": ordered}
    if sidecar is not None:
        try:
            emit_json(report, sidecar, echo=False, indent=1)
        except OSError as e:
            raise ImlocError(f"cannot write {sidecar}: {e}") from None
    not_localized = len(jobs) - len(poses) - invalid
    line = (f"localized {len(poses)}/{len(jobs)} queries ({not_localized} read but not localized, {invalid} invalid "
            f"input) -> {args.out or 'stdout'}" + (f" (status: {sidecar})" if sidecar else ""))
    print(line, file=sys.stdout if args.out else sys.stderr)
    if not args.quiet and args.out is not None:
        emit_json(summary)
    return 1 if invalid else 0


