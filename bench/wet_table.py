#!/usr/bin/env python3
"""The wetness and centroid rows over seeds: OUT/<seed>/metrics.json from `swab-agent experiments` (full suite).

Prints, worst over seeds: the splash (every law: true-force error 0.5 s after a +0.4 splash at 8 N, with the
force estimate and on the FSR alone), the soaked sponge (every law and case: true-force RMSE and mean error,
both ways), the centroid study (both cases, off and on) and the wet-sponge prediction. A seed whose run
failed (no metrics.json) is listed as a miss, never left out.
"""
import json
import os
import sys


def num(x):
    return float("inf") if x is None else x


def main(out):
    runs = {}
    for seed in sorted(os.listdir(out), key=lambda s: (len(s), s)):
        d = os.path.join(out, seed)
        if os.path.isdir(d):
            p = os.path.join(d, "metrics.json")
            runs[seed] = json.load(open(p)) if os.path.exists(p) else None
    failed = [s for s, m in runs.items() if m is None]
    ok = {s: m for s, m in runs.items() if m is not None}
    print(f"seeds: {','.join(runs)}; failed: {','.join(failed) or 'none'}\n")
    print("| law | splash: error after, worst (N) | within 0.1 N on | FSR only: error after, worst (N) |")
    print("|---|---|---|---|")
    laws = [r["controller"] for r in next(iter(ok.values()))["splash"]] if ok else []
    for law in laws:
        rows = [(s, next(r for r in m["splash"] if r["controller"] == law)) for s, m in ok.items()]
        worst = max(rows, key=lambda sr: abs(num(sr[1]["offset_after_n"])))
        raw = max(rows, key=lambda sr: abs(num(sr[1]["fsr_only_offset_after_n"])))
        n_ok = sum(1 for _, r in rows if r["recovered"])
        print(f"| {law} | {num(worst[1]['offset_after_n']):+.3f} (seed {worst[0]}) | {n_ok} of {len(rows)} seeds "
              f"| {num(raw[1]['fsr_only_offset_after_n']):+.3f} (seed {raw[0]}) |")
    print("\n| law | case | soaked: true RMSE, worst (N) | mean error, worst (N) | FSR only: true RMSE, worst (N) "
          "| FSR only: mean error, worst (N) | incomplete (on / FSR only) |")
    print("|---|---|---|---|---|---|---|")
    keys = []
    for m in ok.values():
        for r in m.get("soaked_sponge", []):
            k = (r["controller"], r["reference"], r["frequency_hz"])
            if k not in keys:
                keys.append(k)
    for k in keys:
        rows = [r for m in ok.values() for r in m["soaked_sponge"]
                if (r["controller"], r["reference"], r["frequency_hz"]) == k]
        on = max(num(r["true_rmse_n"]) for r in rows)
        on_mean = max((num(r["mean_error_n"]) for r in rows), key=abs)
        off = max(num(r["fsr_only_true_rmse_n"]) for r in rows)
        off_mean = max((num(r["fsr_only_mean_error_n"]) for r in rows), key=abs)
        inc = (sum(not r["complete"] for r in rows), sum(not r["fsr_only_complete"] for r in rows))
        print(f"| {k[0]} | {k[1]} {k[2]} Hz | {on:.3f} | {on_mean:+.3f} | {off:.3f} | {off_mean:+.3f} | {inc[0]} / {inc[1]} |")
    print("\n| centroid case | run | centroid error (cm), worst | coverage (%), worst | force error, applied (%), worst "
          "| force error, unscaled (%), worst | tracking time (s), worst | incomplete |")
    print("|---|---|---|---|---|---|---|---|")
    for case in ["default", "coverage"]:
        for run in ["standard", "regulated"]:
            rows = []
            for m in ok.values():
                c = m.get("centroid_regulation")
                if c is None:
                    continue
                rows.append(c[run] if case == "default" else c["coverage_case"][run])
            if not rows:
                continue
            # Worst: the largest error and time, the smallest coverage (off: the largest, for the case's "< 90 %").
            cov = min(r["coverage_pct"] for r in rows) if run == "regulated" else max(r["coverage_pct"] for r in rows)
            print(f"| {case} | {run} | {max(r['centroid_error_cm'] for r in rows):.3f} | {cov:.1f} "
                  f"| {max(r['force_error_applied_pct'] for r in rows):.2f} | {max(r['force_error_pct'] for r in rows):.2f} "
                  f"| {max(r['completion_s'] for r in rows):.2f} | {sum(not r['complete'] for r in rows)} |")
    checks = {}
    for m in ok.values():
        for t in m["targets"]:
            if t["target"].startswith("centroid regulation"):
                checks.setdefault(t["target"], []).append(t["pass"])
    print("\n| centroid target | seeds passing |\n|---|---|")
    for t, p in checks.items():
        print(f"| {t} | {sum(p)} of {len(p)} |")
    w = [m["wet_sponge"] for m in ok.values() if m.get("wet_sponge")]
    if w:
        print(f"\nwet-sponge prediction ({w[0]['horizon']} steps): R^2 min {min(x['r2'] for x in w):.3f}, "
              f"MAE max {max(x['mae'] for x in w):.4f} N")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/wet")
