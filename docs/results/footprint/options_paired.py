# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
"""Per-model latency with main's session options (own arena, memory patterns) vs this branch's (shared arena, no
patterns), interleaved in one process: options_paired.py THREADS."""
import sys, time
import numpy as np
import onnxruntime as ort
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.images import resize_image, to_tensor
from imloc.runtime.models import session_options

threads = int(sys.argv[1])
r = open_map("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc")
x = to_tensor(resize_image(r.rgb(5), 640, 480))
S = {}
for m in ("xfeat", "xfeat_gem_pyr"):
    for new in (False, True):
        o = session_options(threads, shared_arena=new)
        S[(m, "branch" if new else "main")] = ort.InferenceSession(f"/work/main/out/ba/models/{m}.onnx", o,
                                                                     providers=["CPUExecutionProvider"])
T = {k: [] for k in S}
for s in S.values():
    s.run(None, {"image": x})
for _ in range(15):
    for k, s in S.items():
        t = time.perf_counter(); s.run(None, {"image": x}); T[k].append(time.perf_counter() - t)
for k, v in T.items():
    print(threads, k, f"median {np.median(v) * 1e3:.0f} ms min {np.min(v) * 1e3:.0f} ms")
