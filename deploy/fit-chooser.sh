#!/usr/bin/env bash
# Remakes configs/shield-chooser.safetensors, the advice chooser configs/mall.toml plays
# (docs/results/notes.md, hypotheses 23 and 40): 60,000 episodes of the planner's decisions in
# shield's states (seed 100,000), the first 48,000 of them fitted as one classifier over
# "keep shield's movement" and the planner's nine candidates, under the square's eight
# symmetries. About 10 minutes of the dump and 10 of the fit on this 2-core machine; the dump
# is 1.2 GB. A refit from the same dump scores the same to within 0.006 of return.
#   ./deploy/fit-chooser.sh [OUT]      (default configs/shield-chooser.safetensors)
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"
OUT=${1:-configs/shield-chooser.safetensors}
DUMP=runs/chooser-dump
cargo build --release --locked --bins
"$CARGO_TARGET_DIR/release/learner" planner-dump --config configs/mall.toml --episodes 60000 --seed 100000 --out "$DUMP"
# The Python of the virtual environment setup.sh installed libtorch into.
PYTHON="$LIBTORCH/../../../../bin/python"
"$PYTHON" learner/analysis/planner_distil.py "$DUMP/planner.safetensors" --out "$OUT" --threads 2
echo "fit-chooser: wrote $OUT; score it with: learner distil-eval --net $OUT --episodes 10000"
