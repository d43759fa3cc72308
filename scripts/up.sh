#!/usr/bin/env bash
# Builds every binary (release) and brings a local fleet up on loopback:
#   scripts/up.sh --preset paper-fit            # the paper's fleet, lockstep, 240 s
#   scripts/up.sh --preset paper-fit --mode real-time
# Every argument goes to `flotilla up` (see `target/release/flotilla up --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace --bins --locked
exec target/release/flotilla up "$@"
