#!/bin/bash
# Alternating processes, one onnxruntime version each (RESULTS "Matcher speed regression (issue 21)"):
#   versweep.sh MODELS_DIR MODEL THREADS CALLS METRIC ROUNDS OUT VERSION...
# VERSION "installed" is the venv's own; any other is a tree made by
#   python -m pip install --no-deps --target $ORT_TREES/ort-VERSION onnxruntime==VERSION
set -e
D=$1; M=$2; T=$3; N=$4; MET=$5; R=$6; OUT=$7; shift 7
HERE=$(dirname "$0")
: > "$OUT"
for r in $(seq "$R"); do
  for v in "$@"; do
    if [ "$v" = installed ]; then PP=; else PP=${ORT_TREES:?set ORT_TREES}/ort-$v; fi
    PYTHONPATH=$PP python "$HERE/ver.py" "$D" "$M" "$T" "$N" "$MET" >> "$OUT"
  done
done
