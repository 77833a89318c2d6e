# The project's task runner: the README's two set-up commands and CI call these targets.
#   make run   - the main job: `pvmap map` renders the built-in synthetic living room and maps
#                it (outputs in pvmap_out/)
#   make test  - everything CI checks on the default build: formatting, clippy with -D warnings,
#                the tests, the docs (cargo alone, no system libraries)
#   make test-opencv - the `opencv` feature (OpenCV's ORB); needs Debian libopencv-dev, clang,
#                libclang-dev (`make deps-opencv` installs them); CI runs it after `make test`
#   make test-rerun - the `rerun` feature (a live 3D view of a run in rerun): clippy and its test;
#                cargo alone (rerun 0.36 needs Rust 1.95); CI runs it before test-wgpu
#   make test-wgpu - the `wgpu` feature: burn's wgpu backend gives the CPU backend's outputs;
#                needs a Vulkan driver (`make deps-wgpu` installs Debian's mesa-vulkan-drivers,
#                whose software driver will do); CI runs it last, in the lighter `features`
#                profile (Cargo.toml: the GPU stack's features rebuild the graph anyway)
# One cargo profile (release) builds the tests and the benchmarks (test-wgpu: see above).

export CARGO_BUILD_JOBS ?= 2
export CARGO_TERM_COLOR ?= never
CARGO ?= cargo

.PHONY: run test fmt clippy unit doc bench compare test-opencv deps-opencv test-rerun test-wgpu deps-wgpu fuzz deny

run:
	$(CARGO) run --release -- map

test: fmt clippy unit doc

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets --release -- -D warnings

unit:
	$(CARGO) test --workspace --release

doc:
	RUSTDOCFLAGS="-D warnings" $(CARGO) doc --workspace --no-deps --release

deps-opencv:
	@dpkg -s libopencv-dev clang libclang-dev >/dev/null 2>&1 || \
		(apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q libopencv-dev clang libclang-dev)

test-opencv: deps-opencv
	$(CARGO) clippy -p pvmap-slam -p pvmap --all-targets --release --features pvmap/opencv -- -D warnings
	$(CARGO) test -p pvmap-slam --release --features opencv

# The `rerun` feature (src/viewer.rs): clippy over the umbrella crate with it, and its test
# (tests/viewer.rs, which reads a saved .rrd back with rerun's decoder) and its unit tests.
# Cargo alone.
test-rerun:
	$(CARGO) clippy -p pvmap --all-targets --release --features rerun -- -D warnings
	$(CARGO) test -p pvmap --release --features rerun --test viewer
	$(CARGO) test -p pvmap --release --features rerun --lib viewer::

deps-wgpu:
	@ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1 || \
		(apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q mesa-vulkan-drivers)

test-wgpu: deps-wgpu
	$(CARGO) test -p pvmap-pvnet --profile features --features wgpu --test wgpu -- --nocapture

bench:
	$(CARGO) bench --bench io
	$(CARGO) bench --bench track
	$(CARGO) bench --bench pvnet
	$(CARGO) bench -p pvmap-sim --bench render

# Side-by-side with Python peers (creates bench/.venv from PyPI; not part of CI).
compare:
	bench/run.sh

# Coverage-guided fuzzing of every file reader (nightly + cargo-fuzz; not part of CI, whose
# proptest properties cover the same readers briefly). SECONDS per target.
SECONDS_PER_TARGET ?= 60
fuzz:
	fuzz/run.sh $(SECONDS_PER_TARGET)

# Licences, bans, duplicate versions and sources (deny.toml), offline; installs cargo-deny.
deny:
	@command -v cargo-deny >/dev/null 2>&1 || $(CARGO) install cargo-deny --locked
	$(CARGO) fetch --locked
	$(CARGO) deny --offline check licenses bans sources
