#!/usr/bin/env bash
# Side-by-side comparisons of pvmap with Python peers on the same inputs, in one process tree.
# Creates bench/.venv with the pinned peers of bench/requirements.txt (PyPI), builds pvmap in
# release, and prints each figure with the ratio pvmap/peer. Not part of CI.
#
#   bench/run.sh [SEQUENCE]     (default: the bundled TUM desk pair)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
venv="$here/.venv"
# Open3D's wheel links libusb; Debian ships it as libusb-1.0-0.
if ! ldconfig -p | grep -q libusb-1.0.so.0; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0
  else
    echo "bench/run.sh: Open3D needs libusb (Debian: sudo apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q -r "$here/requirements.txt"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
(cd "$root" && cargo build --release -q --bin pvmap)
sequence="${1:-$root/tests/data/rgbd_dataset_freiburg2_desk_pair}"
"$venv/bin/python" "$here/compare_io.py" --pvmap "$root/target/release/pvmap" --sequence "$sequence"
echo
"$venv/bin/python" "$here/compare_map.py" --pvmap "$root/target/release/pvmap"
echo
"$venv/bin/python" "$here/compare_mesh.py" --pvmap "$root/target/release/pvmap"
graphs="$root/../shared/data/posegraphs"
if [ -d "$graphs" ]; then
  echo
  "$venv/bin/python" "$here/compare_posegraph.py" --pvmap "$root/target/release/pvmap" \
    "$graphs/smallGrid3D.g2o" "$graphs/parking-garage.g2o" "$graphs/sphere2500.g2o"
fi

# RGB-D odometry against Open3D on the same synthetic frames (300 a room, Kinect noise).
echo
seqs=()
for scene in living-room office; do
  dir="$here/.cache/seq_$scene"
  if [ ! -f "$dir/groundtruth.txt" ]; then
    "$root/target/release/pvmap" synth --scene "$scene" --frames 300 --gt-spacing-m 0 --out "$dir" >/dev/null
  fi
  seqs+=("$dir")
done
"$venv/bin/python" "$here/compare_odometry.py" --pvmap "$root/target/release/pvmap" "${seqs[@]}"

# The Pixel-Voxel network against PyTorch on the CPU: PixelNet-VGG16 at 512×512, VoxelNet at
# 16384 points, same weights (PyTorch state dicts imported by pvmap) and inputs.
echo
"$venv/bin/python" "$here/compare_pvnet.py" --pvmap "$root/target/release/pvmap"
