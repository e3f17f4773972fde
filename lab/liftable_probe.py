"""Probe: match only the map keypoints that the stored depth lifts (RESULTS "Photos as cameras take them", speed).

argv: DATASET FORMAT SPLIT MAP MODELS [SEEDS]; SPLIT "" for none. Each seed localizes every query twice, with all map
keypoints and with only the liftable ones (masked in the matcher's cache after warm-up); prints the paired per-query
difference of seed-averaged errors (a miss counts 1 m) and the median CPU seconds per query of each.
"""

import sys
import time

import numpy as np
from imloc.core.geometry import pose_errors
from imloc.maps.readers import read_dataset
from imloc.runtime import lifting
from imloc.runtime.localizer import Localizer


def mask_unliftable(loc: Localizer) -> None:
    """Keep, in every map image's cached features, only the keypoints whose stored depth lifts them."""
    for i in range(len(loc.names)):
        f = loc.matcher.map_features(i, loc.matcher.working_max_size)
        im = loc.reader.images[i]
        _, ok = lifting.lift(f["keypoints"], loc.maps.depth(i), loc.reader.rgb_camera(i), loc.reader.depth_camera(i),
                             im.R, im.t, loc.conf["lifting"])
        f["valid"] = f["valid"] & ok


def run(dataset, map_path: str, models: str, seeds: int) -> dict:
    out = {}
    for mode in ("all", "liftable"):
        errors, cpu = [], []
        for seed in range(seeds):
            loc = Localizer(map_path, models, {"seed": seed, "matching": {"persist_map_features": False}})
            loc.warm_up()
            if mode == "liftable":
                mask_unliftable(loc)
            row = []
            for q in dataset.queries:
                image = q.load_image()
                c0 = time.process_time()
                res = loc.localize(image, q.camera)
                cpu.append(time.process_time() - c0)
                row.append(pose_errors(res.R, res.t, q.R, q.t)[0] if res.success else 1.0)
            errors.append(row)
        out[mode] = (np.mean(errors, axis=0), float(np.median(cpu)))
    return out


if __name__ == "__main__":
    data, fmt, split, map_path, models = sys.argv[1:6]
    seeds = int(sys.argv[6]) if len(sys.argv) > 6 else 3
    res = run(read_dataset(data, fmt, split or None), map_path, models, seeds)
    a, b = res["all"][0], res["liftable"][0]
    print(f"median all {100 * np.median(a):.3f} cm, liftable {100 * np.median(b):.3f} cm; paired "
          f"{100 * np.median(b - a):+.3f} cm, better on {int((b < a).sum())}/{len(a)}; CPU s per query "
          f"{res['all'][1]:.3f} -> {res['liftable'][1]:.3f}")
