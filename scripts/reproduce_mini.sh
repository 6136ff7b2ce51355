#!/usr/bin/env bash
# ParaVLA-mini end to end on this machine class (issue #14; docs/training.md, "The mini recipe"):
#
#   1. sampled starts per task (paravla sim sample-init), never the official init states
#   2. the scripted expert's demonstrations from them (paravla demos record --starts)
#   3. a mini policy over the frozen pretrained all-MiniLM-L6-v2, trained on them with their
#      canonical instructions only (paravla train)
#   4. evaluation on the official init states (the evaluation set): canonical instructions and
#      the Goal-100 manual paraphrases (paravla eval --instructions), then the Goal-100 audit
#      (paravla probe audit) and the report
#
# Every stage writes as it goes and resumes: rerun the same command after a stop. Sizes come
# from the environment (defaults below); QUICK=1 runs a few-minute plumbing check of every
# stage (2 tasks, 2 starts each, 20 steps; its numbers mean nothing); `--quick` is the same.
#
#   scripts/reproduce_mini.sh                              # out/mini
#   OUT=/tmp/mini-quick scripts/reproduce_mini.sh --quick
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = --quick ]; then QUICK=1; fi
source scripts/env.sh
OUT=${OUT:-out/mini}
if [ -n "${QUICK:-}" ]; then
  TASKS=${TASKS:-1,8}; STARTS=${STARTS:-2}; STEPS=${STEPS:-20}; BATCH=${BATCH:-4}
  EVAL_INITS=${EVAL_INITS:-0}; AUDIT=${AUDIT:-0}
else
  TASKS=${TASKS:-0,1,2,3,4,5,6,7,8,9}; STARTS=${STARTS:-20}; STEPS=${STEPS:-3000}; BATCH=${BATCH:-16}
  EVAL_INITS=${EVAL_INITS:-0,1,2,3,4,5,6,7,8,9}; AUDIT=${AUDIT:-1}
fi
SIZE=${SIZE:-98}          # mini's frame size (DINOv2 patch 14: a 7×7 grid)
SEED=${SEED:-1}
ENVS=${ENVS:-8}
BIN=${BIN:-./target/release/paravla}
[ -x "$BIN" ] || cargo build --release --locked -q
[ -f third_party/all-MiniLM-L6-v2/model.safetensors ] || bash scripts/setup_minilm.sh
mkdir -p "$OUT/starts" "$OUT/demos"

echo "== 1. sampled starts (tasks $TASKS, $STARTS each, seed $SEED)"
for t in ${TASKS//,/ }; do
  f="$OUT/starts/task$t.json"
  [ -s "$f" ] || "$BIN" sim sample-init --task "$t" --seed "$SEED" --count "$STARTS" --out "$f"
done

echo "== 2. demonstrations from them (scripted expert, ${SIZE}px)"
for t in ${TASKS//,/ }; do
  "$BIN" demos record --tasks "$t" --starts "$OUT/starts/task$t.json" \
    --episodes-per-task "$STARTS" --size "$SIZE" --envs "$ENVS" --out "$OUT/demos/task$t" --quiet
done
# one folder for training: the saved episodes of every task
mkdir -p "$OUT/demos/all/episodes"
: > "$OUT/demos/all/index.jsonl.tmp"
for t in ${TASKS//,/ }; do
  d="$OUT/demos/task$t"
  [ -f "$d/index.jsonl" ] || continue
  for f in "$d"/episodes/*.safetensors; do
    [ -e "$f" ] && ln -sf "$(cd "$(dirname "$f")" && pwd)/$(basename "$f")" "$OUT/demos/all/episodes/"
  done
  cat "$d/index.jsonl" >> "$OUT/demos/all/index.jsonl.tmp"
done
mv "$OUT/demos/all/index.jsonl.tmp" "$OUT/demos/all/index.jsonl"
echo "$(wc -l < "$OUT/demos/all/index.jsonl") demonstrations"

echo "== 3. train mini ($STEPS steps, batch $BATCH)"
[ -d "$OUT/init" ] || "$BIN" init paravla --config mini --text-encoder third_party/all-MiniLM-L6-v2 \
  --out "$OUT/init" --seed "$SEED"
if [ ! -f "$OUT/train.toml" ]; then
  warm=$(( STEPS / 30 > 0 ? STEPS / 30 : 1 ))
  cat > "$OUT/train.toml" <<EOF
seed = 3
[optimizer]
lr = 1e-3
[schedule]
warmup_steps = $warm
decay_steps = $STEPS
decay_lr = 1e-4
EOF
fi
resume=()
[ -f "$OUT/run/train.toml" ] && resume=(--resume)
if [ ! -d "$OUT/run/final" ]; then
  "$BIN" train --policy "$OUT/init" --data "$OUT/demos/all" --config "$OUT/train.toml" \
    --steps "$STEPS" --batch "$BATCH" --out "$OUT/run" --feature-cache "$OUT/features" "${resume[@]}"
fi

echo "== 4. evaluation on the official init states $EVAL_INITS"
{
  echo "task,init_state,instruction,axis,key"
  while IFS=, read -r task init text axis key; do
    [ "$task" = task ] && continue
    case ",$TASKS," in *",$task,"*) ;; *) continue ;; esac
    case ",$EVAL_INITS," in *",$init,"*) ;; *) continue ;; esac
    [ "$axis" = wrong_task ] && continue
    echo "$task,$init,$text,$axis,$key"
  done < eval/data/goal100.csv
} > "$OUT/heldout.csv"
"$BIN" eval --instructions "$OUT/heldout.csv" --policy "$OUT/run/final" --envs "$ENVS" \
  --out "$OUT/heldout.jsonl" --quiet
"$BIN" report "$OUT/heldout.jsonl" --instructions "$OUT/heldout.csv" --format md | tee "$OUT/report.md"
if [ "$AUDIT" = 1 ]; then
  "$BIN" probe audit --policy "$OUT/run/final" --out "$OUT/audit" --quiet
fi
echo "done: $OUT (report.md, heldout.jsonl$([ "$AUDIT" = 1 ] && echo ', audit/'))"
