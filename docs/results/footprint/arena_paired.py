# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
import sys, time, numpy as np
from imloc.tools.cmd_localize import limit_heap_growth
print("heap limited", limit_heap_growth())
import onnxruntime as ort
from imloc.runtime.manifest import session_options
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.images import resize_image, to_tensor
r = open_map("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc")
x = to_tensor(resize_image(r.rgb(5), 640, 480))
def make(path, arena):
    o = session_options(2); 
    if not arena:
        o = session_options(2, shared_arena=False); o.enable_cpu_mem_arena = False; o.enable_mem_pattern = False
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])
S = {(m, a): make(f"/work/main/out/ba/models/{m}.onnx", a) for m in ("xfeat", "xfeat_gem_pyr") for a in (True, False)}
T = {k: [] for k in S}
for _ in range(12):
    for k, s in S.items():
        t = time.perf_counter(); s.run(None, {"image": x}); T[k].append(time.perf_counter() - t)
for k, v in T.items(): print(k, f"median {np.median(v)*1e3:.0f} ms min {np.min(v)*1e3:.0f} ms")
