"""Lab probe: the map images' match noise per set, as the distance (px) of each cached match from its epipolar plane.

argv: DATA FORMAT SPLIT BASE   (SPLIT "-" for none; BASE e.g. synthetic-all, the out/ba2 map name's prefix)
Re-runs the default full_tri triangulation from the base map's cached matches (copied to /tmp, so the repository's
cache is untouched) and records, for every observation the triangulation sees, asin(|u . n|) * focal, n the normal
of the plane of the reference ray and the baseline. One JSON line per set (epipolar_noise.jsonl beside this file).
Question asked: does the map-side match noise predict the RANSAC threshold a set prefers?
"""

import glob
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from imloc.maps import depth as mapping
from imloc.maps.depth import triangulation
from imloc.tools.cmd_pack import load_map_frames

data, fmt, split, base = sys.argv[1:5]
split = None if split == "-" else split
residuals = []
triangulate = triangulation.triangulate_pixels


def recording(d: dict, conf=None) -> dict:
    a = np.einsum("mij,mj->mi", np.asarray(d["R_rel"])[d["view"]], np.asarray(d["rays"])[d["pixel"]])
    n = np.cross(a, np.asarray(d["t_rel"])[d["view"]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    u = np.asarray(d["bearing"])
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    residuals.append(np.arcsin(np.abs((u * n).sum(1))) * float(d["focal"]))
    return triangulate(d, conf)


triangulation.triangulate_pixels = recording  # the estimator calls it through the module
tmp = Path("/tmp/epi/cache-" + base)
shutil.rmtree(tmp, ignore_errors=True)
tmp.mkdir(parents=True)
for m in glob.glob(f"out/ba2/maps/{base}-full-triangulate.imloc.depth-work/matches-*"):
    shutil.copytree(m, tmp / Path(m).name)
mapping.triangulated_frames(load_map_frames(data, fmt, split), models_dir="out/ba/models", progress=False,
                            depth_size=560, cache_dir=tmp, workers=1)
r = np.concatenate(residuals)
print(json.dumps({"set": base, "n": len(r), "p25_50_75_90": np.percentile(r, [25, 50, 75, 90]).round(3).tolist(),
                  "median_below4": float(np.median(r[r < 4])), "median_below8": float(np.median(r[r < 8])),
                  **{f"frac_below{k}": float((r < k).mean()) for k in (1, 2, 4)}}))
