#!/bin/bash
cd "$(dirname "$0")/../../.." && source .venv/bin/activate  # the repository root
D=../shared/data
C=$1
for spec in "../../main/out/synroom/synthetic.txt list" "middlebury-templering/imloc.list list" "strecha-castle-p30/imloc.list list" "nerf-synthetic-mic/imloc.list list" "7scenes-redkitchen 7scenes s25"; do
  set -- $spec
  sp=(); [ -n "$3" ] && sp=(--split $3)
  n=$(echo $1 | sed "s#../../main/out/synroom/synthetic.txt#synroom#" | cut -d/ -f1)
  for pre in full micro; do
    python docs/results/triangulation/adaptive_cauchy_probe.py $C docs/results/triangulation/adaptive/adapt${C}_${n}_$pre.json $D/$1 --format $2 "${sp[@]}" --preset $pre \
      --depth-base triangulate --seeds 3 --work out/ba2 --variants adapt='{"depth":"triangulate"}' > /dev/null 2>&1
    python - <<PY
import json, numpy as np
a = json.load(open("docs/results/triangulation/adaptive/adapt${C}_${n}_$pre.json"))["variants"][0]
b = {v["name"]: v for v in json.load(open("docs/results/triangulation/cauchy_${n}_$pre.json"))["variants"]}
for ref in ("4px", "c025"):
    r = np.array(b[ref]["per_query_trans_m"], float); x = np.array(a["per_query_trans_m"], float)
    d = x - r
    print("$n $pre C=$C vs", ref, "median %.3f -> %.3f cm, paired %+.4f cm, better %d of %d" % (b[ref]["median_trans_m"]*100, a["median_trans_m"]*100, np.median(d)*100, (d < 0).sum(), len(d)))
PY
  done
done
