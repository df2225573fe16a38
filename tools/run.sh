#!/usr/bin/env bash
# The main job: check and run the main graph on simulated inputs, recording every stream to MCAP,
# then print per-node figures and describe the recording.
# Usage: tools/run.sh [GRAPH] [DURATION]. Needs only the Rust toolchain.
set -euo pipefail
cd "$(dirname "$0")/.."
graph="${1:-graphs/dexcap_correction.yaml}"
duration="${2:-12s}"
cargo build --release --workspace --bins
./target/release/dexflow check "$graph"
mkdir -p recordings
file="recordings/$(basename "$graph" .yaml)-$(date -u +%Y%m%d-%H%M%S).mcap"
./target/release/dexflow run "$graph" --for "$duration" --summary --record "$file"
./target/release/dexflow mcap info "$file"
