#!/usr/bin/env bash
# The README's wetness and centroid rows over seeds: the full `swab-agent experiments` suite on one plant
# for every seed, then the worst seed per row (bench/wet_table.py).
#
#   cargo build --release -p swab-agent --bin swab-agent && bench/wet_seeds.sh
#
# BIN, OUT, SEEDS, PLANT and JOBS (parallel runs) override the defaults below.
set -euo pipefail
BIN=${BIN:-./target/release/swab-agent}
OUT=${OUT:-out/wet}
SEEDS=${SEEDS:-"1 2 3 4 5 6 7 8 9 10"}
PLANT=${PLANT:-experiments/plants/nominal.json}
JOBS=${JOBS:-1}
mkdir -p "$OUT"
run_one() {
  local seed=$1
  mkdir -p "$OUT/$seed"
  if "$BIN" experiments --sim-config "$PLANT" --seed "$seed" --out "$OUT/$seed" >"$OUT/$seed.log" 2>&1; then
    echo "seed $seed: done"
  else
    echo "seed $seed: FAILED (see $OUT/$seed.log)"
  fi
}
export -f run_one
export BIN OUT PLANT
printf '%s\n' $SEEDS | xargs -P "$JOBS" -L 1 bash -c 'run_one $0'
python3 "$(dirname "$0")/wet_table.py" "$OUT"
