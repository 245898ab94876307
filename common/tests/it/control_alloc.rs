//! The SA-KLQR step never allocates: a counting global allocator over 10,000 steps (lifted dimension 40,
//! 16 regions, 2 inputs), with region switches and saturation happening along the way — with the static law
//! and with the constrained preview (a QP per step).

use faer::Mat;
use nalgebra::UnitQuaternion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::control::{
    design_preview, DareOptions, Obs, RegionSpec, SaKlqr, SaKlqrBuilder, SaKlqrConfig, TrackingWeights,
};
use swab_test_support::allocations;

#[test]
fn step_never_allocates() {
    let (mut ctl, _) = controller(false);
    assert_no_allocation(&mut ctl);
    let (mut ctl, horizon) = controller(true);
    assert_eq!(ctl.preview_horizon(), horizon);
    let active = assert_no_allocation(&mut ctl);
    assert!(active > 0, "the preview's bounds never became active: the run proves less than it claims");
}

/// 16 regions, n = 40, m = 2; with `preview`, a 20-step constrained preview on every region.
fn controller(preview: bool) -> (SaKlqr, usize) {
    let (n, m, regions) = (40, 2, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut builder = SaKlqrBuilder::new();
    let mut specs = Vec::new();
    for i in 0..regions {
        let s = 0.9 / (n as f64).sqrt();
        let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
        let b = Mat::<f64>::from_fn(n, m, |_, _| rng.random::<f64>() - 0.5);
        let c = Mat::<f64>::from_fn(1, n, |_, _| rng.random::<f64>() - 0.5);
        let spec = RegionSpec {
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
        };
        builder.add_region(spec.clone());
        specs.push(spec);
    }
    let cfg = SaKlqrConfig {
        scheduling_scale: vec![1.0, 1.0, 1.0],
        u_min: vec![-0.02, -0.001],
        u_max: vec![0.02, 0.001],
        du_max: vec![0.005, 0.0005],
        beta_min: 0.05,
        beta_max: 0.5,
        switch_ramp_steps: 25,
        roll_input: Some(0),
        roll_axis: SaKlqrConfig::TOOL_Y,
    };
    let mut ctl = builder.build(cfg, &DareOptions::default()).unwrap();
    let horizon = 20;
    if preview {
        let designs: Vec<_> = specs
            .iter()
            .zip(ctl.region_gains())
            .map(|(s, g)| {
                design_preview(s.a.as_ref(), s.b.as_ref(), s.c.as_ref(), &s.weights, g, horizon).unwrap()
            })
            .collect();
        ctl.set_preview(&designs, 40).unwrap();
    }
    (ctl, horizon)
}

/// 10,000 steps through at least 8 regions without one allocation; returns the most bounds the preview had
/// active in a step (0 without a preview).
fn assert_no_allocation(ctl: &mut SaKlqr) -> usize {
    let n = ctl.region_gains()[0].n();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut cmd = ctl.new_cmd();
    let zs: Vec<Vec<f64>> = (0..64).map(|_| (0..n).map(|_| rng.random::<f64>() - 0.5).collect()).collect();
    // A reference that moves over the preview horizon (a 1 Hz wave), sampled ahead each step.
    let mut future = vec![0.0; ctl.preview_horizon()];
    let mut regions_seen = [false; 16];
    let mut active = 0;
    let ((), counts) = allocations(|| {
        for k in 0..10_000 {
            let t = k as f64 * 0.002;
            let sched = [0.5 + 0.5 * (0.7 * t).sin(), 0.5 + 0.5 * (1.3 * t).cos(), 0.0];
            for (j, f) in future.iter_mut().enumerate() {
                *f = 6.0 + (std::f64::consts::TAU * (t + 0.002 * (j + 1) as f64)).sin();
            }
            let obs = Obs {
                z: &zs[k % 64],
                y: &[5.0 + (t).sin()],
                r: &[6.0 + (std::f64::consts::TAU * t).sin()],
                schedule: &sched,
                orientation: UnitQuaternion::identity(),
            };
            ctl.step_with_preview(&obs, &future, &mut cmd).unwrap();
            regions_seen[cmd.region] = true;
            active = active.max(ctl.last_qp().map_or(0, |q| q.active));
        }
    });
    assert_eq!(counts.total(), 0, "step allocated in 10,000 steps: {counts:?}");
    // The run must exercise switching, or the proof would be weaker than it claims.
    assert!(regions_seen.iter().filter(|&&s| s).count() >= 8);
    active
}
