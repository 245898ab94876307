"""FuzzyEn side by side: swab-common's batch `fuzzy_entropy` and EntropyHub's `FuzzEn` on one series.

`write DIR N RUNS`: writes DIR/fuzzyen_input.json (a seeded centroid-error-like series in mm, m, n, the
absolute r = 0.2 x sample SD, the number of timed runs) for the Rust example `fuzzyen_timing`.
`compare DIR`: reads that and DIR/fuzzyen_rust.json (our value and per-run times), times EntropyHub's FuzzEn
with the default exponential membership exp(-d^n / r) on the same series and parameters, and prints the
table. EntropyHub's r is absolute (r[0] divides d^n), so both sides get the same r.
"""
import json
import statistics
import sys
import time
from importlib.metadata import version

import numpy as np


def write(d, n, runs):
    rng = np.random.default_rng(20)
    k = np.arange(n)
    series = 2.0 + np.sin(0.01 * k) + 0.3 * rng.random(n)  # mm, as the controller feeds it
    r = 0.2 * np.std(series, ddof=1)
    json.dump({"series": series.tolist(), "m": 2, "n": 2.0, "r": r, "runs": runs}, open(f"{d}/fuzzyen_input.json", "w"))


def compare(d):
    import EntropyHub as eh

    inp = json.load(open(f"{d}/fuzzyen_input.json"))
    rust = json.load(open(f"{d}/fuzzyen_rust.json"))
    sig = np.asarray(inp["series"])
    m, n, r, runs = inp["m"], inp["n"], inp["r"], inp["runs"]
    value = None
    eh.FuzzEn(sig, m=m, r=(r, n))  # warm-up
    times = []
    for _ in range(max(runs // 2, 5)):
        t0 = time.perf_counter()
        fuzz, _, _ = eh.FuzzEn(sig, m=m, r=(r, n))
        times.append((time.perf_counter() - t0) * 1e3)
        value = fuzz[m - 1]
    ours = rust["times_ms"]
    print(f"FuzzyEn, N = {len(sig)}, m = {m}, n = {n}, r = 0.2 SD = {r:.6f} (absolute, both sides)")
    print("| implementation | min | median | runs | FuzzyEn |")
    print("|---|---|---|---|---|")
    print(f"| swab-common fuzzy_entropy | {min(ours):.3f} ms | {statistics.median(ours):.3f} ms | {len(ours)} | {rust['value']:.15f} |")
    print(f"| EntropyHub {version('EntropyHub')} FuzzEn | {min(times):.3f} ms | {statistics.median(times):.3f} ms | {len(times)} | {value:.15f} |")
    print(f"ratio of minima (EntropyHub / ours): {min(times) / min(ours):.1f}x; "
          f"of medians: {statistics.median(times) / statistics.median(ours):.1f}x")
    print(f"|difference| {abs(value - rust['value']):.2e} (relative {abs(value - rust['value']) / abs(value):.2e})")
    print(f"our sliding form, window {rust['sliding_window']}: {rust['sliding_push_ns_min']:.0f} ns a sample "
          f"(min over {rust['sliding_pushes']} pushes in blocks), median {rust['sliding_push_ns_median']:.0f} ns")


if __name__ == "__main__":
    if sys.argv[1] == "write":
        write(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    else:
        compare(sys.argv[2])
