#!/usr/bin/env bash
# The main job: check and run the main graph on simulated inputs, then print per-node figures.
# Usage: tools/run.sh [GRAPH] [DURATION]. Needs only the Rust toolchain.
set -euo pipefail
cd "$(dirname "$0")/.."
graph="${1:-graphs/pose_pipeline.yaml}"
duration="${2:-10s}"
cargo build --release --workspace --bins
./target/release/dexflow check "$graph"
./target/release/dexflow run "$graph" --for "$duration" --summary
