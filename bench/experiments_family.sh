#!/usr/bin/env bash
# The README's multi-seed table: `swab-agent experiments --tracking-only` on every plant of
# experiments/plants/ and every seed, then the worst seed per plant, case and law (bench/family_table.py).
#
#   cargo build --release --bin swab-agent && bench/experiments_family.sh
#
# BIN, OUT, SEEDS, PLANTS and JOBS (parallel runs) override the defaults below.
set -euo pipefail
BIN=${BIN:-./target/release/swab-agent}
OUT=${OUT:-out/family}
SEEDS=${SEEDS:-"1 2 3 4 5 6 7 8 9 10"}
PLANTS=${PLANTS:-$(ls experiments/plants/*.json)}
JOBS=${JOBS:-1}
mkdir -p "$OUT"
runs=()
for plant in $PLANTS; do
  for seed in $SEEDS; do
    runs+=("$plant $seed")
  done
done
run_one() {
  local plant=$1 seed=$2 name
  name=$(basename "$plant" .json)
  mkdir -p "$OUT/$name"
  if "$BIN" experiments --tracking-only --sim-config "$plant" --seed "$seed" --out "$OUT/$name/$seed" \
    >"$OUT/$name/$seed.log" 2>&1; then
    echo "$name seed $seed: done"
  else
    echo "$name seed $seed: FAILED (see $OUT/$name/$seed.log)"
  fi
}
export -f run_one
export BIN OUT
printf '%s\n' "${runs[@]}" | xargs -P "$JOBS" -L 1 bash -c 'run_one $0 $1'
python3 "$(dirname "$0")/family_table.py" "$OUT"
