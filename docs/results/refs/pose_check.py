"""Localize 10 s25 queries of 7-Scenes redkitchen against the micro-triangulate map; save R, t, status, inliers.
First 5 queries before warm_up (map RGB decoded on demand), last 5 after warm_up (cached features)."""
import os
import sys

import numpy as np
from imloc.maps.readers import read_dataset
from imloc.runtime.localizer import Localizer

out = sys.argv[1]
ds = read_dataset(os.environ.get("IMLOC_7SCENES", "../shared/data/7scenes-redkitchen"), "7scenes", "s25")
qs = [ds.queries[i] for i in np.unique(np.linspace(0, len(ds.queries) - 1, 10).round().astype(int))]
loc = Localizer("out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc", "out/ba/models",
                {"device": "cpu", "threads": 1})
res = {}
for k, q in enumerate(qs):
    if k == 5:
        loc.warm_up()
    r = loc.localize(q.load_image(), q.camera)
    res[q.name] = r
    print(q.name, r.status, r.num_inliers, r.num_correspondences, flush=True)
np.savez(out, names=np.array(list(res)), status=np.array([str(r.status) for r in res.values()]),
         R=np.array([r.R if r.R is not None else np.full((3, 3), np.nan) for r in res.values()]),
         t=np.array([r.t if r.t is not None else np.full(3, np.nan) for r in res.values()]),
         inliers=np.array([r.num_inliers for r in res.values()]),
         ncorr=np.array([r.num_correspondences for r in res.values()]))
