#!/usr/bin/env bash
# lever: 10 more sampled starts (seed 2) for the two tasks at 0/5 canonical (2: wine bottle on the
# cabinet, 3: top drawer + bowl), clean + noisy (σ 0.1); the DART mini's recipe otherwise
cd /work/main; source scripts/env.sh
B=/tmp/dart-bin/paravla; E=/tmp/mini-bin/paravla; D=out/hard
mkdir -p $D/starts
for t in 2 3; do
  [ -s $D/starts/task$t.json ] || $B sim sample-init --task $t --seed 2 --count 10 --out $D/starts/task$t.json
  for try in 1 2 3; do
    $B demos record --tasks $t --starts $D/starts/task$t.json --episodes-per-task 10 --size 98 --envs 10 --out $D/clean/task$t --quiet && break
  done
  for try in 1 2 3; do
    $B demos record --tasks $t --starts $D/starts/task$t.json --episodes-per-task 10 --size 98 --envs 10 --action-noise 0.1 --out $D/noisy/task$t --quiet && break
  done
  date
done
mkdir -p $D/data/episodes
for f in out/dart-train/data/episodes/*.safetensors; do ln -sf "$(readlink -f $f)" $D/data/episodes/$(basename $f); done
cp out/dart-train/data/index.jsonl $D/data/index.jsonl.tmp
for t in 2 3; do
  for f in $D/clean/task$t/episodes/*.safetensors; do ln -sf "$(readlink -f $f)" $D/data/episodes/seed2-$(basename $f); done
  sed 's|"file":"episodes/|"file":"episodes/seed2-|' $D/clean/task$t/index.jsonl >> $D/data/index.jsonl.tmp
  for f in $D/noisy/task$t/episodes/*.safetensors; do ln -sf "$(readlink -f $f)" $D/data/episodes/seed2-noisy-$(basename $f); done
  sed 's|"file":"episodes/|"file":"episodes/seed2-noisy-|' $D/noisy/task$t/index.jsonl >> $D/data/index.jsonl.tmp
done
mv $D/data/index.jsonl.tmp $D/data/index.jsonl
echo "$(wc -l < $D/data/index.jsonl) episodes"
cp out/dart-train/train.toml $D/train.toml
for try in 1 2 3; do
  [ -d $D/run/final ] && break
  resume=(); [ -f $D/run/train.toml ] && resume=(--resume)
  $B train --policy out/minivis/init --data $D/data --config $D/train.toml --steps 4000 --batch 16 --out $D/run --feature-cache out/minivis/features "${resume[@]}" >> $D/train.log 2>&1
done
[ -d $D/packed ] || $B pack --policy $D/run/final --out $D/packed --dtype f16 --link third_party --flow-steps 10
for t in 0 1 2 3 4 5 6 7 8 9; do
  $E eval --starts out/long4000/val/starts/task$t.json --task $t --policy $D/packed --envs 5 --max-steps 300 --quiet --out $D/val.jsonl || echo "val task $t failed"
done
$E eval --suite libero-goal --policy $D/packed --trials-per-task 5 --task 0,1,2,3,4,5,6,7,8,9 --envs 8 --max-steps 300 --quiet --out $D/canonical.jsonl > $D/eval.log 2>&1
echo done > $D/eval.done
