#!/usr/bin/env bash
# A full LIBERO-Para run (4,092 episodes, the noop policy with a short budget, so it is the
# runner, the results file and resume that are exercised) killed with SIGKILL at ten random
# points and resumed each time, against an uninterrupted run of the same command: the resumed
# file must end with exactly 4,092 records (one line each, no duplicates, no torn line), the
# same outcomes and steps per episode, and the same identity sidecar. Prints a summary; exits
# non-zero on any difference. Usage: scripts/kill_resume_check.sh [KILLS] [SEED]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
KILLS=${1:-10}
SEED=${2:-1}
BIN=${PARAVLA_BIN:-target/release/paravla}
[ -x "$BIN" ] || cargo build --release --locked
D=$(mktemp -d)
trap 'rm -rf "$D"' EXIT
python3 - "$BIN" "$D" "$KILLS" "$SEED" <<'PY'
import json, os, random, signal, subprocess, sys, time
bin_, d, kills, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
args = [bin_, "eval", "--suite", "libero-para", "--policy", "noop", "--max-steps", "3",
        "--wait-steps", "2", "--envs", "8", "--quiet"]
t0 = time.time()
subprocess.run(args + ["--out", f"{d}/ref.jsonl"], check=True, stderr=subprocess.DEVNULL)
full = time.time() - t0
print(f"uninterrupted: {full:.1f} s")
rng = random.Random(seed)
out = f"{d}/run.jsonl"
def lines():
    try:
        return open(out).read().count("\n")
    except FileNotFoundError:
        return 0
for k in range(kills):
    p = subprocess.Popen(args + ["--out", out], stderr=subprocess.DEVNULL)
    # a random point of the run: after a random number of further records, plus a random
    # fraction of a record's time (so kills land mid-line too)
    target = lines() + rng.randint(1, 2 * 4092 // (kills + 2))
    while lines() < target and p.poll() is None:
        time.sleep(0.001)
    time.sleep(rng.uniform(0, 0.01))
    p.send_signal(signal.SIGKILL)
    p.wait()
    text = open(out).read()
    print(f"kill {k + 1}: {lines()} records on disk" + ("" if text.endswith("\n") else ", a torn last line"))
subprocess.run(args + ["--out", out], check=True, stderr=subprocess.DEVNULL)
def records(path):
    text = open(path).read()
    assert text.endswith("\n"), f"{path}: torn last line"
    return [json.loads(l) for l in text.splitlines()]
ref, run = records(f"{d}/ref.jsonl"), records(out)
keys = [r["episode_key"] for r in run]
problems = []
if len(run) != 4092:
    problems.append(f"{len(run)} records, not 4092")
if len(set(keys)) != len(keys):
    problems.append(f"{len(keys) - len(set(keys))} duplicate records")
by = {r["episode_key"]: r for r in ref}
diff = [r["episode_key"] for r in run
        if (r["success"], r["steps"], r["seed"], r["status"]) !=
           (by[r["episode_key"]]["success"], by[r["episode_key"]]["steps"],
            by[r["episode_key"]]["seed"], by[r["episode_key"]]["status"])]
if diff:
    problems.append(f"{len(diff)} episodes differ from the uninterrupted run, e.g. {diff[:3]}")
if json.load(open(out + ".meta.json")) != json.load(open(f"{d}/ref.jsonl.meta.json")):
    problems.append("identity sidecars differ")
print(f"resumed after {kills} kills: {len(run)} records, {len(set(keys))} episodes, "
      f"{sum(r['success'] for r in run)} successes (uninterrupted: {sum(r['success'] for r in ref)})")
if problems:
    sys.exit("FAILED: " + "; ".join(problems))
print("identical outcomes, no duplicates, no record of another configuration")
PY
