# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
import json
import resource
import sys
import time

variant = sys.argv[1]
import imloc.runtime.manifest as man
import onnxruntime as ort

orig = man.session_options
def opts(threads=None, inter_threads=1, spinning=False):
    o = orig(threads, inter_threads, spinning)
    if "noarena" in variant: o.enable_cpu_mem_arena = False
    if "nopattern" in variant: o.enable_mem_pattern = False
    if "shared" in variant: o.add_session_config_entry("session.use_env_allocators", "1")
    return o
man.session_options = opts
if "shared" in variant:
    mi = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(mi, ort.OrtArenaCfg(0, 1 if "same" in variant else 0, -1, -1))
if "blockmnn" in variant:
    import imloc.runtime.matching as mm
    import numpy as np
    def mnn(q, r, min_cossim, block=512):
        qi, ri = np.nonzero(q["valid"])[0], np.nonzero(r["valid"])[0]
        if len(qi) == 0 or len(ri) == 0:
            return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.float32)
        dq, dr = q["descriptors"][qi], r["descriptors"][ri]
        nn01 = np.empty(len(qi), np.intp); best = np.empty(len(qi), np.float32); colmax = np.full(len(ri), -np.inf, np.float32)
        for s in range(0, len(qi), block):
            sim = dq[s:s+block] @ dr.T
            a = sim.argmax(1); nn01[s:s+block] = a; best[s:s+block] = sim[np.arange(len(a)), a]
            np.maximum(colmax, sim.max(0), out=colmax)
        ok = (best >= colmax[nn01]) & (best >= min_cossim)
        return qi[ok], ri[nn01[ok]], best[ok].astype(np.float32)
    mm._mutual_nn = mnn
from imloc.maps.readers import read_dataset
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer

ds = read_dataset("/work/shared/data/7scenes-redkitchen", "7scenes", "s25")
loc = Localizer("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc", "/work/main/out/ba/models", {"threads": 2})
out = {}; ts=[]
for q in ds.queries[:int(sys.argv[2])]:
    t=time.perf_counter(); r = loc.localize(*read_query(q.image_path, q.camera)); ts.append(time.perf_counter()-t)
    out[q.name] = (r.R.tolist(), r.t.tolist())
import hashlib

print(f"{variant:28s} maxrss {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024:.0f} MB  median {sorted(ts)[len(ts)//2]:.3f}s poses {hashlib.md5(json.dumps(out).encode()).hexdigest()[:8]}")
