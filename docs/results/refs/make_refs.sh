#!/bin/bash
# Reference maps for byte-identity across a refactor: pack six maps (synthetic room, 7-Scenes s25, castle; sensor,
# triangulated and fused depth, a preset and a budget) and list their sha256. Usage: make_refs.sh VENV OUTDIR
# (run from the checkout; IMLOC_DATA and IMLOC_MODELS override ../shared/data and out/ba/models).
set -e
PY=$1/bin/python; IM=$1/bin/imloc; O=$2; mkdir -p $O
D=${IMLOC_DATA:-../shared/data}; M=${IMLOC_MODELS:-out/ba/models}
[ -f $O/syn/scene/synthetic.txt ] || $PY -c "import importlib
try: m = importlib.import_module('imloc.tools.synthetic').make_synthetic_scene
except ImportError: m = importlib.import_module('imloc.maps.synthetic').make_synthetic_scene  # before the layers moved
 m('$O/syn/scene', num_frames=80, size=(320,240), conf={'frames_per_loop':160}, progress=False)"
SYN=$O/syn/scene/synthetic.txt
$IM pack $SYN --format list --preset micro --depth triangulate --models $M --out $O/syn_micro_tri.imloc --quiet
$IM pack $SYN --format list --preset full --depth sensor --models $M --out $O/syn_full_sensor.imloc --quiet
$IM pack $D/7scenes-redkitchen --format 7scenes --split s25 --preset micro --depth sensor --models $M --out $O/s25_micro_sensor.imloc --quiet
$IM pack $D/strecha-castle-p30/imloc.list --format list --preset micro --depth triangulate --models $M --out $O/castle_micro_tri.imloc --quiet
$IM pack $D/7scenes-redkitchen --format 7scenes --split s25 --preset micro --depth triangulate --models $M --out $O/s25_micro_tri.imloc --quiet
$IM pack $D/7scenes-redkitchen --format 7scenes --split s25 --budget 200KB --depth fused --models $M --out $O/s25_200k_fused.imloc --quiet
cd $O && sha256sum *.imloc > SHA256SUMS && cat SHA256SUMS
