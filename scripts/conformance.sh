#!/usr/bin/env bash
# The conformance suite on every adapter this machine has (lavapipe under Vulkan and GL on a CPU
# machine; the GPU too where there is one): every kernel against its CPU twin on odd shapes with
# poisoned outputs, and T5, DINOv2, the flow-matching expert and the GPU preprocessing against
# their references (Hugging Face fixtures, the f64 expert, the CPU filters). Each test body runs
# once per adapter and a failure names the adapter; with --show-output the per-adapter parity
# figures are printed. Pick adapters with PARAVLA_TEST_ADAPTERS (default all; or comma-separated
# fragments of "name (backend)", e.g. "nvidia", "llvmpipe (gl)").
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
export PARAVLA_TEST_ADAPTERS=${PARAVLA_TEST_ADAPTERS:-all}
# the default-backend check belongs to CI's single-adapter run
exec cargo test --locked -p paravla-engine --test kernels --test engine_core \
  -p paravla-models --test t5 --test dinov2 --test expert --test preprocess --test half_checkpoints \
  -- --skip runs_on_the_expected_backend "$@"
