#!/usr/bin/env bash
# The main job on a fresh machine: set up, build, then evaluate the scripted bodyguard baselines
# on the paper's mall and render one episode. Results land in runs/<name>/.
#   ./deploy/quickstart.sh [RUN_NAME]
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# shellcheck source=/dev/null
source "${BODYGUARD_CACHE:-$HOME/.cache/bodyguard}/env"

RUN=${1:-quickstart}
OUT=runs/$RUN
CONFIG=configs/mall.toml
mkdir -p "$OUT"
echo "quickstart: building (the first build takes several minutes)"
cargo build --release --locked --bin actor
ACTOR=$CARGO_TARGET_DIR/release/actor

for policy in none random circle threat-vector; do
  "$ACTOR" eval --config "$CONFIG" --policy "$policy" --episodes 1000 --seed 1 | tee "$OUT/eval-$policy.txt"
done
"$ACTOR" trace --config "$CONFIG" --policy threat-vector --seed 1 --out "$OUT/episode.jsonl"
"$ACTOR" render --trace "$OUT/episode.jsonl" --out "$OUT/episode.gif"
"$ACTOR" render --trace "$OUT/episode.jsonl" --out "$OUT/episode.png"
echo "quickstart: results in $OUT/ (eval-*.txt, episode.gif, episode.png)"
