#!/usr/bin/env bash
# Sets up a fresh machine and runs the whole test suite (what CI runs), the GPU suites once per
# adapter the machine has (scripts/conformance.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/setup_reference.sh
bash scripts/setup_openpi_client.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
cargo fmt --all -- --check
bash scripts/conformance.sh
