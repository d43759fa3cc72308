#!/usr/bin/env bash
# The compose fleet's real-time latency beside the same fleet as processes on loopback,
# measured in one run (BENCHMARKS.md, issue 6):
#   scripts/bench-compose.sh [SECONDS]      # default 30 s of real time each
# Needs target/release (cargo build --release --workspace --bins) and the Docker engine.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-30}"
project="flotilla-bench-$$"
image="flotilla-bench:$$"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
records=$(mktemp -d)
operator_pki=$(mktemp -d)
compose() {
    if docker compose version >/dev/null 2>&1; then docker compose "$@"; else docker-compose "$@"; fi
}
cleanup() {
    FLOTILLA_IMAGE="$image" FLOTILLA_PORT="$port" FLOTILLA_RECORD_DIR="$records" FLOTILLA_FLEET=bench \
        FLOTILLA_OPERATOR_PKI="$operator_pki" \
        compose -p "$project" -f deploy/docker-compose.yml down --volumes --timeout 30 >/dev/null 2>&1 || true
    docker image rm --force "$image" >/dev/null 2>&1 || true
    rm -rf "$records" "$operator_pki"
}
trap cleanup EXIT

echo "== reference: the same fleet as processes on loopback (flotilla bench, real time ${seconds} s)"
target/release/flotilla bench --pings 1000 --ticks 500 --real-time-seconds "$seconds" 2>/dev/null | grep -iE "real|latency|delay|round trip"

echo "== the compose fleet (7 containers, recorder and live analysis included, mutual TLS), ${seconds} s"
scripts/build-images.sh --no-build --tag "$image"
FLOTILLA_IMAGE="$image" FLOTILLA_PORT="$port" FLOTILLA_RECORD_DIR="$records" FLOTILLA_FLEET=bench \
    FLOTILLA_OPERATOR_PKI="$operator_pki" \
    compose -p "$project" -f deploy/docker-compose.yml up -d >/dev/null 2>&1
sleep "$seconds"
target/release/flotilla status --json --pki "$operator_pki" --fleet bench --zenoh-mode client -e "quic/127.0.0.1:$port" \
    | python3 -c 'import json,sys; s=json.load(sys.stdin); print("ticks", s["tick"], "alive", " ".join(s["alive"]), "stopped", s["stopped"]); print("state -> command received: p50 %.2f ms, p99 %.2f ms" % (s["latency_p50_us"]/1e3, s["latency_p99_us"]/1e3)); print("state -> command applied:  p50 %.2f ms, p99 %.2f ms" % (s["delay_p50_us"]/1e3, s["delay_p99_us"]/1e3))'
