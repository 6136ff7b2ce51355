#!/usr/bin/env bash
# after out/hard's training: pack, canonical (the evaluation set) first, then validation
cd /work/main; source scripts/env.sh
B=/tmp/dart-bin/paravla; E=/tmp/mini-bin/paravla; D=out/hard
while [ ! -d $D/run/final ]; do sleep 20; done
[ -d $D/packed ] || $B pack --policy $D/run/final --out $D/packed --dtype f16 --link third_party --flow-steps 10
for try in 1 2 3; do
  $E eval --suite libero-goal --policy $D/packed --trials-per-task 5 --task 0,1,2,3,4,5,6,7,8,9 --envs 8 --max-steps 300 --quiet --out $D/canonical.jsonl >> $D/eval.log 2>&1 && break
done
for t in 0 1 2 3 4 5 6 7 8 9; do
  $E eval --starts out/long4000/val/starts/task$t.json --task $t --policy $D/packed --envs 5 --max-steps 300 --quiet --out $D/val.jsonl || echo "val task $t failed"
done
echo done > $D/eval.done
