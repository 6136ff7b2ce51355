#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job: the trained ParaVLA-mini
# (checkpoints/paravla-mini, committed; its frozen all-MiniLM-L6-v2 text encoder is fetched by
# setup) on a LIBERO-Para shard (every 128th paraphrase: 32 episodes over the ten tasks) and
# canonical LIBERO-Goal (init states 0-1 of every task: 20 episodes), then its reports beside
# the committed results of the recipe's full evaluation of ParaVLA-mini and its control
# (docs/reproduction.md). Extra `paravla eval` options are passed on; POLICY=DIR evaluates
# another checkpoint, POLICY=scripted the privileged scripted expert. Results go to out/main/,
# and a rerun resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo build --release --locked
POLICY=${POLICY:-checkpoints/paravla-mini}
BIN=${CARGO_TARGET_DIR:-target}/release/paravla
OUT=out/main/$(basename "$POLICY")
mkdir -p "$OUT"
source scripts/again.sh   # again CMD: reruns CMD when a signal killed it (it resumes)
"$BIN" info
again "$BIN" eval --suite libero-goal --trials-per-task 2 --policy "$POLICY" --out "$OUT/canonical.jsonl" "$@"
again "$BIN" eval --suite libero-para --shard 0/128 --policy "$POLICY" --out "$OUT/libero-para.jsonl" "$@"
echo
echo "# This run: $POLICY"
echo
echo "## Canonical LIBERO-Goal (init states 0-1)"
"$BIN" report "$OUT/canonical.jsonl" --format md
echo
echo "## LIBERO-Para (shard 0/128)"
"$BIN" report "$OUT/libero-para.jsonl" --canonical "$OUT/canonical.jsonl" --format md
for f in checkpoints/paravla-mini/results.md checkpoints/paravla-mini-control/results.md checkpoints/comparison.md; do
  if [ -f "$f" ]; then
    echo
    echo "# Committed: $f (the recipe's full evaluation, docs/reproduction.md)"
    echo
    cat "$f"
  fi
done
