#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job: a LIBERO-Para evaluation of the
# privileged scripted expert on the paraphrases of "put the bowl on the plate" (every 8th of
# them; extra `paravla eval` options are passed on) followed by its report. Trained checkpoints
# replace the expert when the ParaVLA issue lands. Results go to out/, and a rerun resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo build --release --locked
mkdir -p out
./target/release/paravla info
./target/release/paravla eval --suite libero-para --policy scripted --task 8 --shard 0/8 --out out/libero-para-scripted-task8.jsonl "$@"
./target/release/paravla report out/libero-para-scripted-task8.jsonl --format md
