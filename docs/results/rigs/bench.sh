#!/bin/bash
# Rigs and streams figures of docs/RESULTS.md "Rigs and streams" (re-run on the merged tree). From the checkout:
#   bash docs/results/rigs/bench.sh   (maps/models of `imloc bench accuracy ... --work out/ba`; ~15 min on 2 cores)
set -e
MAP=${MAP:-out/ba/maps/7scenes-redkitchen-s25-micro-sensor.imloc}; MODELS=${MODELS:-out/ba/models}; O=docs/results/rigs
B="imloc bench runtime --map $MAP --models $MODELS --no-cold-start --no-poselib --quiet"; S="--every 10 --offset 3"
uptime
$B --mode track $S --compare-global --json $O/track-every10-paired.json > /dev/null
$B --mode track $S --wrong-motion-every 10 --gap-every 15 --gap-frames 3 --json $O/track-every10-forced.json > /dev/null
$B --mode rig --json $O/rig-s25.json > /dev/null
R="imloc bench runtime --models $MODELS --work out/rigs/work --no-poselib --no-cold-start --quiet --mode rig --synthetic"
$R --rig-cameras 3 --json $O/rig-room-3cam.json > /dev/null
$R --rig-cameras 3 --blank-camera 0 --json $O/rig-room-3cam-blank0.json > /dev/null
uptime
