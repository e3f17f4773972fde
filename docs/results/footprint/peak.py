# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
import sys, resource, time, json, hashlib
from imloc.tools.cmd_localize import limit_heap_growth
limit_heap_growth()
import onnxruntime as ort
if sys.argv[1] == "same":
    info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 1, -1, -1))
from imloc.maps.readers import read_dataset
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer
ds = read_dataset("/work/shared/data/7scenes-redkitchen", "7scenes", "s25")
loc = Localizer("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc", "/work/main/out/ba/models", {"threads": 2})
out = {}; ts = []
for q in ds.queries[:int(sys.argv[2])]:
    t = time.perf_counter(); r = loc.localize(*read_query(q.image_path, q.camera)); ts.append(time.perf_counter() - t)
    out[q.name] = (r.R.tolist(), r.t.tolist())
print(sys.argv[1], f"maxrss {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024:.0f} MB median {sorted(ts)[len(ts)//2]:.3f}s poses {hashlib.md5(json.dumps(out).encode()).hexdigest()[:8]}", loc.cache_bytes())
