#!/usr/bin/env bash
# One optimiser step of the expert, paravla on its wgpu device beside JAX on this machine's
# CPU (and PyTorch eager, where scripts/setup_torch_reference.sh has installed it), same
# configuration and shapes, measured in one run:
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
torch='{}'
if [ -x third_party/torch-reference/bin/python ]; then
  torch=$(third_party/torch-reference/bin/python benches/train_expert_torch.py --config "$CONFIG" --batch "$BATCH")
fi
python3 - "$gpu" "$cpu" "$torch" <<'PY'
import json, sys
g, c, t = json.loads(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])
print(f"expert training step, {g['config']} ({g['params']/1e6:.2f}M parameters, {g['visual_tokens']} visual tokens)")
print(f"paravla on {g['adapter']} ({g['backend']}) | {c['implementation']} on {c['threads']} CPU threads")
if t:
    print(f"{t['implementation']} on {t['threads']} CPU threads")
trows = t.get("rows", [{} for _ in g["rows"]])
print(f"{'batch':>5} {'paravla ms':>11} {'fwd':>8} {'bwd':>8} {'upd':>7} {'disp':>5} {'jax ms':>9} {'jax/paravla':>12} {'torch ms':>9} {'torch/paravla':>14}")
for r, q, tr in zip(g["rows"], c["rows"], trows):
    tm = tr.get("ms_per_step")
    tcol = f"{tm:>9.1f} {tm/r['ms_per_step']:>14.2f}" if tm else f"{'-':>9} {'-':>14}"
    print(f"{r['batch']:>5} {r['ms_per_step']:>11.1f} {r['forward_ms']:>8.1f} {r['backward_ms']:>8.1f} {r['update_ms']:>7.1f} {r['dispatches']:>5} {q['ms_per_step']:>9.1f} {q['ms_per_step']/r['ms_per_step']:>12.2f} {tcol}")
PY
