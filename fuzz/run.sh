#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 60) from a seed corpus built from
# tests/data and pvmap's own outputs, then prints a table: executions, corpus size, crashes.
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`); see README.md.
#   fuzz/run.sh 120            # every target, 2 minutes each
#   fuzz/run.sh 60 ply g2o     # some targets
set -euo pipefail
cd "$(dirname "$0")"
secs=${1:-60}
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(tum_list tum_trajectory g2o ply camera_toml pipeline_config map_file weights
        onnx_model model_card recording)
fi
data=../tests/data
seed() {
    local target=$1
    shift
    mkdir -p "corpus/$target"
    for f in "$@"; do
        if [ -f "$f" ]; then cp "$f" "corpus/$target/"; fi
    done
}
seed tum_list "$data"/rgbd_dataset_freiburg2_desk_pair/rgb.txt \
    "$data"/rgbd_dataset_freiburg2_desk_pair/depth.txt
printf '1.0 rgb/1.png 1.01 depth/1.png\n2.0 rgb/2.png 2.01 depth/2.png\n' \
    > corpus/tum_list/associations.txt
seed tum_trajectory "$data"/tum_fr1_xyz_estimate_orbslam_mono.txt \
    "$data"/redwood_5/trajectory.log "$data"/redwood_5/odometry.log
seed g2o "$data"/tinyGrid3D.g2o
mkdir -p corpus/ply
printf 'ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty ushort label\nend_header\n0 0 0 255 0 0 3\n1 2 3 0 255 0 7\n' \
    > corpus/ply/ascii.ply
{
    printf 'ply\nformat binary_little_endian 1.0\ncomment pvmap\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty float confidence\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n'
    printf '\x00\x00\x80\x3f\x00\x00\x00\x40\x00\x00\x40\x40\x00\x00\x00\x3f'
    printf '\x00\x00\x80\xbf\x00\x00\x00\xc0\x00\x00\x40\xc0\x00\x00\x80\x3e'
} > corpus/ply/binary.ply
seed camera_toml "$data"/icl_nuim_livingroom_2/camera.toml
mkdir -p corpus/pipeline_config
if [ -x ../target/release/pvmap ]; then
    ../target/release/pvmap map --print-config > corpus/pipeline_config/default.toml
fi
printf '[mapping]\nvoxel_size_m = 0.03\ntop_k = 0\n' > corpus/pipeline_config/small.toml
mkdir -p corpus/map_file corpus/weights
printf '\x00' > corpus/map_file/reference
printf '\x00\x10\x00\x00\x00\x01\x40\x00' > corpus/map_file/edit
printf '\x01PVMAPVOX\x02\x00\x00\x00' > corpus/map_file/raw
printf '\x00' > corpus/weights/reference
# Two 16x12 frames as a bag and an MCAP (bench/write_recordings.py needs bench/.venv), each
# behind the target's one option byte.
if [ -x ../target/release/pvmap ] && [ -x ../bench/.venv/bin/python ]; then
    tiny=$(mktemp -d)
    ../target/release/pvmap synth --frames 2 --size 16x12 --noise none --gt-spacing-m 0 \
        --out "$tiny/synth" > /dev/null
    ../bench/.venv/bin/python ../bench/write_recordings.py "$tiny/synth" "$tiny/rec" > /dev/null
    mkdir -p corpus/recording
    { printf '\x00'; cat "$tiny/rec/synth.bag"; } > corpus/recording/bag
    { printf '\x01'; cat "$tiny/rec/synth.mcap"; } > corpus/recording/mcap
    rm -rf "$tiny"
fi
printf '\x00\x00\x01\x00\x00\xff' > corpus/weights/edit
{ printf '\x01'; cat ../models/pvnet-small-synthetic.toml; } > corpus/weights/card
# ONNX (crates/onnx/fuzz): edits of the three test models, with and without a forward, and
# one raw; cards naming the test models and the shipped card.
mkdir -p corpus/onnx_model corpus/model_card
for m in 0 1 2; do
    printf "\\x0$m" > "corpus/onnx_model/edit$m"
    printf "\\x0$((m + 4))" > "corpus/onnx_model/run$m"
done
{ printf '\x07'; cat "$data"/onnx/tiny_upsample.onnx; } > corpus/onnx_model/raw_upsample
printf '[model]\nname = "tiny"\nfile = "m.onnx"\n[input]\nsize = [37, 45]\nmean = [0.5, 0.5, 0.5]\nstd = 0.25\n[output]\nlabels = "seven.tsv"\n' \
    > corpus/model_card/seven.toml
printf '[model]\nfile = "nhwc.onnx"\narithmetic = "int8"\n[input]\nsize = [16, 24]\nlayout = "nhwc"\nmultiple_of = 8\nresize = "stretch"\ncolor_order = "bgr"\nfilter = "bicubic"\nscale = 0.0078\noffset = -1.0\n[output]\nkind = "probabilities"\nresize = "bilinear"\nlabels = "seven.tsv"\n' \
    > corpus/model_card/nhwc.toml
cp ../models/ade20k/card.toml corpus/model_card/ade20k.toml

mkdir -p logs
printf '| target | seconds | executions | execs/s | corpus | crashes |\n|---|---:|---:|---:|---:|---:|\n' > logs/summary.md
for t in "${targets[@]}"; do
    mkdir -p "artifacts/$t"
    # -fork would survive crashes; a plain run stops at the first one, which we keep.
    # The ONNX targets are a package of their own beside pvmap-onnx (its small dependency
    # tree is all they instrument).
    case $t in
        onnx_model | model_card) crate=../crates/onnx ;;
        *) crate=.. ;;
    esac
    (cd "$crate" && cargo +nightly fuzz run -O "$t" "$OLDPWD/corpus/$t" -- \
        -artifact_prefix="$OLDPWD/artifacts/$t/" -max_total_time="$secs" \
        -rss_limit_mb=4096 -max_len=65536 -timeout=20) > "logs/$t.log" 2>&1 || true
    # A run that stops on a crash prints no "Done" line: the last status line's count.
    runs=$(grep -oE '^Done [0-9]+ runs' "logs/$t.log" | awk '{print $2}' | tail -1 || true)
    if [ -z "$runs" ]; then
        runs=$(grep -oE '^#[0-9]+' "logs/$t.log" | tail -1 | tr -d '#' || true)
    fi
    crashes=$(find "artifacts/$t" -type f | wc -l)
    corpus=$(find "corpus/$t" -type f | wc -l)
    rate=$(awk -v r="${runs:-0}" -v s="$secs" 'BEGIN { printf "%.0f", r / s }')
    printf '| %s | %s | %s | %s | %s | %s |\n' "$t" "$secs" "${runs:-0}" "$rate" "$corpus" "$crashes" \
        | tee -a logs/summary.md
done
echo "logs in fuzz/logs/, crashing inputs in fuzz/artifacts/"
