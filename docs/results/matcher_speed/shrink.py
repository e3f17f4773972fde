"""ONNX Runtime arena shrinkage (`memory.enable_memory_arena_shrinkage` on every run) against the product's
sessions, one variant per process (RESULTS "Matcher speed regression (issue 21)"); one JSON line. glibc's mmap
threshold is fixed as `imloc localize` fixes it.

    python docs/results/matcher_speed/shrink.py rss base|shrink MAP MODELS_DIR [N]   # N s25 queries, peak RSS
    python docs/results/matcher_speed/shrink.py speed base|shrink MODELS_DIR RUNS    # extractor + retrieval runs
"""

import hashlib
import json
import os
import resource
import statistics
import sys
import time

import onnxruntime as ort
from imloc.tools.cmd_localize import limit_heap_growth

limit_heap_growth()
import imloc.runtime.models as M  # noqa: E402

mode, variant = sys.argv[1], sys.argv[2]
data = os.environ.get("IMLOC_7SCENES", "../shared/data/7scenes-redkitchen")
shrink = None
if variant == "shrink":
    shrink = ort.RunOptions()
    shrink.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    run = M.Session.run
    M.Session.run = lambda self, names, feeds, run_options=None: run(self, names, feeds, run_options or shrink)
if mode == "rss":
    from imloc.maps.readers import read_dataset
    from imloc.runtime.images import read_query
    from imloc.runtime.localizer import Localizer

    queries = read_dataset(data, "7scenes", "s25").queries[:int(sys.argv[5]) if len(sys.argv) > 5 else None]
    loc = Localizer(sys.argv[3], sys.argv[4], {"threads": 2})
    poses, times = {}, []
    for q in queries:
        t0 = time.perf_counter()
        r = loc.localize(*read_query(q.image_path, q.camera))
        times.append(time.perf_counter() - t0)
        poses[q.name] = None if r.R is None else (r.R.tolist(), r.t.tolist())
    print(json.dumps(dict(variant=variant, onnxruntime=ort.__version__, queries=len(queries),
                          peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                          median_query_s=statistics.median(times),
                          poses_md5=hashlib.md5(json.dumps(poses).encode()).hexdigest()[:8])))
else:
    from imloc.export import parity

    image = parity.to_input(parity.load_rgb(f"{data}/frames/frame-000000.color.jpg", (480, 640)))
    sessions = {g: M.create_session(f"{sys.argv[3]}/{g}.onnx", 2) for g in ("xfeat", "xfeat_gem_pyr")}
    wall = {g: [] for g in sessions}
    cpu = {g: [] for g in sessions}
    for i in range(int(sys.argv[4]) + 1):
        for g, s in sessions.items():  # as a query runs them
            w0, c0 = time.perf_counter(), time.process_time()
            s.run(None, {s.get_inputs()[0].name: image})
            if i:  # the first is the warm-up
                wall[g].append(time.perf_counter() - w0)
                cpu[g].append(time.process_time() - c0)
    medians = {g: {"wall_ms": 1e3 * statistics.median(wall[g]), "cpu_ms": 1e3 * statistics.median(cpu[g])}
               for g in sessions}
    print(json.dumps(dict(variant=variant, load=os.getloadavg()[0], **medians)))
