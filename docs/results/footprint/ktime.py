# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
"""Sum of kernel times per run (ORT profiler, 1 thread): less sensitive to other processes than wall time."""
import json
import os
import sys

import numpy as np
import onnxruntime as ort
from imloc.runtime.mapfile.reader import open_map
from imloc.runtime.images import resize_image, to_tensor

r = open_map('/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc')
x = to_tensor(resize_image(r.rgb(5), 640, 480))
res = {}
for rep in range(2):
  for p in sys.argv[1:]:
    o = ort.SessionOptions(); o.intra_op_num_threads = 1; o.enable_profiling = True
    s = ort.InferenceSession(p, o, providers=['CPUExecutionProvider'])
    for _ in range(6): s.run(None, {'image': x})
    f = s.end_profiling(); ev = json.load(open(f)); os.remove(f)
    runs = [e['dur'] for e in ev if e.get('cat') == 'Session' and e['name'] == 'model_run'][1:]
    res.setdefault(p, []).extend(runs)
base = np.min(res[sys.argv[1]])
for p, v in res.items(): print(f"{p.split('/')[-1]:26s} model_run min {np.min(v)/1e3:6.1f} ms median {np.median(v)/1e3:6.1f} ms  speedup(min) {base/np.min(v):.2f}")
