#!/bin/sh
# Makes models/pvnet-real-sun37.{bpk,toml}: maps the real sequences of ../shared/data/rgbd with
# the shipped ADE20K teacher (remapped to SUN RGB-D's 37 classes, at its released 513x513), then
# trains the Pixel-Voxel network on the ADE20K trunk from the fused maps (pvmap adapt). Run from
# the repository root: sh models/make_pvnet_real.sh (about 10 minutes on 2 cores).
set -e
PVMAP=${PVMAP:-target/release/pvmap}
DATA=${DATA:-../shared/data/rgbd}
RUNS=${RUNS:-pvmap_runs}
for seq in 7scenes_redkitchen_300 rgbd_dataset_freiburg1_rpy_300_549; do
    "$PVMAP" map "$DATA/$seq" --remap sunrgbd37 --input-size 513 --out "$RUNS/$seq"
done
"$PVMAP" adapt "$RUNS/7scenes_redkitchen_300" "$RUNS/rgbd_dataset_freiburg1_rpy_300_549" \
    --out models/pvnet-real-sun37.bpk --report "$RUNS/pvnet-real-sun37.report.json" \
    --checkpoint "$RUNS/pvnet-real-sun37.checkpoint" "$@"
