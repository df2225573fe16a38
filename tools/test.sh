#!/usr/bin/env bash
# The test suite: installs what the independent checks need, builds the binaries the process-level
# tests start, and runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
cargo build --workspace --bins
cargo test --workspace "$@"
