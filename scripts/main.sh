#!/usr/bin/env bash
# Sets up a fresh machine, builds paravla and runs its main job on this machine's adapter.
# Until the evaluator lands (issue: LIBERO-Para evaluation harness) the main job is the
# simulator's throughput and the kernel benchmark at the transformer shapes the policies use.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo build --release --locked
./target/release/paravla info
./target/release/paravla sim bench --envs 1,2,8 --steps 100
./target/release/paravla bench kernels "$@"
