//! Criterion benchmarks for common::control: the DARE at n = 40 (target < 2 ms) and one SA-KLQR step at
//! n = 40 with 16 regions (target p99 < 5 us). Criterion reports means, so the step's per-call distribution
//! over 1e5 steps is also measured and printed (p50 / p99 / max).
use criterion::{criterion_group, criterion_main, Criterion};
use faer::Mat;
use nalgebra::UnitQuaternion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Instant;
use swab_common::control::{
    solve_dare, DareOptions, Obs, RegionSpec, SaKlqr, SaKlqrBuilder, SaKlqrConfig, TrackingWeights,
};

fn system(n: usize, m: usize, rho: f64, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = rho / (n as f64).sqrt();
    let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
    let b = Mat::<f64>::from_fn(n, m, |_, _| rng.random::<f64>() - 0.5);
    let c = Mat::<f64>::from_fn(1, n, |_, _| rng.random::<f64>() - 0.5);
    (a, b, c)
}

fn controller(n: usize, m: usize, regions: usize) -> SaKlqr {
    let mut builder = SaKlqrBuilder::new();
    for i in 0..regions {
        let (a, b, c) = system(n, m, 0.9, 100 + i as u64);
        builder.add_region(RegionSpec {
            centre: vec![(i % 4) as f64 / 3.0, (i / 4) as f64 / 3.0, 0.0],
            a,
            b,
            c,
            z0: vec![0.0; n],
            u0: vec![0.0; m],
            weights: TrackingWeights {
                q: Mat::identity(n, n),
                q_integral: Mat::identity(1, 1),
                r: Mat::identity(m, m),
            },
        });
    }
    let cfg = SaKlqrConfig {
        scheduling_scale: vec![1.0; 3],
        u_min: vec![-0.02, -0.001],
        u_max: vec![0.02, 0.001],
        du_max: vec![0.005, 0.0005],
        beta_min: 0.05,
        beta_max: 0.5,
        switch_ramp_steps: 25,
        roll_input: Some(0),
        roll_axis: SaKlqrConfig::TOOL_Y,
    };
    builder.build(cfg, &DareOptions::default()).expect("design")
}

fn bench_dare(c: &mut Criterion) {
    let (a, b, _) = system(40, 2, 1.2, 7);
    let q = Mat::<f64>::identity(40, 40);
    let r = Mat::<f64>::identity(2, 2);
    let opts = DareOptions::default();
    let sol = solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &opts).unwrap();
    println!(
        "dare n=40 m=2: residual {:.2e}, rho {:.4}, doubling {}, newton {}",
        sol.relative_residual, sol.spectral_radius, sol.doubling_iterations, sol.newton_steps
    );
    c.bench_function("dare_n40_m2", |bench| {
        bench.iter(|| solve_dare(black_box(a.as_ref()), b.as_ref(), q.as_ref(), r.as_ref(), &opts).unwrap())
    });
}

fn bench_step(c: &mut Criterion) {
    let (n, m) = (40, 2);
    let mut ctl = controller(n, m, 16);
    let mut cmd = ctl.new_cmd();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let zs: Vec<Vec<f64>> = (0..64).map(|_| (0..n).map(|_| rng.random::<f64>() - 0.5).collect()).collect();
    let scheds: Vec<[f64; 3]> = (0..1024)
        .map(|k| {
            let t = k as f64 * 0.01;
            [0.5 + 0.5 * (0.7 * t).sin(), 0.5 + 0.5 * (1.3 * t).cos(), 0.0]
        })
        .collect();
    let mut k = 0usize;
    c.bench_function("saklqr_step_n40_r16", |bench| {
        bench.iter(|| {
            k = k.wrapping_add(1);
            let obs = Obs {
                z: &zs[k % 64],
                y: &[5.0],
                r: &[6.0],
                schedule: &scheds[k % 1024],
                orientation: UnitQuaternion::identity(),
            };
            ctl.step(black_box(&obs), &mut cmd).unwrap();
        })
    });
    // Per-step distribution (each sample times one step; Instant overhead ~20-40 ns is included).
    let steps = 100_000;
    let mut ns = Vec::with_capacity(steps);
    for k in 0..steps {
        let obs = Obs {
            z: &zs[k % 64],
            y: &[5.0],
            r: &[6.0],
            schedule: &scheds[k % 1024],
            orientation: UnitQuaternion::identity(),
        };
        let t0 = Instant::now();
        ctl.step(black_box(&obs), &mut cmd).unwrap();
        ns.push(t0.elapsed().as_nanos() as u64);
    }
    ns.sort_unstable();
    let pct = |p: f64| ns[((steps as f64 * p) as usize).min(steps - 1)];
    println!(
        "saklqr step n=40 m=2 regions=16 over {steps} steps: p50 {} ns, p99 {} ns, p99.9 {} ns, max {} ns",
        pct(0.50),
        pct(0.99),
        pct(0.999),
        ns[steps - 1]
    );
}

criterion_group!(benches, bench_dare, bench_step);
criterion_main!(benches);
