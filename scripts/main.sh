#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job: an evaluation on LIBERO-Para
# (every 64th episode: 64 spread over all axes and tasks; extra `paravla eval` options are
# passed on)
# followed by its report. The policy is the built-in `noop` until trained checkpoints and the
# scripted expert land (see the issues). Results go to out/, and a rerun resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo build --release --locked
mkdir -p out
./target/release/paravla info
./target/release/paravla eval --suite libero-para --policy noop --shard 0/64 --out out/libero-para-noop.jsonl "$@"
./target/release/paravla report out/libero-para-noop.jsonl --format md
