# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
"""Extractor and retrieval latency per precision, interleaved (same load for all): models_paired.py MODELS THREADS."""
import json
import sys
import time

import numpy as np
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.images import resize_image, to_tensor
from imloc.runtime.models import load_model

models, threads = sys.argv[1], int(sys.argv[2])
r = open_map("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc")
x = to_tensor(resize_image(r.rgb(5), 640, 480))  # both models see 640x480 on s25 (working size / resize policy)
names = ["xfeat", "xfeat_int8", "xfeat_fp16", "xfeat_gem_pyr", "xfeat_gem_pyr_int8", "xfeat_gem_pyr_fp16"]
sess = {n: load_model(models, n, device="cpu", threads=threads) for n in names}
for s in sess.values(): s(image=x)
t = {n: [] for n in names}
for _ in range(int(sys.argv[3]) if sys.argv[3:] else 15):
    for n, s in sess.items():
        t0 = time.perf_counter(); s(image=x); t[n].append(time.perf_counter() - t0)
out = {n: {"median_ms": 1e3 * float(np.median(v)), "min_ms": 1e3 * float(np.min(v))} for n, v in t.items()}
for n in names:
    base = n.replace("_int8", "").replace("_fp16", "")
    out[n]["speedup_vs_fp32_median"] = out[base]["median_ms"] / out[n]["median_ms"]
    out[n]["speedup_vs_fp32_min"] = out[base]["min_ms"] / out[n]["min_ms"]
print(json.dumps({"threads": threads, **out}, indent=1))
