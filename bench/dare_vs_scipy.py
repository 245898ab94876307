"""The DARE side by side: swab-common's `solve_dare` and scipy's `solve_discrete_are` on the same systems.

`write DIR RUNS`: writes DIR/dare_input.json: seeded systems with n = 40 states and m = 1 and 3 inputs
(A with spectral radius ~1.2, so the open loop is unstable and the solution is not the Lyapunov one;
Q = I, R = I), row-major, and the number of timed runs, for the Rust example `dare_timing`.
`compare DIR`: reads that and DIR/dare_rust.json (our times and P), times scipy on the same systems and
prints the table with the largest difference between the two P relative to max |P|.
"""
import json
import statistics
import sys
import time

import numpy as np
import scipy
from scipy.linalg import solve_discrete_are


def system(n, m, rho, seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.0, 1.0, (n, n))
    a *= rho / max(abs(np.linalg.eigvals(a)))
    b = rng.uniform(-0.5, 0.5, (n, m))
    return a, b, np.eye(n), np.eye(m)


def write(d, runs):
    cases = []
    for m in (1, 3):
        a, b, q, r = system(40, m, 1.2, 7 + m)
        cases.append({"n": 40, "m": m, "a": a.ravel().tolist(), "b": b.ravel().tolist(),
                      "q": q.ravel().tolist(), "r": r.ravel().tolist()})
    json.dump({"cases": cases, "runs": runs}, open(f"{d}/dare_input.json", "w"))


def compare(d):
    inp = json.load(open(f"{d}/dare_input.json"))
    rust = json.load(open(f"{d}/dare_rust.json"))
    rows = []
    for c, ours in zip(inp["cases"], rust["cases"]):
        n, m = c["n"], c["m"]
        a = np.asarray(c["a"]).reshape(n, n)
        b = np.asarray(c["b"]).reshape(n, m)
        q = np.asarray(c["q"]).reshape(n, n)
        r = np.asarray(c["r"]).reshape(m, m)
        p = solve_discrete_are(a, b, q, r)  # warm-up, and the solution compared
        times = []
        for _ in range(inp["runs"]):
            t0 = time.perf_counter()
            solve_discrete_are(a, b, q, r)
            times.append((time.perf_counter() - t0) * 1e3)
        diff = np.max(np.abs(p - np.asarray(ours["p"]).reshape(n, n))) / np.max(np.abs(p))
        rows.append((n, m, ours, times, diff))
    print("| DARE | swab-common min | median | scipy " + scipy.__version__ + " min | median | ratio of minima | of medians | max |dP| / max |P| |")
    print("|---|---|---|---|---|---|---|---|")
    for n, m, ours, times, diff in rows:
        t = ours["times_ms"]
        print(f"| n = {n}, m = {m} | {min(t):.3f} ms | {statistics.median(t):.3f} ms | {min(times):.3f} ms | "
              f"{statistics.median(times):.3f} ms | {min(times) / min(t):.1f}x | "
              f"{statistics.median(times) / statistics.median(t):.1f}x | {diff:.1e} |")
    for n, m, ours, _, _ in rows:
        print(f"ours, m = {m}: relative residual {ours['relative_residual']:.1e}, "
              f"{ours['doubling_iterations']} doubling steps, {ours['newton_steps']} Newton steps")


if __name__ == "__main__":
    if sys.argv[1] == "write":
        write(sys.argv[2], int(sys.argv[3]))
    else:
        compare(sys.argv[2])
