#!/usr/bin/env bash
# The main job on a fresh machine: set up, build, train the paper's experiment
# (configs/mall.toml: 3 bodyguards, 10 bystanders, 12 stores, 10,000 episodes of 25 steps)
# with a learner and two local actors over Zenoh, then evaluate the trained team against every
# scripted baseline and draw it.
#   ./deploy/quickstart.sh [RUN_DIR]        (default runs/quickstart-<date>-<time>)
# Watch it live from another terminal:
#   source ~/.cache/bodyguard/env && $CARGO_TARGET_DIR/release/learner watch --run mall
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"

RUN_DIR=${1:-runs/quickstart-$(date +%Y%m%d-%H%M%S)}
CONFIG=configs/mall.toml
PORT=${BODYGUARD_PORT:-7447}
echo "quickstart: building (the first build takes several minutes)"
cargo build --release --locked --bins
BIN=$CARGO_TARGET_DIR/release

echo "quickstart: training $CONFIG into $RUN_DIR with 2 local actors on tcp/127.0.0.1:$PORT"
"$BIN/learner" train --config "$CONFIG" --local-actors 2 --run-dir "$RUN_DIR" --listen "tcp/127.0.0.1:$PORT"

echo "quickstart: evaluating against the scripted baselines (1,000 episodes each)"
"$BIN/learner" report --run-dir "$RUN_DIR" --episodes 1000 --seed 1
echo "quickstart: results in $RUN_DIR/ (policy.bin, checkpoint, metrics.jsonl, curves.png, eval.md, eval.json, episode.gif)"
