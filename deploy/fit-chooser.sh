#!/usr/bin/env bash
# Remakes the advice choosers configs/mall.toml plays (docs/results/notes.md, hypotheses 23, 40,
# 42, 43, 44, 46, 49 and 52): 450,000 episodes of the planner's decisions in shield's states
# (60,000 of seed 100,000 and 120,000 of seed 300,000, dumped side by side, then 135,000 each of
# seeds 500,000 and 700,000, side by side), the first four fifths of each fitted under the
# square's eight symmetries: all four dumps (360,000 episodes) as a classifier over "keep
# shield's movement" and the planner's nine candidates that reads the crowd as a set whose
# bystanders attend to one another (configs/shield-chooser.safetensors, hypotheses 46, 49 and
# 52), and the first two (144,000 episodes) as a regression of each candidate's gain by the
# flat network (configs/shield-gain-chooser.safetensors), which decides where the classifier
# keeps shield's. About 40 minutes of the dumps, 73 of the first fit (two threads) and 21 of
# the second (one thread) on this 2-core machine, each on the thread count its committed file
# was fitted with (libtorch's sums depend on it); the dumps are 9 GB and the fits, one after the
# other, peak at 20.3 and 7.5 GB of memory. Then choose the thresholds on validation episodes
# with the commands printed at the end (hypothesis 52 chose 0.7 and 0.98, the config's).
#   ./deploy/fit-chooser.sh [CLASSIFIER [REGRESSION]]
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"
OUT=${1:-configs/shield-chooser.safetensors}
GAINS=${2:-configs/shield-gain-chooser.safetensors}
DUMPS=runs/chooser-dump
MORE=runs/chooser-dump-more
cargo build --release --locked --bins
LEARNER="$CARGO_TARGET_DIR/release/learner"
# Two dumps side by side, one per core; if the second fails, the first is stopped rather than
# left running.
dump_pair() { # EPISODES SEED OUT EPISODES SEED OUT
    "$LEARNER" planner-dump --config configs/mall.toml --episodes "$1" --seed "$2" --out "$3" &
    first=$!
    trap 'kill "$first" 2>/dev/null || true' EXIT
    "$LEARNER" planner-dump --config configs/mall.toml --episodes "$4" --seed "$5" --out "$6"
    wait "$first"
    trap - EXIT
}
dump_pair 60000 100000 "$DUMPS/a" 120000 300000 "$DUMPS/b"
dump_pair 135000 500000 "$MORE/c" 135000 700000 "$MORE/d"
# The Python of the virtual environment setup.sh installed libtorch into.
PYTHON="$LIBTORCH/../../../../bin/python"
FIRST=("$DUMPS/a/planner.safetensors" "$DUMPS/b/planner.safetensors")
ALL=("${FIRST[@]}" "$MORE/c/planner.safetensors" "$MORE/d/planner.safetensors")
# Both are fitted before either replaces its file, so a failed second fit leaves the pair as it was.
"$PYTHON" learner/analysis/planner_distil.py "${ALL[@]}" --sets --attention --out "$OUT.new" --threads 2
"$PYTHON" learner/analysis/planner_regress.py "${FIRST[@]}" --out "$GAINS.new" --threads 1
mv "$OUT.new" "$OUT"
mv "$GAINS.new" "$GAINS"
echo "fit-chooser: wrote $OUT and $GAINS; choose their thresholds and score them with:" \
    "learner distil-eval --net $OUT --threshold 0.5,0.6,0.7,0.8 --episodes 10000, then" \
    "learner distil-eval --after $OUT@T --net $GAINS --threshold 0.9,0.95,0.98,0.99 --episodes 10000"
