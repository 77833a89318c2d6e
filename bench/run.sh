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
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q -r "$here/requirements.txt"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
(cd "$root" && cargo build --release -q --bin pvmap)
sequence="${1:-$root/tests/data/rgbd_dataset_freiburg2_desk_pair}"
"$venv/bin/python" "$here/compare_io.py" --pvmap "$root/target/release/pvmap" --sequence "$sequence"
