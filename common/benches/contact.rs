//! Criterion benchmarks for common::contact and common::plan.
//!
//! - `fuzzy_en/batch_n2000`: batch FuzzyEn of 2000 samples (m = 2, r = 0.2 SD, n = 2).
//! - `fuzzy_en/sliding_push_w256`: one sample into the full 256-sample sliding window (target < 20 us): the
//!   sliding form's per-sample cost on the 500 Hz path; its p50 / p99 / max over 1e5 pushes is printed too.
//! - `coverage/*_47500`: a 95 s swab at 500 Hz rasterised on the 1 mm grid, plus the report (< 20 ms).
//! - `centroid/pad_16x16`, `regulation/step`, `plan/build_default`, `plan/sample_500hz`.
use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Instant;
use swab_common::contact::{
    centroid_pad, fuzzy_entropy, Contact, CoverageGrid, FuzzyEnParams, GridSpec, PadFrame, RectFootprint,
    RegulationInput, Regulator, RegulatorConfig, SlidingFuzzyEn, Tolerance,
};
use swab_common::plan::{ZigzagPlan, ZigzagSpec};

const SWAB_TICKS: usize = 47_500; // 95 s at 500 Hz

fn d_series(n: usize) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    (0..n)
        .map(|k| 2.0 + (k as f64 * 0.01).sin() + 0.3 * rng.random::<f64>()) // mm
        .collect()
}

fn fuzzy(c: &mut Criterion) {
    let mut g = c.benchmark_group("fuzzy_en");
    let series = d_series(2000);
    let params = FuzzyEnParams::default();
    g.bench_function("batch_n2000", |b| b.iter(|| fuzzy_entropy(black_box(&series), &params).unwrap()));
    let r = params.resolve_r(&series[..256]).unwrap();
    let abs = FuzzyEnParams { r: Tolerance::Absolute(r), ..params };
    let mut sliding = SlidingFuzzyEn::new(256, &abs).unwrap();
    for &v in &series[..256] {
        sliding.push(v).unwrap();
    }
    let mut k = 256;
    g.bench_function("sliding_push_w256", |b| {
        b.iter(|| {
            k = (k + 1) % series.len();
            sliding.push(black_box(series[k])).unwrap()
        })
    });
    g.finish();
    // Per push, one sample each (the Instant overhead of ~20-40 ns included).
    let mut ns: Vec<u64> = (0..100_000)
        .map(|i| {
            let t0 = Instant::now();
            black_box(sliding.push(black_box(series[i % series.len()])).unwrap());
            t0.elapsed().as_nanos() as u64
        })
        .collect();
    ns.sort_unstable();
    println!(
        "sliding FuzzyEn push, window 256, m = 2, over 1e5 samples: p50 {} ns, p99 {} ns, max {} ns",
        ns[50_000], ns[99_000], ns[99_999]
    );
}

fn swab_poses() -> Vec<(f64, f64, f64)> {
    let plan = ZigzagPlan::new(ZigzagSpec::default()).unwrap();
    let pts: Vec<_> = plan.setpoints().map(|p| (p.x, p.y, p.yaw)).collect();
    (0..SWAB_TICKS).map(|k| pts[k % pts.len()]).collect()
}

fn coverage(c: &mut Criterion) {
    let mut g = c.benchmark_group("coverage");
    g.sample_size(20);
    let poses = swab_poses();
    let mut grid = CoverageGrid::new(GridSpec::default()).unwrap();
    let run = |grid: &mut CoverageGrid, yaw_offset: f64| {
        grid.clear();
        for &(x, y, yaw) in &poses {
            let fp = RectFootprint { x, y, yaw: yaw + yaw_offset, length: 0.025, width: 0.025 };
            grid.add_footprint(&fp, 0.002).unwrap();
        }
        grid.finish()
    };
    g.bench_function("plan_footprints_47500", |b| b.iter(|| black_box(run(&mut grid, 0.0))));
    // Rotated footprints take the per-row span path (a sponge pivoted 10 deg all swab long).
    g.bench_function("rotated_footprints_47500", |b| b.iter(|| black_box(run(&mut grid, 0.17))));
    // Pad frames: a 4 x 4-cell contact patch following the plan (16 active cells per frame).
    let frames: Vec<PadFrame> = poses
        .iter()
        .step_by(97)
        .map(|&(x, y, _)| {
            let mut f: PadFrame = [[0.0; 16]; 16];
            let (r0, c0) = (((y / 0.00625) as usize).min(12), ((x / 0.00625) as usize).min(12));
            for row in f.iter_mut().skip(r0).take(4) {
                for v in row.iter_mut().skip(c0).take(4) {
                    *v = 1.5;
                }
            }
            f
        })
        .collect();
    g.bench_function("pad_frames_47500", |b| {
        b.iter(|| {
            grid.clear();
            for k in 0..SWAB_TICKS {
                grid.add_pad_frame(&frames[k % frames.len()], [0.0, 0.0], 0.1, 0.002).unwrap();
            }
            black_box(grid.finish())
        })
    });
    g.finish();
}

fn per_tick(c: &mut Criterion) {
    let mut frame: PadFrame = [[0.0; 16]; 16];
    for (r, row) in frame.iter_mut().enumerate().skip(5).take(5) {
        for (col, v) in row.iter_mut().enumerate().skip(6).take(4) {
            *v = 1.0 + 0.1 * (r + col) as f64;
        }
    }
    c.bench_function("centroid/pad_16x16", |b| {
        b.iter(|| centroid_pad(black_box(&frame), 0.05, 0.5).unwrap())
    });
    let mut reg = Regulator::new(RegulatorConfig::default()).unwrap();
    let contact = centroid_pad(&frame, 0.05, 0.5).unwrap();
    assert!(matches!(contact, Contact::Touching(_)));
    let input = RegulationInput { contact, target: [0.05, 0.05], roll_axis_angle: 0.0, fuzzy_en: Some(0.9) };
    c.bench_function("regulation/step", |b| b.iter(|| reg.step(black_box(&input)).unwrap()));
}

fn plan(c: &mut Criterion) {
    let mut g = c.benchmark_group("plan");
    g.bench_function("build_default", |b| {
        b.iter(|| ZigzagPlan::new(black_box(ZigzagSpec::default())).unwrap())
    });
    let plan = ZigzagPlan::new(ZigzagSpec::default()).unwrap();
    g.sample_size(20);
    g.bench_function("sample_500hz", |b| {
        b.iter_batched(|| (), |_| plan.setpoints().fold(0.0, |acc, p| acc + p.x), BatchSize::SmallInput)
    });
    g.finish();
}

criterion_group!(benches, fuzzy, coverage, per_tick, plan);
criterion_main!(benches);
