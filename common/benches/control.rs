//! Criterion benchmarks for common::control: the DARE at n = 40 (target < 2 ms), one SA-KLQR step at
//! n = 40 with 16 regions (target p99 < 5 us) on two named inputs, `unsaturated` (small lifted states on the
//! reference: the law's output lies inside the rate and saturation limits) and `saturated` (y = 5 against
//! r = 6: the integrator drives every step into a limit, the anti-windup path), and the same step with the
//! constrained reference preview (15-step horizon, a box QP per step; target p99.9 well inside the 2 ms
//! control period, ratio to the static step printed). Criterion reports means, so each step's per-call
//! distribution over 1e5 steps is also measured and printed (p50 / p99 / max), with the fraction of steps
//! that clamped, which is what names the inputs.
use criterion::{criterion_group, criterion_main, Criterion};
use faer::Mat;
use nalgebra::UnitQuaternion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Instant;
use swab_common::control::{
    design_preview, solve_dare, DareOptions, Obs, RegionSpec, SaKlqr, SaKlqrBuilder, SaKlqrConfig,
    TrackingWeights,
};

fn system(n: usize, m: usize, rho: f64, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = rho / (n as f64).sqrt();
    let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
    let b = Mat::<f64>::from_fn(n, m, |_, _| rng.random::<f64>() - 0.5);
    let c = Mat::<f64>::from_fn(1, n, |_, _| rng.random::<f64>() - 0.5);
    (a, b, c)
}

fn weights(n: usize, m: usize) -> TrackingWeights {
    TrackingWeights { q: Mat::identity(n, n), q_integral: Mat::identity(1, 1), r: Mat::identity(m, m) }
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
            weights: weights(n, m),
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

/// Seeded lifted states (scaled by `z_scale`) and a slowly moving schedule that visits many regions, cycled
/// by step index, with a constant output y and reference r.
struct Inputs {
    zs: Vec<Vec<f64>>,
    scheds: Vec<[f64; 3]>,
    y: [f64; 1],
    r: [f64; 1],
}

impl Inputs {
    fn new(n: usize, z_scale: f64, y: f64, r: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let zs = (0..64).map(|_| (0..n).map(|_| z_scale * (rng.random::<f64>() - 0.5)).collect()).collect();
        let scheds = (0..1024)
            .map(|k| {
                let t = k as f64 * 0.01;
                [0.5 + 0.5 * (0.7 * t).sin(), 0.5 + 0.5 * (1.3 * t).cos(), 0.0]
            })
            .collect();
        Self { zs, scheds, y: [y], r: [r] }
    }

    /// Every step clamps: the tracking error of 1 winds the integrator into the limits.
    fn saturated(n: usize) -> Self {
        Self::new(n, 1.0, 5.0, 6.0)
    }

    /// No step clamps: on the reference (no integration) with lifted states small enough that -K z stays
    /// inside the rate window and the limits.
    fn unsaturated(n: usize) -> Self {
        Self::new(n, 1e-4, 0.0, 0.0)
    }

    fn obs(&self, k: usize) -> Obs<'_> {
        Obs {
            z: &self.zs[k % 64],
            y: &self.y,
            r: &self.r,
            schedule: &self.scheds[k % 1024],
            orientation: UnitQuaternion::identity(),
        }
    }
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
    for (name, inputs) in [("unsaturated", Inputs::unsaturated(n)), ("saturated", Inputs::saturated(n))] {
        let mut ctl = controller(n, m, 16);
        let mut cmd = ctl.new_cmd();
        let mut k = 0usize;
        c.bench_function(&format!("saklqr_step_n40_r16_{name}"), |bench| {
            bench.iter(|| {
                k = k.wrapping_add(1);
                let obs = inputs.obs(k);
                ctl.step(black_box(&obs), &mut cmd).unwrap();
            })
        });
        let mut ctl = controller(n, m, 16);
        let clamped = (0..10_000)
            .filter(|&k| {
                ctl.step(&inputs.obs(k), &mut cmd).unwrap();
                cmd.saturated
            })
            .count();
        let (p50, p99, p999, max) = distribution(&mut ctl, &inputs, false);
        println!(
            "saklqr step n=40 m=2 regions=16, {name} input ({clamped} of 1e4 steps clamped), over 1e5 steps: \
             p50 {p50} ns, p99 {p99} ns, p99.9 {p999} ns, max {max} ns"
        );
    }
}

/// The same controller with a 15-step constrained preview, stepped along a moving reference whose bounds
/// bind part of the time; prints its distribution beside the static step's, measured in this run.
fn bench_preview_step(c: &mut Criterion) {
    let (n, m, regions, horizon) = (40, 2, 16, 15);
    let mut stat = controller(n, m, regions);
    let mut ctl = controller(n, m, regions);
    let designs: Vec<_> = (0..regions)
        .map(|i| {
            let (a, b, cc) = system(n, m, 0.9, 100 + i as u64);
            design_preview(
                a.as_ref(),
                b.as_ref(),
                cc.as_ref(),
                &weights(n, m),
                &ctl.region_gains()[i],
                horizon,
            )
            .expect("preview design")
        })
        .collect();
    ctl.set_preview(&designs, 40).expect("preview");
    let mut cmd = ctl.new_cmd();
    let inputs = Inputs::saturated(n);
    let future: Vec<f64> = (1..=horizon).map(|j| 6.0 + (0.05 * j as f64).sin()).collect();
    let mut k = 0usize;
    c.bench_function("saklqr_preview_step_n40_r16_h15", |bench| {
        bench.iter(|| {
            k = k.wrapping_add(1);
            let obs = inputs.obs(k);
            ctl.step_with_preview(black_box(&obs), &future, &mut cmd).unwrap();
        })
    });
    let (s50, s99, s999, smax) = distribution(&mut stat, &inputs, false);
    let (p50, p99, p999, pmax) = distribution(&mut ctl, &inputs, true);
    println!("one step, n=40 m=2 regions=16, 1e5 steps each, same run (ns):");
    println!("| law | p50 | p99 | p99.9 | max |\n|---|---|---|---|---|");
    println!("| static | {s50} | {s99} | {s999} | {smax} |");
    println!("| preview h=15 | {p50} | {p99} | {p999} | {pmax} |");
    println!(
        "| ratio | {:.1}x | {:.1}x | {:.1}x | {:.1}x |",
        p50 as f64 / s50.max(1) as f64,
        p99 as f64 / s99.max(1) as f64,
        p999 as f64 / s999.max(1) as f64,
        pmax as f64 / smax.max(1) as f64
    );
    let (mut iters, mut capped, mut active) = (0usize, 0usize, 0usize);
    for k in 0..10_000 {
        let obs = inputs.obs(k);
        ctl.step_with_preview(&obs, &future, &mut cmd).unwrap();
        let q = ctl.last_qp().expect("preview");
        iters += q.iterations;
        capped += (!q.converged) as usize;
        active += (q.active > 0) as usize;
    }
    println!(
        "preview QP over 1e4 steps: {:.2} active-set iterations per step, {capped} steps at the iteration cap, \
         bounds active in {active}",
        iters as f64 / 1e4
    );
}

/// p50 / p99 / p99.9 / max of one step over 1e5 steps (each sample times one step; the Instant overhead of
/// ~20-40 ns is included).
fn distribution(ctl: &mut SaKlqr, inputs: &Inputs, preview: bool) -> (u64, u64, u64, u64) {
    let mut cmd = ctl.new_cmd();
    let future: Vec<f64> = (1..=ctl.preview_horizon()).map(|j| 6.0 + (0.05 * j as f64).sin()).collect();
    let steps = 100_000;
    let mut ns = Vec::with_capacity(steps);
    for k in 0..steps {
        let obs = inputs.obs(k);
        let t0 = Instant::now();
        if preview {
            ctl.step_with_preview(black_box(&obs), &future, &mut cmd).unwrap();
        } else {
            ctl.step(black_box(&obs), &mut cmd).unwrap();
        }
        ns.push(t0.elapsed().as_nanos() as u64);
    }
    ns.sort_unstable();
    let pct = |p: f64| ns[((steps as f64 * p) as usize).min(steps - 1)];
    (pct(0.50), pct(0.99), pct(0.999), ns[steps - 1])
}

criterion_group!(benches, bench_dare, bench_step, bench_preview_step);
criterion_main!(benches);
