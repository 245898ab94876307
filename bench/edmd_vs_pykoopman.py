"""Times pykoopman's EDMDc on the data and observables written by the Rust bench, and compares.

Reads <dir>/edmd_data.json (trajectory, RBF centres and width) and <dir>/edmd_rust.json (our fit times
and one-step predictions at probe states). Prints a table (min and median of each side, the ratio of
minima, the less load-sensitive figure on a shared machine, and of medians) and the largest difference
between the two models' one-step predictions.
"""
import json
import statistics
import sys
import time
import warnings

import numpy as np
import pykoopman as pk

# pykoopman 1.2.1 calls np.linalg.lstsq without rcond, which numpy warns about on every fit.
warnings.filterwarnings("ignore", category=FutureWarning)

d = sys.argv[1]
data = json.load(open(f"{d}/edmd_data.json"))
rust = json.load(open(f"{d}/edmd_rust.json"))
n, m = data["n"], data["m"]
x = np.asarray(data["x"]).reshape(-1, n)
u = np.asarray(data["u"]).reshape(-1, m)
k = data["rbf_count"]
centres = np.asarray(data["rbf_centres"]).reshape(k, n).T  # pykoopman wants (n_features, n_centers)
w = data["rbf_width"]


def model():
    # Same 40 observables: [x, degree-2 monomials] + 26 Gaussian RBFs. pykoopman's gauss RBF is
    # exp(-kernel_width^2 r^2), ours exp(-r^2 / w^2): kernel_width = 1 / w.
    obs = pk.observables.Polynomial(degree=2, include_bias=False) + pk.observables.RadialBasisFunction(
        rbf_type="gauss", n_centers=k, centers=centres, kernel_width=1.0 / w, include_state=False
    )
    return pk.Koopman(observables=obs, regressor=pk.regression.EDMDc())


times = []
runs = 15
model().fit(x, u=u)  # warm-up (imports, caches)
for _ in range(runs):
    t0 = time.perf_counter()
    km = model().fit(x, u=u)
    times.append((time.perf_counter() - t0) * 1e3)
py_ms = statistics.median(times)
ours_ms = rust["times_ms"]

stride = rust["probe_stride"]
idx = [i * stride for i in range(len(rust["probe_predictions"]) // n)]
py_pred = np.asarray([km.predict(x[i : i + 1], u=u[i : i + 1])[0] for i in idx])
ours = np.asarray(rust["probe_predictions"]).reshape(-1, n)
truth = x[[i + 1 for i in idx]]
diff = np.max(np.abs(py_pred - ours))

print(f"samples {x.shape[0] - 1}, observables {centres.shape[1] + n + n * (n + 1) // 2}, inputs {m}")
print("| implementation | EDMDc fit min | median | runs | one-step RMSE at probes |")
print("|---|---|---|---|---|")
print(f"| swab-common (Rust, faer) | {min(ours_ms):.3f} ms | {statistics.median(ours_ms):.3f} ms | {len(ours_ms)} | {np.sqrt(np.mean((ours - truth) ** 2)):.3e} |")
print(f"| pykoopman {pk.__version__ if hasattr(pk, '__version__') else ''} EDMDc | {min(times):.3f} ms | {py_ms:.3f} ms | {runs} | {np.sqrt(np.mean((py_pred - truth) ** 2)):.3e} |")
print(f"ratio of minima (pykoopman / ours): {min(times) / min(ours_ms):.1f}x; of medians: {py_ms / statistics.median(ours_ms):.1f}x")
print(f"max |prediction difference| at {len(idx)} probes: {diff:.3e}")
