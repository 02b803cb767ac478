#!/usr/bin/env bash
# Sets up (idempotently) and runs every test of the workspace: unit tests next to the code and
# the cross-process tests under tests/ (with zenohd for the router-layout test: installed once,
# an 11-minute compile on two cores). Extra arguments go to `cargo test` (e.g. a test name).
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh --zenohd
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"
# Release mode: the learning tests train real policies and would take minutes in debug.
cargo test --release --workspace --locked --no-fail-fast "$@"
