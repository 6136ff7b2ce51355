#!/usr/bin/env bash
# Sets up a fresh machine and runs the whole test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo fmt --all -- --check
cargo test --workspace --all-targets --locked
# the conformance suite on every adapter the machine has (lavapipe under Vulkan and GL here)
bash scripts/conformance.sh
