#!/usr/bin/env bash
# Our DARE solver against scipy.linalg.solve_discrete_are on the same systems (n = 40, m = 1 and m = 3).
# Usage: bench/dare_vs_scipy.sh [runs]   (from anywhere; release build, ~1 minute)
# The Python side writes the systems, the Rust example times `solve_dare` on them, the Python side times
# scipy and prints the table (min and median of each, ratio of minima, the largest difference in P).
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-30}
target=${CARGO_TARGET_DIR:-target}
venv=$target/peers-venv
out=$target/dare-vs-scipy
mkdir -p "$out"
if ! "$venv/bin/python" -c 'import scipy' 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q scipy
fi
"$venv/bin/python" bench/dare_vs_scipy.py write "$out" "$runs"
cargo run --release -q -p swab-common --example dare_timing -- "$out"
"$venv/bin/python" bench/dare_vs_scipy.py compare "$out"
