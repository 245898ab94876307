#!/usr/bin/env bash
# Our EDMDc fit against pykoopman's on the same data and the same 40 observables.
# Usage: bench/edmd_vs_pykoopman.sh   (from the repository root; release build, ~1-2 minutes)
# 5,000 samples by default (SWAB_KOOPMAN_SAMPLES=N for another size); prints min and median of each side
# and the ratio of minima.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/pyk-venv
out=target/edmd-vs-pykoopman
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q pykoopman
fi
# The criterion bench binary, in export mode, writes the data and times our fit.
SWAB_KOOPMAN_EXPORT="$PWD/$out" cargo bench -p swab-common --bench koopman
"$venv/bin/python" bench/edmd_vs_pykoopman.py "$out"
