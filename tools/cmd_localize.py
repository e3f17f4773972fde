"""`imloc localize --map MAP --models DIR PATH --out results.txt`: localize a dataset's queries (or an
hloc-style query list, `--queries list.txt`, images relative to PATH) against a map.

Writes hloc results (`name qw qx qy qz tx ty tz`, world-to-camera) for the localized queries only;
per-query status, inliers, retrieved images and stage times go to a JSON sidecar (`results.txt.json`
or `--status-json`). A query that is not localized (or whose image is unusable) is absent from the
results file, which `imloc eval` counts as a failure.
"""

from __future__ import annotations

import argparse
import json
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from imloc.maps.errors import DatasetError, ImlocError, InputError

FORMATS = ("7scenes", "colmap", "kapture", "cambridge", "list", "auto")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="localize query images against a map", description=__doc__)
    p.add_argument("path", type=Path, help="dataset folder (or the folder the --queries images are relative to)")
    p.add_argument("--map", required=True, type=Path, help="map file (.imloc)")
    p.add_argument("--models", required=True, type=Path, help="models folder (manifest.json + ONNX graphs)")
    p.add_argument("--out", required=True, type=Path, help="results file to write")
    p.add_argument("--format", default="auto", metavar="|".join(FORMATS), help="dataset format (default auto)")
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


def query_jobs(args: argparse.Namespace) -> list[tuple[str, Path, object]]:
    """[(name, image path, Camera)] from a query list or a dataset's query side."""
    if args.queries is not None:
        from imloc.maps.results import read_query_list

        if not args.path.is_dir():
            raise DatasetError(f"{args.path} is not a folder (query list images are relative to it)")
        return [(name, args.path / name, cam) for name, cam in read_query_list(args.queries)]
    from imloc.maps.readers import read_dataset

    dataset = read_dataset(args.path, args.format, args.split)
    if not dataset.queries:
        raise DatasetError(f"dataset {args.path} has no queries" + ("" if args.split else " (pass --split?)"))
    return [(q.name, q.image_path, q.camera) for q in dataset.queries]


def run(args: argparse.Namespace) -> int:
    from imloc.maps.results import write_results
    from imloc.runtime.localizer import STAGES, Localizer
    from imloc.tools.jsonout import emit_json
    from tqdm import tqdm

    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    jobs = query_jobs(args)[: args.limit]
    localizer = Localizer(args.map, args.models, config_from_args(args))
    sidecar = args.status_json or args.out.with_name(args.out.name + ".json")

    results: dict[str, dict] = {}
    counts: Counter = Counter()
    lock = threading.Lock()
    bar = tqdm(total=len(jobs), desc="localize", unit="query", disable=args.quiet)

    def one(job):
        name, path, camera = job
        try:
            res = localizer.localize(path, camera).to_dict()
        except InputError as e:  # one bad image must not abort a whole run
            res = {"status": "invalid_input", "message": str(e), "R": None, "t": None}
            bar.write(f"{name}: {e}")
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_results(args.out, poses)
    timed = [r["times"] for r in ordered.values() if "times" in r]
    summary = {
        "num_queries": len(jobs),
        "num_localized": len(poses),
        "statuses": dict(counts),
        "stages_median_s": {s: float(np.median([t[s] for t in timed])) if timed else None for s in STAGES},
    }
    report = {"map": str(args.map), "models": str(args.models), "results": str(args.out), "config": localizer.conf,
              "retrieval_model": localizer.retrieval_model, "summary": summary, "queries": ordered}
    try:
        emit_json_quiet(report, sidecar)
    except OSError as e:
        raise ImlocError(f"cannot write {sidecar}: {e}") from None
    print(f"localized {len(poses)}/{len(jobs)} queries -> {args.out} (status: {sidecar})")
    if not args.quiet:
        emit_json(summary)
    return 0


def emit_json_quiet(obj: dict, path: Path) -> None:
    """Write JSON to `path` only (the per-query sidecar is too long for the terminal)."""
    import os
    import tempfile

    from imloc.tools.jsonout import _default

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=_default)
        f.write("\n")
    os.replace(tmp, path)
