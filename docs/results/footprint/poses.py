# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
"""R,t of the first 10 s25 queries against the micro map: `poses.py OUT.npz [CONFIG_JSON]`; `poses.py A.npz B.npz` compares."""
import json
import sys

import numpy as np

if sys.argv[2:] and sys.argv[2].endswith(".npz"):
    a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
    d = max(float(np.abs(a[k] - b[k]).max()) for k in a.files)
    print(f"{len(a.files)} arrays, max |diff| = {d:.3g}", "IDENTICAL" if d == 0 else "DIFFERENT"); sys.exit(0)
from imloc.maps.readers import read_dataset
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer

conf = json.loads(sys.argv[2]) if sys.argv[2:] else {}
ds = read_dataset("/work/shared/data/7scenes-redkitchen", "7scenes", "s25")
loc = Localizer("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc", "/work/main/out/ba/models", conf)
out = {}
for q in ds.queries[:10]:
    r = loc.localize(*read_query(q.image_path, q.camera))
    out[q.name + "_R"], out[q.name + "_t"] = r.R, r.t
np.savez(sys.argv[1], **out)
print("saved", sys.argv[1])
