#!/usr/bin/env bash
# ParaVLA-mini end to end on this machine class (issue #14; docs/reproduction.md):
#
#   1. sampled starts per task (paravla sim sample-init), never the official init states
#   2. the scripted expert's demonstrations from them (paravla demos record --starts)
#   3. ParaVLA-mini: the frozen pretrained all-MiniLM-L6-v2 text encoder; the expert trained on
#      the demonstrations with their canonical instructions only (paravla train)
#   4. the control: the same recipe, data and seeds, its text features from a BERT tower trained
#      from scratch with the expert (init --text-encoder-scratch, train_text_encoder = true)
#   5. both packed as the committed checkpoints are (paravla pack: f16 weights, FLOW_STEPS Euler
#      steps, ENSEMBLING's order, the MiniLM linked from third_party/), then evaluated on
#      official init states (the evaluation set): canonical LIBERO-Goal (the first TRIALS init
#      states of every task) and a LIBERO-Para shard, the same episodes and seeds for both
#   6. the reports: SR, Wilson, PRIDE and the paraphrase drop per model; McNemar between them
#
# LIBERO-Para's paraphrases never train or select a model (no checkpoint is selected: the last
# step's weights are evaluated; the ensembling order was chosen on canonical episodes from
# sampled validation starts, docs/reproduction.md). Every stage writes as it goes and resumes:
# rerun the same command after a stop. Sizes come from the environment (defaults below);
# QUICK=1 (or --quick) runs a few-minute plumbing check of every stage (2 tasks, 2 starts each,
# 20 steps; its numbers mean nothing). PROBES=1 also runs the diagnostics on each trained model (the Goal-100
# audit, activation patching, the wording subspace: docs/probes.md). PUBLISH=1 also packs both
# models into checkpoints/ (the main job's; PUBLISH_DIR elsewhere), with the outcomes behind
# their results and, with PROBES=1, their probe results.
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
  TRIALS=${TRIALS:-1}; PARA_SHARD=${PARA_SHARD:-0/1000}; MAX_STEPS=${MAX_STEPS:-40}; HELDOUT=${HELDOUT:-0}
  NOISE=${NOISE:-0}
  # the probes at toy sizes: one test init state, 4 paraphrases per task, 4 directions
  PROBE_INITS=${PROBE_INITS:-0}; PROBE_MEAN_INITS=${PROBE_MEAN_INITS:-1}
  SUBSPACE_ARGS=${SUBSPACE_ARGS:---k 4 --folds 2 --paraphrases-per-task 4}
else
  # the committed pair's settings (docs/reproduction.md): 4,000 steps over the clean
  # demonstrations and their noisy twins (σ = 0.1); about 4.5 h on 2 cores, in resumable sittings
  TASKS=${TASKS:-0,1,2,3,4,5,6,7,8,9}; STARTS=${STARTS:-10}; STEPS=${STEPS:-4000}; BATCH=${BATCH:-16}
  TRIALS=${TRIALS:-5}; PARA_SHARD=${PARA_SHARD:-0/32}; MAX_STEPS=${MAX_STEPS:-300}; HELDOUT=${HELDOUT:-2}
  NOISE=${NOISE:-0.1}
fi
PROBES=${PROBES:-${AUDIT:-0}}   # 1: also each model's probes (AUDIT=1, its old name, still works)
PROBE_INITS=${PROBE_INITS:-0-9}; PROBE_MEAN_INITS=${PROBE_MEAN_INITS:-10-19}   # Goal-100's
SUBSPACE_ARGS=${SUBSPACE_ARGS:-}   # extra `probe subspace` options (its defaults: k 32, 5 folds)
PUBLISH_DIR=${PUBLISH_DIR:-checkpoints}
SIZE=${SIZE:-98}          # mini's frame size (DINOv2 patch 14: a 7×7 grid)
# the demonstrations' frames: exact (robosuite's) or fast (no MSAA, 2.65× faster on llvmpipe,
# 26.5–27.4 dB PSNR from exact at 98²: docs/sim.md); the evaluations always render exact frames
RENDER=${RENDER:-exact}
SEED=${SEED:-1}
ENVS=${ENVS:-8}
CONTROL=${CONTROL:-1}     # 0: ParaVLA-mini only
# 1: the two models' pipelines (training, packing, evaluation, probes) side by side once the
# data is recorded (the control starts when the mini's frozen features are cached): on the
# 2-core VM two trainings together made 1.5–1.66× the steps per second of one (lavapipe leaves
# the cores idle between dispatches; docs/reproduction.md); 0: one after the other
PARALLEL=${PARALLEL:-1}
# NOISE (above): σ > 0 also records the expert's noisy rollouts from the same starts (DART) and
# trains on them too; 0: the clean demonstrations only
MINI=${MINI:-1}           # 0: the control only (ParaVLA-mini's outcomes, if wanted, already in $OUT)
MINI_TRAIN=${MINI_TRAIN:-}  # extra train.toml lines of ParaVLA-mini (e.g. $'vision_blocks = 4\nvision_lr_scale = 1.0')
HELDOUT_SEED=${HELDOUT_SEED:-$((SEED + 1000))}
CONTROL_TEXT=${CONTROL_TEXT:-2,64,4}   # the control's text tower: layers, width, heads
FLOW_STEPS=${FLOW_STEPS:-10}           # Euler steps of the packed policies
ENSEMBLING=${ENSEMBLING:-newest}       # temporal ensembling's heaviest prediction: newest or oldest (ACT's)
BIN=${BIN:-./target/release/paravla}
[ -x "$BIN" ] || cargo build --release --locked -q
[ -f third_party/all-MiniLM-L6-v2/model.safetensors ] || bash scripts/setup_minilm.sh
mkdir -p "$OUT/starts" "$OUT/demos"

source scripts/again.sh   # again CMD: reruns CMD when a signal killed it (every stage resumes)

# stage NAME: prints the stage and appends "epoch seconds, track, NAME" to $OUT/stages.tsv. A
# track is a sitting (one run of this script), or one model's pipeline in it when the two run
# side by side (PARALLEL); a stage lasts until the next line of its track, its track's "end",
# or the sitting's last heartbeat (OUT/stages.alive, every 20 s: a killed sitting still counts).
# stage_times (below) sums each stage over sittings and gives the wall time.
SITTING="$(date +%s)-$$"
TRACK=$SITTING
( while kill -0 $$ 2>/dev/null; do printf '%s\t%s\n' "$(date +%s)" "$SITTING" >> "$OUT/stages.alive"
    sleep 20; done ) > /dev/null 2>&1 < /dev/null &
HEARTBEAT=$!
trap 'kill $HEARTBEAT 2>/dev/null' EXIT
stage() {
  [ "$*" = end ] || echo "== $*"
  printf '%s\t%s\t%s\n' "$(date +%s)" "$TRACK" "$*" >> "$OUT/stages.tsv"
}
# stage_times: minutes per stage (summed over sittings; side-by-side stages overlap), and the
# wall time: the union of the sittings' spans, first line to last heartbeat
stage_times() {
  awk -F'\t' 'FNR == NR { alive[$2] = $1; next }
    { split($2, p, "/"); sit = p[1]
      if (!(sit in first)) { first[sit] = $1; sits[ns++] = sit }
      if ($1 > last[sit]) last[sit] = $1
      if ($2 in prev) t[name[$2]] += $1 - prev[$2]
      prev[$2] = $1; name[$2] = $3
      if ($3 != "end" && !($3 in seen)) { seen[$3] = 1; order[n++] = $3 } }
    END {
      for (tr in prev) { split(tr, p, "/")
        if (name[tr] != "end" && alive[p[1]] > prev[tr]) t[name[tr]] += alive[p[1]] - prev[tr] }
      for (i = 0; i < n; i++) printf "%8.1f min  %s\n", t[order[i]] / 60, order[i]
      # the sittings as intervals, sorted by start, then merged
      for (i = 0; i < ns; i++) { a[i] = first[sits[i]]; b[i] = alive[sits[i]] > last[sits[i]] ? alive[sits[i]] : last[sits[i]] }
      for (i = 1; i < ns; i++) for (j = i; j > 0 && a[j] < a[j - 1]; j--) {
        x = a[j]; a[j] = a[j - 1]; a[j - 1] = x; x = b[j]; b[j] = b[j - 1]; b[j - 1] = x }
      for (i = 0; i < ns; i++) {
        if (i == 0 || a[i] > hi) { wall += hi - lo; lo = a[i]; hi = b[i] } else if (b[i] > hi) hi = b[i] }
      wall += hi - lo
      printf "%8.1f min  wall time over every sitting (%d)\n", wall / 60, ns }' \
    "$OUT/stages.alive" "$OUT/stages.tsv"
}

stage "1. sampled starts (tasks $TASKS, $STARTS each, seed $SEED)"
for t in ${TASKS//,/ }; do
  f="$OUT/starts/task$t.json"
  [ -s "$f" ] || "$BIN" sim sample-init --task "$t" --seed "$SEED" --count "$STARTS" --out "$f"
done

# the source commit of the binary that runs each stage (built into it: `paravla --version`, e.g.
# "commit 1a2b3c4d5e6f" or "commit ...+modified"), for training.json
commit() { "$BIN" --version | sed -n 's/.*(commit \(.*\))$/\1/p' | grep . || echo unknown; }
[ -f "$OUT/demos/commit" ] || commit > "$OUT/demos/commit"
# wait_both PID PID WHAT: waits for both; stops the sitting if either failed
wait_both() {
  local failed=0
  wait "$1" || failed=1
  wait "$2" || failed=1
  [ "$failed" = 0 ] || { echo "$3 failed (above); rerun to resume" >&2; exit 1; }
}
# record DIR STARTS_DIR COUNT [OPTIONS]: every task's episodes from its starts file into DIR/taskT
record() {
  local dir=$1 starts=$2 count=$3 t
  shift 3
  for t in ${TASKS//,/ }; do
    again "$BIN" demos record --tasks "$t" --starts "$starts/task$t.json" --episodes-per-task "$count" \
      --size "$SIZE" --render-mode "$RENDER" --envs "$ENVS" --out "$dir/task$t" --quiet "$@"
  done
}
# the clean demonstrations, then (HELDOUT) the held-out ones: one track
record_clean() {
  stage "2. demonstrations from them (scripted expert, ${SIZE}px, $RENDER frames)"
  record "$OUT/demos" "$OUT/starts" "$STARTS"
  if [ "$HELDOUT" -gt 0 ]; then
    # other sampled starts (another seed): the open-loop action error of each trained model on
    # demonstrations it never saw (paravla demos action-error), beside its closed-loop success
    stage "2b. held-out demonstrations ($HELDOUT sampled starts per task, seed $HELDOUT_SEED)"
    mkdir -p "$OUT/heldout/starts"
    local t f
    for t in ${TASKS//,/ }; do
      f="$OUT/heldout/starts/task$t.json"
      [ -s "$f" ] || "$BIN" sim sample-init --task "$t" --seed "$HELDOUT_SEED" --count "$HELDOUT" --out "$f"
    done
    record "$OUT/heldout" "$OUT/heldout/starts" "$HELDOUT"
  fi
}
# NOISE: DART (docs/demonstrations.md, "Noisy rollouts"): the expert's labels on the states that
# noisy execution reaches, so the policy sees how to recover from its own drift
record_noisy() {
  stage "2c. noisy rollouts from the same starts (action noise σ = $NOISE)"
  record "$OUT/noisy" "$OUT/starts" "$STARTS" --action-noise "$NOISE"
}
if [ "$PARALLEL" = 1 ] && [ "$NOISE" != 0 ]; then
  # (this sitting's own line: the recordings' stages are on their own tracks)
  stage "2. the recordings side by side (PARALLEL=1: clean then held-out, and noisy)"
  # the two recordings side by side, each on its own track: llvmpipe's GL leaves the cores idle
  # while a frame's rasteriser threads finish, and two recordings together made 1.3x the
  # control steps per second of one (8 worlds, 2 x 98² exact frames every step, 2-core VM:
  # docs/reproduction.md, "The recipe in three hours")
  ( TRACK="$SITTING/clean"; record_clean; stage end ) &
  clean=$!
  ( TRACK="$SITTING/noisy"; record_noisy; stage end ) &
  wait_both "$clean" $! "a recording"
else
  record_clean
  [ "$NOISE" = 0 ] || record_noisy
fi
# merge DIR: one folder DIR/all of the saved episodes of every task's DIR/taskT
merge() {
  local root=$1 t d f
  mkdir -p "$root/all/episodes"
  : > "$root/all/index.jsonl.tmp"
  for t in ${TASKS//,/ }; do
    d="$root/task$t"
    [ -f "$d/index.jsonl" ] || continue
    for f in "$d"/episodes/*.safetensors; do
      [ -e "$f" ] && ln -sf "$(cd "$(dirname "$f")" && pwd)/$(basename "$f")" "$root/all/episodes/"
    done
    cat "$d/index.jsonl" >> "$root/all/index.jsonl.tmp"
  done
  mv "$root/all/index.jsonl.tmp" "$root/all/index.jsonl"
}
merge "$OUT/demos"
echo "$(wc -l < "$OUT/demos/all/index.jsonl") demonstrations"
if [ "$HELDOUT" -gt 0 ]; then merge "$OUT/heldout"; fi

# the folder every model trains on: the demonstrations, and with NOISE their noisy twins
DATA="$OUT/demos/all"
if [ "$NOISE" != 0 ]; then
  merge "$OUT/noisy"
  # one folder of links to both; a noisy rollout has its clean twin's file name (the same
  # start), so its link is prefixed
  mkdir -p "$OUT/train/episodes"
  for f in "$OUT/demos/all/episodes"/*.safetensors; do ln -sf "$(readlink -f "$f")" "$OUT/train/episodes/"; done
  for f in "$OUT/noisy/all/episodes"/*.safetensors; do
    [ -e "$f" ] && ln -sf "$(readlink -f "$f")" "$OUT/train/episodes/noisy-$(basename "$f")"
  done
  { cat "$OUT/demos/all/index.jsonl"; sed 's|"file":"episodes/|"file":"episodes/noisy-|' "$OUT/noisy/all/index.jsonl"; } \
    > "$OUT/train/index.jsonl.tmp"
  mv "$OUT/train/index.jsonl.tmp" "$OUT/train/index.jsonl"
  DATA="$OUT/train"
  echo "$(wc -l < "$OUT/noisy/all/index.jsonl") noisy rollouts"
fi

# train NAME DIR [EXTRA]: the run DIR/run from DIR/init with DIR/train.toml (written once,
# EXTRA lines at its top)
train() {
  local name=$1 dir=$2 extra=${3:-}
  if [ ! -f "$dir/train.toml" ]; then
    local warm=$(( STEPS / 30 > 0 ? STEPS / 30 : 1 ))
    # a checkpoint every 200 steps: a stopped sitting loses at most that much
    { echo "seed = 3"; echo "save_every = 200"; [ -n "$extra" ] && echo "$extra"
      echo "[optimizer]"; echo "lr = 1e-3"
      echo "[schedule]"; echo "warmup_steps = $warm"; echo "decay_steps = $STEPS"; echo "decay_lr = 1e-4"
    } > "$dir/train.toml"
  fi
  if [ ! -d "$dir/run/final" ]; then
    stage "train $name ($STEPS steps, batch $BATCH)"
    [ -f "$dir/train.commit" ] || commit > "$dir/train.commit"
    again train_run "$dir"
  fi
}

# train_run DIR: a new run, or the resumed one where DIR/run holds a started run
train_run() {
  local dir=$1 resume=()
  [ -f "$dir/run/train.toml" ] && resume=(--resume)
  "$BIN" train --policy "$dir/init" --data "$DATA" --config "$dir/train.toml" \
    --steps "$STEPS" --batch "$BATCH" --out "$dir/run" --feature-cache "$OUT/features" "${resume[@]}"
}

echo "== 3. ParaVLA-mini over the frozen all-MiniLM-L6-v2"
[ "$MINI" = 0 ] || [ -d "$OUT/init" ] || "$BIN" init paravla --config mini --text-encoder third_party/all-MiniLM-L6-v2 \
  --out "$OUT/init" --seed "$SEED"
MODELS=()
if [ "$MINI" = 1 ]; then MODELS+=("paravla-mini:$OUT"); fi
if [ "$CONTROL" = 1 ]; then
  echo "== 4. the control: a text tower ($CONTROL_TEXT) trained from scratch with the expert"
  mkdir -p "$OUT/control"
  # the same seed: the same random DINOv2 (its cached features are shared) and expert init
  [ -d "$OUT/control/init" ] || "$BIN" init paravla --config mini \
    --tokenizer third_party/all-MiniLM-L6-v2/tokenizer.json --text-encoder-scratch "$CONTROL_TEXT" \
    --out "$OUT/control/init" --seed "$SEED"
  MODELS+=("paravla-mini-control:$OUT/control")
fi

# pack NAME DIR DEST: the packed checkpoint, its train.toml and training.json
pack() {
  local name=$1 dir=$2 dest=$3
  [ -f "$dest/training.json" ] && return 0
  [ -f "$dest/config.json" ] || "$BIN" pack --policy "$dir/run/final" --out "$dest" --dtype f16 \
    --link third_party --flow-steps "$FLOW_STEPS" --ensembling "$ENSEMBLING"
  cp "$dir/train.toml" "$dest/train.toml"
  local instructions noisy=""
  [ "$NOISE" != 0 ] && noisy="; with the expert's noisy rollouts from the same starts (--action-noise $NOISE: executed actions noisy, labels the expert's)"
  instructions=$(grep -o '"instruction":"[^"]*"' "$DATA/index.jsonl" | sed 's/"instruction"://' \
    | sort -u | paste -sd, - | sed 's/,/, /g')
  cat > "$dest/training.json" <<EOF
{
  "model": "$name",
  "trained_on_instructions": [$instructions],
  "instruction_source": "each task's canonical LIBERO-Goal instruction only; no LIBERO-Para or Goal-100 paraphrase trained or selected this model",
  "data": "scripted-expert demonstrations (paravla demos record --size $SIZE --render-mode $RENDER) from sampled starts (paravla sim sample-init --seed $SEED, $STARTS per task), tasks $TASKS$noisy",
  "demonstrations": $(wc -l < "$DATA/index.jsonl"),
  "steps": $STEPS,
  "batch": $BATCH,
  "train_config": "train.toml",
  "init_seed": $SEED,
  "model_selection": "none (the last step's weights); temporal ensembling $ENSEMBLING first (the default, newest, was chosen on canonical episodes from sampled validation starts of seed 1001: docs/reproduction.md)",
  "packed": "f16 weights, f32 normalisation statistics, $FLOW_STEPS Euler steps, temporal ensembling weighing the $ENSEMBLING prediction most",
  "commits": {"demonstrations": "$(cat "$OUT/demos/commit" 2>/dev/null || echo unknown)", "training": "$(cat "$dir/train.commit" 2>/dev/null || echo unknown)", "packing": "$(commit)"}
}
EOF
}

# evaluate NAME DIR: pack, then evaluate on official init states (canonical: TRIALS per task;
# the LIBERO-Para shard), and with PROBES the diagnostics
evaluate() {
  local name=$1 dir=$2
  pack "$name" "$dir" "$OUT/packed/$name"
  local policy="$OUT/packed/$name"
  if [ "$HELDOUT" -gt 0 ] && [ ! -f "$dir/action-error.json" ]; then
    "$BIN" demos action-error --policy "$policy" --data "$OUT/heldout/all" --out "$dir/action-error.json.tmp" \
      > "$dir/action-error.md"
    mv "$dir/action-error.json.tmp" "$dir/action-error.json"
  fi
  stage "evaluate $name: canonical LIBERO-Goal"
  again "$BIN" eval --suite libero-goal --trials-per-task "$TRIALS" --task "$TASKS" --policy "$policy" \
    --envs "$ENVS" --max-steps "$MAX_STEPS" --out "$dir/canonical.jsonl" --quiet
  stage "evaluate $name: LIBERO-Para"
  again "$BIN" eval --suite libero-para --shard "$PARA_SHARD" --task "$TASKS" --policy "$policy" \
    --envs "$ENVS" --max-steps "$MAX_STEPS" --out "$dir/libero-para.jsonl" --quiet
  if [ "$PROBES" = 1 ]; then
    # each writes its files when it is done (the .md or .svg last), so a finished probe is
    # skipped on a rerun
    local probes="$dir/probes"
    stage "probes of $name"
    [ -f "$probes/commit" ] || { mkdir -p "$probes"; commit > "$probes/commit"; }
    [ -f "$probes/audit/audit.md" ] || again "$BIN" probe audit --policy "$policy" --out "$probes/audit" \
      --inits "$PROBE_INITS" --mean-inits "$PROBE_MEAN_INITS" --quiet
    [ -f "$probes/audit/patch.svg" ] || again "$BIN" probe patch --policy "$policy" --out "$probes/audit" \
      --inits "$PROBE_INITS" --quiet
    # shellcheck disable=SC2086 # SUBSPACE_ARGS is a list of options
    [ -f "$probes/subspace/subspace.svg" ] || again "$BIN" probe subspace --policy "$policy" \
      --out "$probes/subspace" --inits "$PROBE_INITS" $SUBSPACE_ARGS --quiet
  fi
}

# pipeline NAME DIR [EXTRA]: one model trained (EXTRA: lines of its train.toml), then evaluate
pipeline() {
  TRACK="$SITTING/$1"
  train "$1" "$2" "${3:-}"
  evaluate "$1" "$2"
  stage end
}
# extra NAME: the model's own train.toml lines (the control's text tower trains with the expert)
extra() { case $1 in paravla-mini) echo "$MINI_TRAIN" ;; *) echo "train_text_encoder = true" ;; esac; }

# (this sitting's own line: the models' stages are on their own tracks)
stage "5. the models trained, packed and evaluated (PARALLEL=$PARALLEL; canonical: $TRIALS per task; LIBERO-Para shard $PARA_SHARD)"
if [ "$PARALLEL" = 1 ] && [ ${#MODELS[@]} = 2 ]; then
  ( pipeline paravla-mini "$OUT" "$(extra paravla-mini)" ) &
  first=$!
  # the second training reads the frozen features the first one caches before its first step
  # (rather than encoding them a second time beside it)
  while kill -0 "$first" 2>/dev/null && [ ! -s "$OUT/run/metrics.jsonl" ] && [ ! -d "$OUT/run/final" ]; do
    sleep 5
  done
  ( pipeline paravla-mini-control "$OUT/control" "$(extra paravla-mini-control)" ) &
  wait_both "$first" $! "a model's pipeline"
else
  for m in "${MODELS[@]}"; do
    name=${m%%:*}; dir=${m#*:}
    ( pipeline "$name" "$dir" "$(extra "$name")" )
  done
fi

stage "6. reports"
for m in "${MODELS[@]}"; do
  name=${m%%:*}; dir=${m#*:}
  {
    echo "# $name"; echo
    echo "## Canonical LIBERO-Goal (init states 0-$((TRIALS - 1)) of tasks $TASKS)"; echo
    "$BIN" report "$dir/canonical.jsonl" --format md
    echo; echo "## LIBERO-Para (shard $PARA_SHARD)"; echo
    "$BIN" report "$dir/libero-para.jsonl" --canonical "$dir/canonical.jsonl" --format md
    if [ -f "$dir/action-error.md" ]; then
      echo; echo "## Open-loop action error on held-out demonstrations ($HELDOUT sampled starts per task, seed $HELDOUT_SEED)"; echo
      cat "$dir/action-error.md"
    fi
  } > "$dir/report.md"
  echo "$dir/report.md"
done
if [ "$CONTROL" = 1 ] && [ -f "$OUT/canonical.jsonl" ] && [ -f "$OUT/libero-para.jsonl" ]; then
  {
    echo "# ParaVLA-mini (baseline: its control), paired by episode and seed"; echo
    echo "## Canonical LIBERO-Goal"; echo
    "$BIN" report "$OUT/canonical.jsonl" --baseline "$OUT/control/canonical.jsonl" --format md
    echo; echo "## LIBERO-Para"; echo
    "$BIN" report "$OUT/libero-para.jsonl" --baseline "$OUT/control/libero-para.jsonl" --format md
  } > "$OUT/comparison.md"
  echo "$OUT/comparison.md"
fi
# publish_probes DIR DEST: DIR/probes into DEST (audit/ with the patching, subspace.* beside
# config.json), less the hidden-state arrays (19 MB each at Goal-100; the audit's command
# rewrites them) and the subspace's directions; a README with the commands that made them
publish_probes() {
  local dir=$1 dest=$2 f
  mkdir -p "$dest/audit"
  for f in "$dir/probes/audit"/*; do
    case $(basename "$f") in hidden-*) ;; *) cp "$f" "$dest/audit/" ;; esac
  done
  cp "$dir/probes/subspace/subspace.md" "$dir/probes/subspace/subspace.svg" \
    "$dir/probes/subspace/subspace.json" "$dest/"
  cat > "$dest/audit/README.md" <<EOF
# Probe results of this checkpoint (scripts/reproduce_mini.sh, PROBES=1)

Made by the binary of commit $(cat "$dir/probes/commit") on the packed model (the same bytes as
this folder's); docs/probes.md says what each number means:

    paravla probe audit --policy $dest --out $dest/audit --inits $PROBE_INITS --mean-inits $PROBE_MEAN_INITS
    paravla probe patch --policy $dest --out $dest/audit --inits $PROBE_INITS
    paravla probe subspace --policy $dest --out $dest --inits $PROBE_INITS${SUBSPACE_ARGS:+ $SUBSPACE_ARGS}

audit.md/json/svg: Retrieval@1, R, Δpara, Δwrong and the action gap on Goal-100;
actions.safetensors and trace.safetensors: the arrays \`paravla probe score --actions F\` rescores
(the hidden-state arrays are left out: the audit's command writes them). patch.md/json/svg: the
recovery of the paraphrase gap when each block's text K/V is the canonical instruction's.
../subspace.md/json/svg: the wording subspace's removal against random and task directions.
LIBERO-Para paraphrases enter these diagnoses only; they trained and selected nothing.
EOF
}

if [ -n "${PUBLISH:-}" ]; then
  for m in "${MODELS[@]}"; do
    name=${m%%:*}; dir=${m#*:}
    dest="$PUBLISH_DIR/$name"
    rm -rf "$dest"
    pack "$name" "$dir" "$dest"
    cp "$dir/report.md" "$dest/results.md"
    # the per-episode outcomes behind results.md: a later comparison pairs with them
    mkdir -p "$dest/outcomes"
    cp "$dir/canonical.jsonl" "$dir/libero-para.jsonl" "$dir/canonical.jsonl.meta.json" \
      "$dir/libero-para.jsonl.meta.json" "$dest/outcomes/"
    if [ -f "$dir/probes/subspace/subspace.svg" ]; then
      publish_probes "$dir" "$dest"
    else
      echo "note: $dest has no probe results (PROBES=1 runs them)" >&2
    fi
  done
  if [ -f "$OUT/comparison.md" ]; then cp "$OUT/comparison.md" "$PUBLISH_DIR/comparison.md"; fi
fi
stage "done"
echo "wall time by stage ($OUT/stages.tsv):"
stage_times
echo "done: $OUT"
