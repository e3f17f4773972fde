#!/bin/bash
# usage: sweep.sh SET PRESET NAME:JSON ...   (SET: templering|castle|mic|7s)
cd "$(dirname "$0")/../../.." && source .venv/bin/activate  # the repository root
source docs/results/sets.sh
set_=$1; pre=$2; shift 2
set_vars $set_ || exit 2
W=out/ba/maps/$base-$pre-triangulate.imloc.depth-work
vars=(base='{"depth":"triangulate"}')
for v in "$@"; do
  n=${v%%:*}; c=${v#*:}
  out=out/ba/maps/$base-$pre-$n.imloc
  [ -f $out ] || python docs/results/triangulation/probe_pack.py $ds $pre $out $W "$c" $fmt $split 2>&1 | tail -1
  vars+=("$n={\"map\":\"$out\"}")
done
sp=(); [ -n "$split" ] && sp=(--split $split)
imloc bench ablation $ds --format $fmt "${sp[@]}" --preset $pre --depth-base triangulate --seeds 3 --work out/ba \
  --variants "${vars[@]}" --json docs/results/triangulation/abl_${set_}_${pre}_$(date +%H%M%S).json 2>&1 | grep -v "^ " | tail -3
