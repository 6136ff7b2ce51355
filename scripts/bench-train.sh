#!/usr/bin/env bash
# One optimiser step of the expert, paravla on its wgpu device beside JAX on this machine's
# CPU, same configuration and shapes, measured in one run:
#   scripts/bench-train.sh [tiny|paper-a|paper-b] [BATCHES]
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:-tiny}
BATCH=${2:-8,32}
bash scripts/setup_reference.sh >/dev/null
source scripts/env.sh
cargo build --release -q
gpu=$(./target/release/paravla bench train --config "$CONFIG" --batch "$BATCH" --json)
cpu=$(PYTHONPATH=third_party/reference-python python3 benches/train_expert_jax.py --config "$CONFIG" --batch "$BATCH")
python3 - "$gpu" "$cpu" <<'PY'
import json, sys
g, c = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"expert training step, {g['config']} ({g['params']/1e6:.2f}M parameters, {g['visual_tokens']} visual tokens)")
print(f"paravla on {g['adapter']} ({g['backend']}) | {c['implementation']} on {c['threads']} CPU threads")
print(f"{'batch':>5} {'paravla ms':>11} {'fwd':>8} {'bwd':>8} {'upd':>7} {'disp':>5} {'cpu ms':>9} {'cpu/paravla':>12}")
for r, q in zip(g["rows"], c["rows"]):
    print(f"{r['batch']:>5} {r['ms_per_step']:>11.1f} {r['forward_ms']:>8.1f} {r['backward_ms']:>8.1f} {r['update_ms']:>7.1f} {r['dispatches']:>5} {q['ms_per_step']:>9.1f} {q['ms_per_step']/r['ms_per_step']:>12.2f}")
PY
