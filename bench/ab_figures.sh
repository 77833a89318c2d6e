#!/usr/bin/env bash
# A/B of pvmap's headline figures between two builds of `pvmap`, on the same machine in one
# run: each figure is measured ROUNDS times, alternating A and B, and every output line that
# carries a figure is kept in OUT/{a,b}-NAME-ROUND.txt (summarised at the end).
#
#   bench/ab_figures.sh BASELINE_PVMAP NEW_PVMAP [OUT] [ROUNDS]
#
# Figures: tracking (synthetic living room, 300 frames; the real 7-Scenes kitchen), the pose
# graph (sphere2500, parking-garage), fusion (bench map), the Pixel-Voxel network (bench pvnet)
# and the whole pipeline (pvmap map on the 7-Scenes kitchen with the ADE20K model, and on the
# built-in synthetic living room with the oracle, 900 frames, rendered once).
set -euo pipefail
a=${1:?baseline pvmap binary}
b=${2:?new pvmap binary}
out=${3:-ab_out}
rounds=${4:-2}
shared=${SHARED:-../shared/data}
mkdir -p "$out"
seq7=$shared/rgbd/7scenes_redkitchen_300
# The built-in living room, rendered once by the new binary, mapped by both.
if [ ! -f "$out/living/rgb.txt" ]; then
    "$b" synth --out "$out/living" --frames 900 >/dev/null
fi
run() { # NAME CMD...
    local name=$1; shift
    for r in $(seq 1 "$rounds"); do
        for side in a b; do
            local bin=$a; [ "$side" = b ] && bin=$b
            "$bin" "$@" >"$out/$side-$name-$r.txt" 2>&1 || echo "($side $name round $r failed)"
        done
    done
}
run track-synthetic bench track --scenes living-room --frames 300
run track-7scenes bench track --sequence "$seq7"
run posegraph-sphere2500 bench posegraph "$shared/posegraphs/sphere2500.g2o"
run posegraph-garage bench posegraph "$shared/posegraphs/parking-garage.g2o"
run fusion bench map
run pvnet bench pvnet
map() { # SIDE NAME ROUND ARGS...
    local side=$1 name=$2 r=$3; shift 3
    local bin=$a; [ "$side" = b ] && bin=$b
    rm -rf "$out/run-$side"
    "$bin" map "$@" --out "$out/run-$side" >/dev/null 2>&1 || echo "($side $name failed)"
    cp "$out/run-$side/report.json" "$out/$side-$name-$r.json" 2>/dev/null || true
}
for r in $(seq 1 "$rounds"); do
    for side in a b; do
        map "$side" map-7scenes "$r" "$seq7"
        map "$side" map-living "$r" "$out/living" --segmenter oracle
    done
done
# Summary: one line per figure and side, every round.
summary() { # NAME PATTERN
    for side in a b; do
        printf '%s %-22s' "$side" "$1"
        for r in $(seq 1 "$rounds"); do
            printf ' | %s' "$(grep -ohE "$2" "$out/$side-$1-$r.txt" 2>/dev/null | tr '\n' ' ')"
        done
        echo
    done
}
summary track-synthetic 'ATE_m [0-9.]+|track_ms median [0-9.]+'
summary track-7scenes 'ATE_m [0-9.]+|track_ms median [0-9.]+'
summary posegraph-sphere2500 'iterations [0-9]+|solve_s [0-9.]+'
summary posegraph-garage 'iterations [0-9]+|solve_s [0-9.]+'
summary fusion 'integrate_ms_median [0-9.]+|mIoU_3d_observed [0-9.]+'
summary pvnet '(Pixel|Voxel|Fused)_ms [0-9.]+'
for side in a b; do
    for name in map-7scenes map-living; do
        for r in $(seq 1 "$rounds"); do
            python3 -c "import json,sys; r=json.load(open(sys.argv[1])); s=r['summary']; print(sys.argv[2], sys.argv[3], 'frames/s %.1f' % s['frames_per_s'], 'ATE_m', s['ate_rmse_m'], 'voxels', r['map']['voxels'])" \
                "$out/$side-$name-$r.json" "$side" "$name" 2>/dev/null || true
        done
    done
done
echo "outputs in $out"
