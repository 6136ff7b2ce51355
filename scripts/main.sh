#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job: an evaluation on LIBERO-Para
# (64 episodes by default; pass other `paravla eval` options, e.g. `--limit 4092` for all)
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
./target/release/paravla eval --suite libero-para --policy noop --limit 64 --out out/libero-para-noop.jsonl "$@"
./target/release/paravla report out/libero-para-noop.jsonl --format md
