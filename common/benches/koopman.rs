//! Criterion benchmarks for common::koopman.
//!
//! - `edmd_fit/100k_samples_40_observables`: lift + accumulate + solve of a 100,000-sample trajectory with a
//!   40-observable lifting `[x (4), degree-2 monomials (10), 26 Gaussian RBFs]` and one input (target < 150 ms).
//! - `lift_into/40_observables`: one lifting as the 500 Hz loop does it.
//! - `merge/p41`: adding another cell's statistics.
//!
//! With `SWAB_KOOPMAN_EXPORT=<dir>` the binary instead writes the data of a shorter run (5,000 samples, the
//! issue's comparison size; `SWAB_KOOPMAN_SAMPLES` overrides) and its lifting to `<dir>/edmd_data.json`, times
//! our fit (every run's time) and writes `<dir>/edmd_rust.json`, for `bench/edmd_vs_pykoopman.sh`.
use criterion::{criterion_group, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Instant;
use swab_common::koopman::*;

const N: usize = 4;
const M: usize = 1;
const SAMPLES: usize = 100_000;

/// A smooth nonlinear 4-state, 1-input system under a seeded random input (T states, T - 1 inputs).
fn trajectory(t: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = [0.1, -0.2, 0.3, 0.0];
    let mut xs = Vec::with_capacity(t * N);
    let mut us = Vec::with_capacity((t - 1) * M);
    xs.extend_from_slice(&x);
    let mut slow = 0.0;
    for _ in 1..t {
        slow = 0.98 * slow + 0.02 * rng.random_range(-1.0..1.0);
        let u: f64 = 5.0 * slow + 0.5 * rng.random_range(-1.0..1.0);
        x = [
            0.95 * x[0] + 0.05 * x[1] + 0.1 * u,
            0.9 * x[1] - 0.1 * x[0].sin() + 0.05 * x[2] * x[2],
            0.85 * x[2] + 0.1 * x[3].tanh() + 0.05 * u,
            0.8 * x[3] + 0.1 * x[0] * x[1],
        ];
        us.push(u);
        xs.extend_from_slice(&x);
    }
    (xs, us)
}

/// `[x, degree-2 monomials, 26 RBFs placed by seeded k-means++ on a 5,000-state subset]` = 40 observables.
fn lifting(x: &[f64]) -> LiftingSpec {
    let rbf = ObservableSpec::rbf_from_data(
        &x[..5000 * N],
        N,
        26,
        Placement::KMeansPlusPlus { iters: 25 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        42,
    )
    .expect("rbf placement");
    LiftingSpec::combined_control(N, None, rbf)
}

fn opts() -> FitOptions {
    // The truncated pseudo-inverse, as pykoopman's EDMDc uses (RBF Grams are often beyond cond 1e12).
    FitOptions { allow_rank_deficient: true, ..FitOptions::default() }
}

fn fit_once(spec: &LiftingSpec, x: &[f64], u: &[f64]) -> KoopmanModel {
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec.clone(), M)).expect("config");
    acc.push_trajectory(x, u, None).expect("data");
    acc.fit(&opts()).expect("fit")
}

fn bench_edmd(c: &mut Criterion) {
    let (x, u) = trajectory(SAMPLES + 1, 1);
    let spec = lifting(&x);
    assert_eq!(Lifting::new(spec.clone()).unwrap().dim(), 40);
    let mut g = c.benchmark_group("edmd_fit");
    g.sample_size(20);
    g.bench_function("100k_samples_40_observables", |b| b.iter(|| black_box(fit_once(&spec, &x, &u))));
    g.finish();

    let lift = Lifting::new(spec.clone()).unwrap();
    let mut out = vec![0.0; lift.dim()];
    c.bench_function("lift_into/40_observables", |b| {
        b.iter(|| lift.lift_into(black_box(&x[..N]), black_box(&mut out)))
    });

    let mut a1 = EdmdAccumulator::new(EdmdConfig::new(spec.clone(), M)).unwrap();
    a1.push_trajectory(&x[..1001 * N], &u[..1000], None).unwrap();
    let a2 = a1.clone();
    c.bench_function("merge/p41", |b| b.iter(|| a1.merge(black_box(&a2)).unwrap()));
}

fn export(dir: &str) {
    let samples = std::env::var("SWAB_KOOPMAN_SAMPLES").ok().and_then(|v| v.parse().ok()).unwrap_or(5000);
    let (x, u) = trajectory(samples + 1, 1);
    let spec = lifting(&x);
    let Some(ObservableSpec::Rbf { centres, widths }) = spec.observables.get(2).cloned() else {
        unreachable!()
    };
    let data = serde_json::json!({
        "n": N, "m": M, "x": x, "u": u,
        "rbf_centres": centres.data, "rbf_count": centres.rows, "rbf_width": widths[0],
    });
    std::fs::create_dir_all(dir).expect("export dir");
    std::fs::write(format!("{dir}/edmd_data.json"), data.to_string()).expect("write data");
    let mut times = Vec::new();
    let mut model = fit_once(&spec, &x, &u);
    for _ in 0..40 {
        let t0 = Instant::now();
        model = black_box(fit_once(&spec, &x, &u));
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let all_ms = times.clone();
    times.sort_by(f64::total_cmp);
    // One-step predictions at 100 probe states spread over the run, to check both fits agree.
    let stride = samples / 100;
    let probes: Vec<f64> = (0..100)
        .flat_map(|k| {
            model.predict(&x[k * stride * N..k * stride * N + N], &u[k * stride..k * stride + 1]).unwrap()
        })
        .collect();
    let out = serde_json::json!({
        "median_ms": times[times.len() / 2], "min_ms": times[0], "runs": times.len(), "times_ms": all_ms,
        "rank": model.report().rank, "dim": model.report().dim, "condition": model.report().condition,
        "probe_stride": stride, "probe_predictions": probes,
    });
    std::fs::write(format!("{dir}/edmd_rust.json"), out.to_string()).expect("write result");
    println!(
        "rust EDMDc fit, {samples} samples: min {:.3} ms, median {:.3} ms over {} runs",
        times[0],
        times[times.len() / 2],
        times.len()
    );
}

criterion_group!(benches, bench_edmd);

fn main() {
    if let Ok(dir) = std::env::var("SWAB_KOOPMAN_EXPORT") {
        export(&dir);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
