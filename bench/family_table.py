#!/usr/bin/env python3
"""The worst-seed table over `bench/experiments_family.sh`'s runs: OUT/<plant>/<seed>/metrics.json.

Per plant and tracking case: every law's true-force RMSE at its worst seed, and SA-KLQR's ratio to the best
baseline of the same seed (pid, pid-ff, smc), worst over seeds. Then the mismatch, splash and observables
targets over seeds. A seed whose run failed (no metrics.json) is listed as a miss, never left out.
"""
import json
import os
import sys

LAWS = ["sa-klqr", "pid", "pid-ff", "smc"]


def num(x):
    """metrics.json writes a non-finite float (an incomplete run's RMSE) as null."""
    return float("inf") if x is None else x
BASELINES = ["pid", "pid-ff", "smc"]


def load(out):
    plants = {}
    for plant in sorted(os.listdir(out)):
        d = os.path.join(out, plant)
        if not os.path.isdir(d):
            continue
        seeds = {}
        for seed in sorted(os.listdir(d), key=lambda s: (len(s), s)):
            p = os.path.join(d, seed, "metrics.json")
            if os.path.isdir(os.path.join(d, seed)):
                seeds[seed] = json.load(open(p)) if os.path.exists(p) else None
        plants[plant] = seeds
    return plants


def main(out):
    plants = load(out)
    print("| plant | seeds | case | " + " | ".join(f"{l} worst (N)" for l in LAWS)
          + " | SA-KLQR / best baseline, worst seed | incomplete |")
    print("|---|---|---|" + "---|" * (len(LAWS) + 2))
    for plant, seeds in plants.items():
        failed = [s for s, m in seeds.items() if m is None]
        ok = {s: m for s, m in seeds.items() if m is not None}
        seed_list = ",".join(seeds)
        cases = []
        for m in ok.values():
            for r in m["force_tracking"]:
                c = (r["reference"], r["frequency_hz"])
                if c not in cases:
                    cases.append(c)
        for shape, hz in cases:
            worst = {l: 0.0 for l in LAWS}
            ratio, ratio_seed, incomplete = 0.0, None, 0
            for s, m in ok.items():
                rows = {r["controller"]: r for r in m["force_tracking"]
                        if r["reference"] == shape and r["frequency_hz"] == hz}
                for l in LAWS:
                    r = rows.get(l)
                    if r is None or not r["complete"]:
                        incomplete += l == "sa-klqr"
                        worst[l] = float("inf")
                        continue
                    worst[l] = max(worst[l], num(r["true_rmse_n"]))
                k = rows.get("sa-klqr")
                base = [num(rows[b]["true_rmse_n"]) for b in BASELINES if b in rows and rows[b]["complete"]]
                if k and base:
                    q = num(k["true_rmse_n"]) / min(base) if k["complete"] else float("inf")
                    if q > ratio:
                        ratio, ratio_seed = q, s
            cells = " | ".join(f"{worst[l]:.3f}" for l in LAWS)
            print(f"| {plant} | {seed_list} | {shape} {hz} Hz | {cells} | {ratio:.2f}x (seed {ratio_seed}) "
                  f"| {incomplete}{' + failed runs ' + ','.join(failed) if failed else ''} |")
    print()
    print("| plant | mismatch: SA-KLQR worst ratio to nominal | mismatch incomplete (SA-KLQR) "
          "| splash: SA-KLQR worst error after (N) | splash: best law's worst (N) "
          "| observables R^2 spread, min over seeds | combined best on |")
    print("|---|---|---|---|---|---|---|")
    for plant, seeds in plants.items():
        ok = [m for m in seeds.values() if m is not None]
        if not ok:
            continue
        k_rows = [r for m in ok for r in m.get("robustness", []) if r["controller"] == "sa-klqr"]
        mis = max((num(r["ratio"]) for r in k_rows), default=float("nan"))
        inc = sum(not r["complete"] for r in k_rows)
        def splash_worst(law):
            v = [abs(num(r["offset_after_n"])) for m in ok for r in m.get("splash", []) if r["controller"] == law]
            return max(v) if v else float("nan")
        best_splash = min(splash_worst(l) for l in BASELINES)
        spreads, best_count = [], 0
        for m in ok:
            r2 = {r["method"]: r["r2"] for r in m["observables"] if r["r2"] is not None}
            spreads.append(max(r2.values()) - min(r2.values()))
            best_count += max(r2, key=r2.get) == "combined"
        print(f"| {plant} | {mis:.2f}x | {inc} of {len(k_rows)} | {splash_worst('sa-klqr'):.3f} | {best_splash:.3f} "
              f"| {min(spreads):.4f} | {best_count} of {len(ok)} seeds |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/family")
