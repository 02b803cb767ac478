#!/usr/bin/env bash
# Remakes configs/shield-chooser.safetensors, the advice chooser configs/mall.toml plays
# (docs/results/notes.md, hypotheses 23, 40 and 42): 180,000 episodes of the planner's decisions
# in shield's states (60,000 of seed 100,000 and 120,000 of seed 300,000, dumped side by side),
# the first four fifths of each (144,000) fitted as one classifier over "keep shield's movement"
# and the planner's nine candidates, under the square's eight symmetries. About 15 minutes of
# the dumps and 8 of the fit on this 2-core machine; the dumps are 3.6 GB and the fit needs
# 15 GB of memory. Then choose its threshold on validation episodes with the command printed
# at the end (hypothesis 42's chose 0.7, the config's).
#   ./deploy/fit-chooser.sh [OUT]      (default configs/shield-chooser.safetensors)
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"
OUT=${1:-configs/shield-chooser.safetensors}
DUMPS=runs/chooser-dump
cargo build --release --locked --bins
LEARNER="$CARGO_TARGET_DIR/release/learner"
"$LEARNER" planner-dump --config configs/mall.toml --episodes 60000 --seed 100000 --out "$DUMPS/a" &
first=$!
# If the second dump fails, the first is stopped rather than left running.
trap 'kill "$first" 2>/dev/null || true' EXIT
"$LEARNER" planner-dump --config configs/mall.toml --episodes 120000 --seed 300000 --out "$DUMPS/b"
wait "$first"
# The Python of the virtual environment setup.sh installed libtorch into.
PYTHON="$LIBTORCH/../../../../bin/python"
"$PYTHON" learner/analysis/planner_distil.py "$DUMPS/a/planner.safetensors" "$DUMPS/b/planner.safetensors" \
    --out "$OUT" --threads 2
echo "fit-chooser: wrote $OUT; choose its threshold and score it with:" \
    "learner distil-eval --net $OUT --threshold 0.6,0.7,0.8 --episodes 10000"
