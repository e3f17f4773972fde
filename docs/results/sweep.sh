#!/bin/bash
# usage: [WORK=out/ba2] [JSON_DIR=docs/results] [TAG=name] sweep.sh SET PRESET NAME:JSON ...
# SET: synroom|templering|castle|mic|7s; JSON: probe_pack.py's (mapping options and/or "settings").
# Packs each variant from WORK's default triangulated map's cached matches, then one `imloc bench ablation`
# (3 seeds, paired against that map); the report goes to JSON_DIR/abl_SET_PRESET_TAG.json (TAG: the time).
cd "$(dirname "$0")/../.." && source .venv/bin/activate  # the repository root
source docs/results/sets.sh
set_=$1; pre=$2; shift 2
set_vars $set_ || exit 2
work=${WORK:-out/ba2}
W=$work/maps/$base-$pre-triangulate.imloc.depth-work
vars=(base='{"depth":"triangulate"}')
for v in "$@"; do
  n=${v%%:*}; c=${v#*:}
  out=$work/maps/$base-$pre-$n.imloc
  [ -f $out ] || python docs/results/probe_pack.py $ds $pre $out $W "$c" $fmt $split 2>&1 | tail -1
  vars+=("$n={\"map\":\"$out\"}")
done
sp=(); [ -n "$split" ] && sp=(--split $split)
imloc bench ablation $ds --format $fmt "${sp[@]}" --preset $pre --depth-base triangulate --seeds 3 --work $work \
  --variants "${vars[@]}" --json ${JSON_DIR:-docs/results}/abl_${set_}_${pre}_${TAG:-$(date +%H%M%S)}.json 2>&1 \
  | grep -v "^ " | tail -3
