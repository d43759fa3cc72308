#!/usr/bin/env bash
# The soak (RELIABILITY.md): the docker-compose fleet in real time for MINUTES (default 30)
# under a seeded schedule of faults — kills of followers, the leader, the recorder and the
# analysis, link cuts and bandwidth limits of followers, a formation change every minute —
# then every recording, event and memory reading accounted for.
#
#   scripts/soak.sh              # 30 minutes, seed 16
#   scripts/soak.sh 10           # 10 minutes
#   FLOTILLA_SOAK_SEED=7 scripts/soak.sh 30    # another schedule (the seed is printed)
#   FLOTILLA_SOAK_OUT=DIR scripts/soak.sh      # where the report goes (default target/soak/<minutes>min-seed<seed>)
#
# In the output folder: report.md and report.json (the figures and every rule broken),
# faults.csv, rss.csv, rss.svg (and rss.png), every container's log in logs/, repaired
# copies of the files a recorder kill cut in repaired/, the machine's load in load.log and
# the test's output in soak.log. Exit status: the test's (0: every rule held).
# The short version (2 minutes) is the same test, run by scripts/test.sh's `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."

minutes="${1:-30}"
if ! [[ $minutes =~ ^[0-9]+([.][0-9]+)?$ ]] || [[ $minutes =~ ^0+([.]0+)?$ ]]; then
    echo "soak.sh: MINUTES is a positive number, not '$minutes'" >&2
    exit 2
fi
seed="${FLOTILLA_SOAK_SEED:-16}"
out="${FLOTILLA_SOAK_OUT:-$PWD/target/soak/${minutes}min-seed${seed}}"

# The test builds the image from the release binaries (the ones the compose fleet carries)
# and drives the fleet with the release operator CLI; build them and the test first, so the
# fleet never runs beside a compiler: on two cores a real-time fleet next to a build misses
# its deadlines and the soak would measure the build. The test is built in release too, with
# the workspace's features, as scripts/test.sh builds it: one build of zenoh for both.
cargo build --release --workspace --bins --locked
cargo test --release --workspace --test fleet_soak --no-run --locked
while pgrep -x cargo >/dev/null || pgrep -x rustc >/dev/null; do
    echo "soak.sh: waiting for another build to finish (pgrep cargo/rustc)" >&2
    sleep 10
done

# What the test needs beyond Rust: the independent MCAP reader and Docker.
python3 -c "import mcap, mcap_protobuf" 2>/dev/null || {
    echo "soak.sh: the Python mcap packages are missing: scripts/test.sh installs them" >&2
    exit 1
}
docker info >/dev/null 2>&1 || { echo "soak.sh: the Docker engine is not reachable" >&2; exit 1; }

mkdir -p "$out"
# The machine's load every 10 s beside the report: a build or test started by someone else
# during the soak shows up there, and explains slow recoveries if there are any.
(
    echo "unix_s load1 load5 load15 rustc_processes"
    while sleep 10; do
        echo "$(date +%s) $(cut -d' ' -f1-3 /proc/loadavg) $(pgrep -c -x rustc || true)"
    done
) >"$out/load.log" &
load_logger=$!
trap 'kill "$load_logger" 2>/dev/null || true' EXIT
revision="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
git diff --quiet HEAD 2>/dev/null || revision="$revision + uncommitted changes"
echo "== soak: $minutes min, seed $seed, revision $revision, report in $out (started $(date -u +%FT%TZ))"
# A failed soak still gets its figure and the closing line; its status is the script's.
status=0
FLOTILLA_SOAK_MINUTES="$minutes" FLOTILLA_SOAK_SEED="$seed" FLOTILLA_SOAK_OUT="$out" \
    FLOTILLA_IMAGE_PROFILE=release \
    cargo test --release --workspace --test fleet_soak --locked -- --nocapture 2>&1 | tee "$out/soak.log" || status=$?
# The figure is SVG; a PNG beside it when librsvg's converter is installed (Debian:
# librsvg2-bin), for viewers that show no SVG.
if command -v rsvg-convert >/dev/null && [[ -f $out/rss.svg ]]; then
    rsvg-convert -w 1200 "$out/rss.svg" -o "$out/rss.png"
fi
echo "== soak $( ((status == 0)) && echo passed || echo FAILED) $(date -u +%FT%TZ): $out/report.md"
exit "$status"
