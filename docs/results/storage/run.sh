#!/bin/bash
# usage: run.sh SET PRESET NAME:SETTINGS_JSON ...   (SET: synroom|templering|castle|mic|7s)
# Packs each variant from the default triangulated map's cached matches (out/ba2), then one paired ablation.
cd "$(dirname "$0")/../../.." && source .venv/bin/activate  # the repository root
source docs/results/sets.sh
set_=$1; pre=$2; shift 2
set_vars $set_ || exit 2
W=out/ba2/maps/$base-$pre-triangulate.imloc.depth-work
vars=(base='{"depth":"triangulate"}')
for v in "$@"; do
  n=${v%%:*}; c=${v#*:}
  out=out/ba2/maps/$base-$pre-$n.imloc
  [ -f $out ] || python docs/results/storage/pack_variant.py $ds $fmt ${split:--} $pre $out $W "$c" 2>&1 | tail -1
  vars+=("$n={\"map\":\"$out\"}")
done
sp=(); [ -n "$split" ] && sp=(--split $split)
imloc bench ablation $ds --format $fmt "${sp[@]}" --preset $pre --depth-base triangulate --seeds 3 --work out/ba2 \
  --variants "${vars[@]}" --json docs/results/storage/abl_${set_}_${pre}_${TAG:-run}.json 2>&1 | grep -v "^ " | tail -4
