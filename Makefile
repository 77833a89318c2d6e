# The project's task runner: the README's two set-up commands and CI call these targets.
#   make run   - the main job (until the mapping pipeline lands: `pvmap info` on a bundled
#                real TUM-format fixture)
#   make test  - everything CI checks: formatting, clippy with -D warnings, the tests, the docs
# One cargo profile (release) builds the tests and the benchmarks.

export CARGO_BUILD_JOBS ?= 2
export CARGO_TERM_COLOR ?= never
CARGO ?= cargo

.PHONY: run test fmt clippy unit doc bench compare

run:
	$(CARGO) run --release -- info tests/data/rgbd_dataset_freiburg2_desk_pair

test: fmt clippy unit doc

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets --release -- -D warnings

unit:
	$(CARGO) test --workspace --release

doc:
	RUSTDOCFLAGS="-D warnings" $(CARGO) doc --workspace --no-deps --release

bench:
	$(CARGO) bench --bench io
	$(CARGO) bench -p pvmap-sim --bench render

# Side-by-side with Python peers (creates bench/.venv from PyPI; not part of CI).
compare:
	bench/run.sh
