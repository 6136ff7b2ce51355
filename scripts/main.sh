#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job: a LIBERO-Para evaluation of the
# privileged scripted expert on every 32nd paraphrase of the ten LIBERO-Goal tasks (extra
# `paravla eval` options are passed on), then its report. A ParaVLA
# checkpoint folder replaces the expert with `--policy DIR` (none can be downloaded here).
# Results go to out/, and a rerun resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo build --release --locked
mkdir -p out
./target/release/paravla info
./target/release/paravla eval --suite libero-para --policy scripted --shard 0/32 --out out/libero-para-scripted.jsonl "$@"
./target/release/paravla report out/libero-para-scripted.jsonl --format md
