"""Print `imloc bench ablation` JSON reports as the rows of docs/RESULTS.md ("Two-view keypoints", "Storage
settings against the targets"). usage: python lab/ablation_rows.py REPORT.json ..."""

import json
import sys

for path in sys.argv[1:]:
    with open(path) as f:
        d = json.load(f)
    print("==", path, d["num_queries"], "queries")
    for v in d["variants"]:
        row = (f"  {v['name']:14s} {v['median_trans_m'] * 100:.3f} cm {v['median_rot_deg']:.3f} deg "
               f"recall {v['recall']:.3f}")
        if "queries_better" in v:
            row += f"  paired {v['paired_median_dtrans_m'] * 100:+.4f} cm, {v['queries_better']} better"
        print(row)
