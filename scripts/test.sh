#!/usr/bin/env bash
# Every check and test of Flotilla, on a fresh machine: installs what the tests need
# (system packages through apt when they are missing), then formatting, lints, the build
# of every binary (end-to-end tests run them as separate processes) and every test.
set -euo pipefail
cd "$(dirname "$0")/.."

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# Compilers' and tests' temporary files go beside the build, on the checkout's filesystem:
# a small /tmp (a tmpfs, say) has been seen to fill up while C dependencies compiled.
export TMPDIR="$PWD/target/tmp"
mkdir -p "$TMPDIR"
# A full build of both profiles and the tests' recordings need several GiB; say so up
# front rather than deep inside a compiler's error.
free_kib=$(df -Pk . | awk 'NR == 2 { print $4 }')
echo "== disk: $((free_kib / 1024 / 1024)) GiB free for target/ ($(df -Ph . | awk 'NR == 2 { print $1 }'))"
if [ "$free_kib" -lt $((8 * 1024 * 1024)) ]; then
  echo "warning: less than 8 GiB free on the checkout's filesystem: the build may run out of space" >&2
fi

# Figures are drawn with DejaVu Sans (Debian: fonts-dejavu-core).
if [ -z "${FLOTILLA_FONT:-}" ] && [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ]; then
  echo "== installing fonts-dejavu-core"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends fonts-dejavu-core
fi

# The end-to-end tests drive the fleet from a stock Zenoh client: the Python package of
# the same version as the zenoh crate.
# The recordings are checked with an independent MCAP reader: the Python mcap packages.
# The live view is checked by a Foxglove WebSocket client: the Python websockets package.
want_python() { python3 -c "import importlib.metadata as m, sys; sys.exit(m.version('$1') != '$2')" 2>/dev/null; }
missing=()
for pkg in eclipse-zenoh==1.10.2 mcap==1.6.0 mcap-protobuf-support==0.6.0 websockets==15.0.1; do
  want_python "${pkg%%==*}" "${pkg##*==}" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "== installing ${missing[*]} (pip)"
  python3 -m pip install --quiet --disable-pip-version-check "${missing[@]}"
fi

# The compose end-to-end test builds the fleet's image (strip, from binutils) and runs it
# with Docker Engine and Compose (`docker compose` or `docker-compose`).
if ! command -v strip >/dev/null; then
  echo "== installing binutils"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends binutils
fi
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null; then
  echo "== installing docker-compose"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker-compose
fi
if ! docker info >/dev/null 2>&1; then
  echo "error: the Docker engine is not reachable (docker info failed): the compose tests need it running" >&2
  exit 1
fi

echo "== cargo fmt --check (${SECONDS} s into the run)"
cargo fmt --all --check

echo "== cargo clippy (${SECONDS} s into the run)"
cargo clippy --workspace --all-targets --locked -- -D warnings

# One profile for the binaries and the tests: release. The end-to-end tests run the
# binaries the fleet's image carries (with debug binaries the three-host real-time test's
# far follower never formed: 2026-12-20), and building zenoh once more in debug would cost
# about 7 minutes on 2 cores.
echo "== cargo build --release (the binaries the image carries and the end-to-end tests run) (${SECONDS} s into the run)"
cargo build --release --workspace --bins --locked
export FLOTILLA_IMAGE_PROFILE=release

# Property tests draw their cases from a fixed seed here, so a run is repeatable; unset
# it (or choose another) to explore new cases. Failures found are kept in each crate's
# proptest-regressions/ and re-run first.
export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-2010}"

status=0
echo "== cargo test --release (${SECONDS} s into the run)"
cargo test --release --workspace --locked --no-fail-fast || status=$?

# Release builds wrap on integer overflow and skip debug assertions. The crates that read
# untrusted input without a network (messages, recordings, scenarios, certificates) and
# the core's arithmetic are tested again with both checks on; they do not depend on zenoh,
# so this debug build is small.
echo "== cargo test, debug (overflow checks) of the crates without a network (${SECONDS} s into the run)"
cargo test --locked --no-fail-fast -p flotilla-core -p flotilla-proto -p flotilla-record \
  -p flotilla-scenario -p flotilla-pki || status=$?

echo "== done in ${SECONDS} s (status ${status})"
exit "$status"
