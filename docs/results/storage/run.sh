#!/bin/bash
# usage: run.sh SET PRESET NAME:SETTINGS_JSON ...   (SET: synroom|templering|castle|mic|7s)
# Packs each variant from the default triangulated map's cached matches (out/ba2), then one paired ablation.
cd "$(dirname "$0")/../../.." && source .venv/bin/activate  # the repository root
D=../shared/data
set_=$1; pre=$2; shift 2
case $set_ in
  synroom) ds=out/synroom/synthetic.txt; fmt=list; split=-; base=synthetic-all;;
  templering) ds=$D/middlebury-templering/imloc.list; fmt=list; split=-; base=middlebury-templering-all;;
  castle) ds=$D/strecha-castle-p30/imloc.list; fmt=list; split=-; base=strecha-castle-p30-all;;
  mic) ds=$D/nerf-synthetic-mic/imloc.list; fmt=list; split=-; base=nerf-synthetic-mic-all;;
  7s) ds=$D/7scenes-redkitchen; fmt=7scenes; split=s25; base=7scenes-redkitchen-s25;;
esac
W=out/ba2/maps/$base-$pre-triangulate.imloc.depth-work
vars=(base='{"depth":"triangulate"}')
for v in "$@"; do
  n=${v%%:*}; c=${v#*:}
  out=out/ba2/maps/$base-$pre-$n.imloc
  [ -f $out ] || python docs/results/storage/pack_variant.py $ds $fmt $split $pre $out $W "$c" 2>&1 | tail -1
  vars+=("$n={\"map\":\"$out\"}")
done
sp=(); [ $split != - ] && sp=(--split $split)
imloc bench ablation $ds --format $fmt "${sp[@]}" --preset $pre --depth-base triangulate --seeds 3 --work out/ba2 \
  --variants "${vars[@]}" --json docs/results/storage/abl_${set_}_${pre}_${TAG:-run}.json 2>&1 | grep -v "^ " | tail -4
