#!/usr/bin/env bash
# The whole test suite with the GPU suites run once per adapter this machine has (lavapipe under
# Vulkan and GL on a CPU machine; the GPU too where there is one): every kernel against its CPU
# twin on odd shapes with poisoned outputs, and T5, BERT, DINOv2, the flow-matching expert and the GPU
# preprocessing against their references (Hugging Face fixtures, the f64 expert, the CPU
# filters). Each of those test bodies runs once per adapter and a failure names the adapter; with
# `-- --show-output` the per-adapter parity figures are printed. Pick adapters with
# PARAVLA_TEST_ADAPTERS (default all; or comma-separated fragments of "name (backend)", e.g.
# "nvidia", "llvmpipe (gl)"). scripts/test.sh (CI) runs this.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
[ -d "$PARAVLA_LIBERO_ASSETS" ] || bash scripts/setup_libero_assets.sh "$PARAVLA_LIBERO_ASSETS"
export PARAVLA_TEST_ADAPTERS=${PARAVLA_TEST_ADAPTERS:-all}
exec cargo test --workspace --all-targets --locked "$@"
