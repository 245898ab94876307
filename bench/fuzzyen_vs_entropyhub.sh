#!/usr/bin/env bash
# Our batch FuzzyEn against EntropyHub's FuzzEn on the same series (N = 2000, m = 2, n = 2, r = 0.2 SD).
# Usage: bench/fuzzyen_vs_entropyhub.sh [runs]   (from anywhere; release build, ~1-2 minutes)
# The Python side writes the series, the Rust example times our batch form on it, the Python side times
# EntropyHub and prints the table (min and median of each, ratio of minima, the two values).
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-20}
target=${CARGO_TARGET_DIR:-target}
venv=$target/peers-venv
out=$target/fuzzyen-vs-entropyhub
mkdir -p "$out"
if ! "$venv/bin/python" -c 'import EntropyHub' 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q EntropyHub
fi
"$venv/bin/python" bench/fuzzyen_vs_entropyhub.py write "$out" 2000 "$runs"
cargo run --release -q -p swab-common --example fuzzyen_timing -- "$out"
"$venv/bin/python" bench/fuzzyen_vs_entropyhub.py compare "$out"
