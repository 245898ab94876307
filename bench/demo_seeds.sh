#!/usr/bin/env bash
# `swabctl demo --json --seed N` over several seeds: per seed, the swabs complete, the cells faulted at
# the end, the rollouts (promoted / rolled back), the best promoted canary's force RMSE against its fleet
# baseline, and the mean force RMSE round by round (batch change included).
# Usage: bench/demo_seeds.sh [first_seed] [last_seed]   (from anywhere; release build, ~2 minutes per seed)
set -euo pipefail
cd "$(dirname "$0")/.."
first=${1:-1}
last=${2:-10}
target=${CARGO_TARGET_DIR:-target}
out=$target/demo-seeds
mkdir -p "$out"
cargo build --release -q --bin swabctl
for seed in $(seq "$first" "$last"); do
    "$target/release/swabctl" demo --json --seed "$seed" --dir "$out/run" > "$out/seed-$seed.json" 2> "$out/seed-$seed.log"
done
python3 - "$out" "$first" "$last" <<'PY'
import json, sys
out, first, last = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
print(f"{'seed':>4} {'complete':>9} {'faulted':>7} {'promoted':>8} {'rolled back':>11} {'best canary vs baseline':>24}  mean force RMSE by round (N)")
for seed in range(first, last + 1):
    d = json.load(open(f"{out}/seed-{seed}.json"))
    results = [r for rd in d["rounds"] for r in rd["results"] if not r["superseded"]]
    complete = sum(1 for r in results if r["report"]["outcome"]["outcome"] == "complete")
    faulted = sum(1 for c in d["status"]["cells"] if (c.get("last_status") or {}).get("state", {}).get("state") == "faulted")
    ro = d["status"]["rollouts"]
    promoted = [r for r in ro if r["state"] == "promoted"]
    rolled = sum(1 for r in ro if r["state"] == "rolled_back")
    gains = [(r["canary_rmse_n"] / r["baseline_rmse_n"] - 1.0) for r in promoted if r["canary_rmse_n"] and r["baseline_rmse_n"]]
    best = f"{100 * min(gains):+.1f} %" if gains else "-"
    curve = " ".join(f"{rd['mean_force_rmse_n']:.3f}{'*' if rd['new_batch'] else ''}" if rd["mean_force_rmse_n"] else "-" for rd in d["rounds"])
    print(f"{seed:>4} {complete:>4}/{len(results):<4} {faulted:>7} {len(promoted):>8} {rolled:>11} {best:>24}  {curve}")
print("(* = the new sponge batch; best canary vs baseline: the promoted canary's mean force RMSE against the fleet's)")
PY
