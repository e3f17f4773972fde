"""Print `imloc bench ablation` JSON reports as the rows of docs/RESULTS.md ("Two-view keypoints", "Storage
settings against the targets", "Small objects matched larger"). usage: python lab/ablation_rows.py REPORT.json ...

Beside the report's own paired figures: queries better / worse than the first variant where the seed-averaged
translation error moves by more than 5 % and 0.2 mm (a failure counts as infinitely far), the counts RESULTS quotes."""

import json
import sys

import numpy as np


def better_worse(trans: list, reference: list) -> tuple[int, int]:
    t = np.array([np.inf if x is None else x for x in trans], float)
    r = np.array([np.inf if x is None else x for x in reference], float)
    moved = np.isfinite(t) | np.isfinite(r)
    with np.errstate(invalid="ignore"):
        margin = np.maximum(0.05 * np.minimum(t, r), 2e-4)
        better = moved & (t < r) & ((r - t > margin) | ~np.isfinite(r))
        worse = moved & (t > r) & ((t - r > margin) | ~np.isfinite(t))
    return int(better.sum()), int(worse.sum())


for path in sys.argv[1:]:
    with open(path) as f:
        d = json.load(f)
    print("==", path, d["num_queries"], "queries")
    first = d["variants"][0]
    for v in d["variants"]:
        recall = v["recall"] if isinstance(v["recall"], float) else min(v["recall"].values())
        row = (f"  {v['name']:14s} {v['median_trans_m'] * 100:.3f} cm {v['median_rot_deg']:.3f} deg "
               f"recall {recall:.3f}")
        if "false_accepts" in v:
            row += f" false ok {v['false_accepts']:.2f}"
        if "queries_better" in v:
            row += f"  paired {v['paired_median_dtrans_m'] * 100:+.4f} cm, {v['queries_better']} better"
        if v is not first and "per_query_trans_m" in v and "per_query_trans_m" in first:
            better, worse = better_worse(v["per_query_trans_m"], first["per_query_trans_m"])
            row += f" | better / worse by 5 %: {better} / {worse}"
        print(row)
