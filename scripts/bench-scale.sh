#!/usr/bin/env bash
# How the fleet's cost grows with its size (BENCHMARKS.md, issue 12): for each size, lockstep
# ticks/s and CPU per follower-tick without and with the recorder, then real time at 50 Hz
# (latency p50/p99, robots braked, recorder losses, CPU % and peak RSS per service):
#   scripts/bench-scale.sh [SIZES] [TICKS] [SECONDS]    # default 3,10,100,1000 400 60
# Writes docs/bench/scale.csv, docs/bench/scale.png, docs/bench/scale.svg and the section of
# BENCHMARKS.md between its bench-scale markers. Needs target/release (cargo build --release
# --workspace --bins). About 3 minutes per size at 1000 followers on 2 cores, most of it
# the real-time run and the fleet's start.
set -euo pipefail
cd "$(dirname "$0")/.."
sizes="${1:-3,10,100,1000}"
ticks="${2:-400}"
seconds="${3:-60}"
out=docs/bench
if [ ! -x target/release/flotilla ]; then
    echo "error: target/release/flotilla not found: cargo build --release --workspace --bins" >&2
    exit 1
fi
mkdir -p "$out"
target/release/flotilla bench-scale --sizes "$sizes" --ticks "$ticks" --seconds "$seconds" \
    --csv "$out/scale.csv" --plots "$out" --section BENCHMARKS.md \
    --command "scripts/bench-scale.sh $sizes $ticks $seconds"
