"""`imloc bench build`: map building throughput with depth by triangulation, per engine and worker count.

One run per (engine, workers): `triangulated_frames` (matching to covisible views + 1-DoF triangulation, into a
fresh cache folder) then `builder.pack` (encoding, container, verify), exactly what `imloc pack --depth
triangulate` runs (without retrieval descriptors). Reported per run: seconds per image (wall, and per stage:
depth and encoding wall; extract / match / triangulate / densify from the workers' own clocks), images per
hour, the engine's per-task overhead (Ray: a no-op actor call's round trip), and the bytes moved per image
(pickled task and results through the engine; result files through the cache folder). Every run's map must
be byte-identical to the first one's (`identical_maps`).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pickle
import platform
import shutil
import time
from pathlib import Path

import numpy as np
from imloc.core.errors import DatasetError, InputError
from imloc.tools.common import DEFAULT_DATA, ensure_models, matcher_models

NOOP_CALLS = 50  # round trips averaged for the per-task overhead


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="map building throughput (depth by triangulation) per engine and workers",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="7-Scenes folder (default: the shared one)")
    p.add_argument("--split", default="s25", help="7-Scenes split whose mapping frames are built (default s25)")
    p.add_argument("--frames", type=int, default=None, help="build N of the mapping frames (evenly spread)")
    p.add_argument("--preset", default="micro", help="map preset (default micro)")
    p.add_argument("--engine", nargs="+", default=["local"], choices=("local", "ray"), help="engines to run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to run (default 1 2)")
    p.add_argument("--ray-address", default=None, help="Ray cluster to join (default: a local instance)")
    p.add_argument("--work", type=Path, default=Path("out/bench-build"), help="folder for maps, caches, models")
    p.add_argument("--models", type=Path, default=None, help="models folder (default WORK/models, exported if missing)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


class _Measured:
    """An engine whose task and result traffic is counted (pickled sizes: what a pipe or Ray moves)."""

    def __init__(self, engine, moves: bool):
        self.engine, self.name, self.moves = engine, engine.name, moves  # moves: results cross a process boundary
        self.task_bytes = self.result_bytes = 0

    @property
    def retried(self) -> list[str]:
        return self.engine.retried

    def run(self, task, indices, **kw):
        if self.name == "ray":  # each actor fetches the task once; forked workers inherit it (nothing moves)
            from ray import cloudpickle  # what Ray serializes the task with (frames may hold closures)

            self.task_bytes += self.engine.workers * len(cloudpickle.dumps(task))
        for index, result in self.engine.run(task, indices, **kw):
            if self.moves:
                self.result_bytes += len(pickle.dumps(result, protocol=5))
            yield index, result


def _frames(args) -> list:
    from imloc.maps.builder import select_frames
    from imloc.maps.readers import read_dataset

    if not Path(args.data).exists():
        raise DatasetError(f"7-Scenes folder {args.data} does not exist (--data DIR)")
    frames = select_frames(read_dataset(args.data, "7scenes", args.split).mapping)
    if args.frames:
        if args.frames < 2:
            raise InputError(f"--frames must be >= 2, got {args.frames}")
        keep = np.unique(np.linspace(0, len(frames) - 1, min(args.frames, len(frames))).round().astype(int))
        frames = [frames[i] for i in keep]
    return frames


def one_run(frames: list, engine_name: str, workers: int, args, models: Path) -> dict:
    """Build the map once with a fresh cache; the run's row of the JSON."""
    from imloc.maps import builder
    from imloc.maps.depth import triangulated_frames
    from imloc.maps.depth.cache import load_result
    from imloc.maps.engines import LocalEngine, RayEngine
    from imloc.maps.presets import preset

    settings = preset(args.preset)
    tag = f"{engine_name}-w{workers}"
    cache, out = args.work / f"cache-{tag}", args.work / f"{tag}.imloc"
    if cache.exists():
        shutil.rmtree(cache)  # a fresh cache: every image is estimated in this run
    from imloc.core.parallel import fork_pool_is_safe

    pooled = engine_name == "ray" or (workers > 1 and fork_pool_is_safe())
    engine = _Measured(LocalEngine(workers) if engine_name == "local" else RayEngine(workers, args.ray_address),
                       pooled)
    overhead = None
    if engine_name == "ray":
        overhead = engine.engine.ping_s(NOOP_CALLS)  # also starts the actors, outside the timed stages
    t0 = time.perf_counter()
    est = triangulated_frames(frames, models, progress=not args.quiet, depth_size=settings.depth_size,
                              cache_dir=cache, stride=settings.stride, engine=engine)
    t_depth = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = builder.pack(est, out, settings, meta={"preset": args.preset, "created": {"depth": "triangulate"}},
                          progress=not args.quiet, engine=engine)
    t_pack = time.perf_counter() - t0
    if engine_name == "ray":
        engine.engine.close()
    n = result.num_images
    results = list(cache.rglob("*.npz"))  # the map's results, their matches, the probe's (all via the cache)
    stats = [load_result(p)["stats"] for p in cache.glob("*/*.npz") if not p.parent.name.startswith("matches-")]
    stages = {k: float(np.mean([s["times"][k] for s in stats])) for k in stats[0]["times"]} if stats else {}
    s_per_image = (t_depth + t_pack) / n
    return {
        "engine": engine_name, "workers": workers, "images": n,
        "s_per_image": s_per_image, "images_per_hour": 3600.0 / s_per_image,
        "task_overhead_s": overhead,
        "stages_s_per_image": {"depth_wall": t_depth / n, "encode_pack_wall": t_pack / n,
                               **{f"{k}_worker": v for k, v in stages.items()}},
        "mean_covisible": float(np.mean([s["covisible"] for s in stats])) if stats else None,
        "bytes_per_image": {"tasks_to_workers": engine.task_bytes / n, "results_to_driver": engine.result_bytes / n,
                            "cache_files": sum(p.stat().st_size for p in results) / n},
        "retried": len(engine.retried), "separate_workers": pooled,
        "map_bytes": result.num_bytes,
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
    }


def run(args: argparse.Namespace) -> int:
    import cv2
    from imloc.core.jsonio import emit_json
    from imloc.maps.depth import merge
    from imloc.maps.engines import import_ray

    if any(w < 1 for w in args.workers):
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    # No OpenCV thread pool here: the local engine forks this process (a child inheriting one hangs).
    cv2.setNumThreads(1)
    frames = _frames(args)
    models = args.models or args.work / "models"
    ensure_models(models, matcher_models(merge(None)["matcher"]), explicit=args.models is not None)
    args.work.mkdir(parents=True, exist_ok=True)
    ray_init_s = None
    if "ray" in args.engine:
        ray = import_ray()
        t0 = time.perf_counter()
        ray.init(address=args.ray_address, num_cpus=None if args.ray_address else max(args.workers),
                 include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        ray_init_s = time.perf_counter() - t0
    runs = []
    # Local multi-worker runs first: a one-worker local run opens ONNX sessions in this process, after which
    # forking is unsafe (imloc.core.parallel) and later pools would run in-process.
    order = sorted(((e, w) for e in args.engine for w in args.workers), key=lambda r: (r[0] != "local", -r[1]))
    for engine_name, workers in order:
        runs.append(one_run(frames, engine_name, workers, args, models))
    runs.sort(key=lambda r: (args.engine.index(r["engine"]), args.workers.index(r["workers"])))
    emit_json({
        "benchmark": "build", "data": str(args.data), "split": args.split, "preset": args.preset,
        "images": len(frames), "depth": "triangulate", "mapping_conf": merge(None),
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average": list(os.getloadavg()), "ray_init_s": ray_init_s,
        "identical_maps": len({r["sha256"] for r in runs}) == 1, "runs": runs,
    }, args.json)
    return 0
