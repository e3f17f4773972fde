"""Interleaved A/B of ONNX Runtime session variants on a matcher graph, with upstream torch in the same process
(issue 21, RESULTS "Matcher speed regression (issue 21)").

    python docs/results/matcher_speed/ab.py MODELS_DIR MODEL ROUNDS VARIANT... [--threads N] [--cpu] [--json F]

MODEL: lightglue or lighterglue (MODELS_DIR must hold it, its paired extractor and, for the adaptive variants,
MODEL_adaptive). The inputs are what `imloc bench export` feeds: the paired extractor's keypoints on 7-Scenes
frames 0 and 12 at 640x480. Every round runs each variant once, in a rotated order; reported: per variant the
median and min, and the median of the per-round ratios against the first variant (> 1: faster than it).
--cpu times process CPU seconds instead of wall seconds: on a shared, loaded machine CPU seconds measure the work,
wall seconds mostly the neighbours (torch's OpenMP loses most: a preempted thread stalls every parallel region).

Variants (ORT ones flush denormals on the calling thread, as `imloc.runtime.models.Session` does):
  prod          `create_session` as the product opens every graph: shared env arena, memory patterns off,
                the cached optimised graph loaded with optimisations disabled
  old           issue 4's options: one arena per session, memory patterns on, no cache, ORT_ENABLE_ALL
  arena / nomem old + the shared arena only / old + memory patterns off only
  arena_nomem   both (prod without the optimised-graph cache)
  cache         old, but the cached optimised graph loaded with ORT_DISABLE_ALL
  old_ext       old at ORT_ENABLE_EXTENDED;  old_nodaz: old without any denormal flushing
  old_spin      old with spinning intra-op workers;  old_t1: old at 1 intra-op thread
  adaptive / adaptive_old  the multi-graph adaptive matcher (`AdaptiveLightGlue`) with the product's options /
                with issue 4's (own arenas, memory patterns, no cache)
  torch / torch_fixed / torch_t1  upstream torch adaptive (as `bench export` runs it) / at fixed depth (the
                graph's computation) / adaptive at 1 torch thread
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from imloc.runtime import models as M
from imloc.runtime.denormals import flush_denormals, keep_fp_state

FRAMES = ("frame-000000", "frame-000012")


def features(models_dir: Path, model: str, data: Path, threads: int):
    from imloc.export import parity

    extractor = {"lightglue": "disk", "lighterglue": "xfeat"}[model]
    session = M.open_session(models_dir, extractor, threads=threads)
    feats = []
    for f in FRAMES:
        kp, sc, de = session.run(None, {"image": parity.to_input(parity.load_rgb(data / "frames" / f"{f}.color.jpg",
                                                                                   (480, 640)))})
        keep = sc[0] > 0
        feats += [kp[:, keep], de[:, keep]]
    return feats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models_dir", type=Path)
    p.add_argument("model", choices=("lightglue", "lighterglue"))
    p.add_argument("rounds", type=int)
    p.add_argument("variants", nargs="+")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cpu", action="store_true", help="time process CPU seconds instead of wall seconds")
    p.add_argument("--data", type=Path,
                   default=Path(os.environ.get("IMLOC_7SCENES", "../shared/data/7scenes-redkitchen")))
    p.add_argument("--json")
    a = p.parse_args()
    T = a.threads
    k0, d0, k1, d1 = features(a.models_dir, a.model, a.data, T)
    size = np.array([[640.0, 480.0]], np.float32)
    feed = dict(kpts0=k0, kpts1=k1, desc0=d0, desc1=d1, size0=size, size1=size.copy())
    path = a.models_dir / f"{a.model}.onnx"
    ALL = ort.GraphOptimizationLevel.ORT_ENABLE_ALL

    def opts(arena=False, mem=True, level=ALL, spin=False, threads=T, daz=True):
        o = M.session_options(threads, spinning=spin, shared_arena=arena)
        o.graph_optimization_level = level
        o.enable_mem_pattern = mem
        if not daz:
            o.add_session_config_entry("session.set_denormal_as_zero", "0")
        return o

    def raw(graph, options):
        with keep_fp_state():
            return ort.InferenceSession(str(graph), options, providers=["CPUExecutionProvider"])

    cache = M.optimized_graph_cache(path, None)
    if cache is not None and not cache.is_file():
        M.create_session(path, T)  # writes the cache entry
    disabled = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sessions = {
        "prod": lambda: M.create_session(path, T).session,
        "old": lambda: raw(path, opts()),
        "arena": lambda: raw(path, opts(arena=True)),
        "nomem": lambda: raw(path, opts(mem=False)),
        "arena_nomem": lambda: raw(path, opts(arena=True, mem=False)),
        "cache": lambda: raw(cache, opts(level=disabled)),
        "old_ext": lambda: raw(path, opts(level=ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)),
        "old_nodaz": lambda: raw(path, opts(daz=False)),
        "old_spin": lambda: raw(path, opts(spin=True)),
        "old_t1": lambda: raw(path, opts(threads=1)),
    }
    runners = {}
    for v in a.variants:
        if v in sessions:
            s = sessions[v]()
            if v == "old_nodaz":
                runners[v] = lambda s=s: s.run(None, feed)[0]
            else:
                def run(s=s):
                    with flush_denormals():
                        return s.run(None, feed)[0]
                runners[v] = run
        elif v in ("adaptive", "adaptive_old"):
            from imloc.runtime.lightglue_adaptive import AdaptiveLightGlue

            saved, env = M.session_options, os.environ.get("IMLOC_ORT_CACHE")
            if v == "adaptive_old":  # issue 4's options for every part graph
                os.environ["IMLOC_ORT_CACHE"] = "0"
                M.session_options = lambda threads=None, inter_threads=1, spinning=False, shared_arena=True, f=saved: (
                    f(threads, inter_threads, spinning, shared_arena=False))
            try:
                r = AdaptiveLightGlue(a.models_dir, f"{a.model}_adaptive", device="cpu", threads=T)
            finally:
                M.session_options = saved
                os.environ.pop("IMLOC_ORT_CACHE", None) if env is None else os.environ.update(IMLOC_ORT_CACHE=env)
            runners[v] = lambda r=r: r(**feed)["matches0"]
        elif v.startswith("torch"):
            import torch
            from imloc.export import parity

            torch.set_num_threads(T)
            ref = parity.ReferenceMatcher(a.model, None, adaptive=v != "torch_fixed")
            args6 = (k0, k1, d0, d1, size, size.copy())

            def run_torch(ref=ref, one=v == "torch_t1", args6=args6):
                if one:
                    torch.set_num_threads(1)
                try:
                    return ref(*args6)[0]
                finally:
                    torch.set_num_threads(T)
            runners[v] = run_torch
        else:
            raise SystemExit(f"unknown variant {v!r}")
    fixed = [runners[v]() for v in runners if v in sessions]  # warm-up, and every fixed-graph variant agrees
    assert all(np.array_equal(fixed[0], m) for m in fixed), "fixed-graph variants disagree"
    for v in runners:
        if v not in sessions:
            runners[v]()
    names = list(runners)
    times = {v: [] for v in names}
    other = {v: [] for v in names}
    loads = []
    for i in range(a.rounds):
        for v in names[i % len(names):] + names[:i % len(names)]:
            w0, c0 = time.perf_counter(), time.process_time()
            runners[v]()
            w, c = time.perf_counter() - w0, time.process_time() - c0
            times[v].append(c if a.cpu else w)
            other[v].append(w if a.cpu else c)
        loads.append(os.getloadavg()[0])
        print(f"round {i} load {loads[-1]:.1f} " + " ".join(f"{v}={times[v][-1]:.3f}" for v in names), flush=True)
    base = names[0]
    metric = "cpu" if a.cpu else "wall"
    report = {"model": a.model, "threads": T, "metric": metric, "onnxruntime": ort.__version__,
              "load_min_max": [min(loads), max(loads)], "variants": {}}
    print(f"\n{a.model}, {T} threads, {a.rounds} rounds, {metric} s, load {min(loads):.1f}-{max(loads):.1f}, "
          f"onnxruntime {ort.__version__}")
    for v in names:
        row = {"median": statistics.median(times[v]), "min": min(times[v]),
               f"{base}_over_this": statistics.median([b / x for b, x in zip(times[base], times[v])]),
               "other_metric_median": statistics.median(other[v]), "times": times[v]}
        report["variants"][v] = row
        print(f"  {v:14s} median {row['median']:.3f} min {row['min']:.3f}  {base}/{v} {row[f'{base}_over_this']:.3f}"
              f"  ({'wall' if a.cpu else 'cpu'} median {row['other_metric_median']:.3f})")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
