#!/usr/bin/env bash
# Remakes the advice choosers configs/mall.toml plays (docs/results/notes.md, hypotheses 23, 40,
# 42, 43, 44, 46 and 49): 180,000 episodes of the planner's decisions in shield's states (60,000 of
# seed 100,000 and 120,000 of seed 300,000, dumped side by side), the first four fifths of each
# (144,000) fitted under the square's eight symmetries twice: as a classifier over "keep
# shield's movement" and the planner's nine candidates that reads the crowd as a set whose
# bystanders attend to one another (configs/shield-chooser.safetensors, hypotheses 46 and 49),
# and as a regression of each candidate's gain by the flat network
# (configs/shield-gain-chooser.safetensors), which decides where the classifier keeps shield's.
# About 15 minutes of the dumps, 49 of the first fit and 21 of the second on this 2-core
# machine, each on the one thread its committed file was fitted with (libtorch's sums depend on
# the thread count); the dumps are 3.6 GB and the fits, one after the other, peak at 8.6 and
# 7.5 GB of memory. Then choose the thresholds on validation episodes with the commands printed
# at the end (hypothesis 49 chose 0.6 and 0.98, the config's).
#   ./deploy/fit-chooser.sh [CLASSIFIER [REGRESSION]]
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"
OUT=${1:-configs/shield-chooser.safetensors}
GAINS=${2:-configs/shield-gain-chooser.safetensors}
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
DUMPED=("$DUMPS/a/planner.safetensors" "$DUMPS/b/planner.safetensors")
# Both are fitted before either replaces its file, so a failed second fit leaves the pair as it was.
"$PYTHON" learner/analysis/planner_distil.py "${DUMPED[@]}" --sets --attention --out "$OUT.new" --threads 1
"$PYTHON" learner/analysis/planner_regress.py "${DUMPED[@]}" --out "$GAINS.new" --threads 1
mv "$OUT.new" "$OUT"
mv "$GAINS.new" "$GAINS"
echo "fit-chooser: wrote $OUT and $GAINS; choose their thresholds and score them with:" \
    "learner distil-eval --net $OUT --threshold 0.5,0.6,0.7,0.8 --episodes 10000, then" \
    "learner distil-eval --after $OUT@T --net $GAINS --threshold 0.9,0.95,0.98,0.99 --episodes 10000"
