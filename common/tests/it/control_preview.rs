//! The constrained reference preview of SA-KLQR (`control::preview`): its unconstrained first move is the
//! region's LQR law, the box-QP solver meets the KKT conditions, the preview anticipates a known reference
//! change, and the controller refuses a malformed preview or future reference.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::control::{
    design_preview, design_tracking_lqr, BoxQp, Cmd, DareOptions, Fault, LqrGains, Obs, PreviewDesign,
    SaKlqr, SaKlqrConfig, TrackingWeights,
};

/// A stable random model (n states, 1 input, 1 output), seeded.
fn model(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = 0.9 / (n as f64).sqrt();
    let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
    let b = Mat::<f64>::from_fn(n, 1, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let c = Mat::<f64>::from_fn(1, n, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    (a, b, c)
}

fn weights(n: usize, c: &Mat<f64>) -> TrackingWeights {
    // Q = C'C (force error) plus a little on all of z, as the cell's identification weighs it.
    let q = Mat::<f64>::from_fn(n, n, |i, j| c[(0, i)] * c[(0, j)] + if i == j { 1e-3 } else { 0.0 });
    TrackingWeights { q, q_integral: Mat::from_fn(1, 1, |_, _| 0.2), r: Mat::from_fn(1, 1, |_, _| 0.5) }
}

struct Region {
    gains: LqrGains,
    design: PreviewDesign,
}

fn region(n: usize, seed: u64, horizon: usize, z0: &[f64], u0: f64) -> Region {
    let (a, b, c) = model(n, seed);
    let w = weights(n, &c);
    let gains =
        design_tracking_lqr(a.as_ref(), b.as_ref(), c.as_ref(), z0, &[u0], &w, &DareOptions::default())
            .expect("design");
    let design = design_preview(a.as_ref(), b.as_ref(), c.as_ref(), &w, &gains, horizon).expect("preview");
    Region { gains, design }
}

fn config(bound: f64) -> SaKlqrConfig {
    SaKlqrConfig {
        scheduling_scale: vec![1.0],
        u_min: vec![-bound],
        u_max: vec![bound],
        du_max: vec![f64::INFINITY],
        beta_min: 0.05,
        beta_max: 0.5,
        switch_ramp_steps: 0,
        roll_input: None,
        roll_axis: SaKlqrConfig::TOOL_Y,
    }
}

fn controller(r: &Region, bound: f64) -> SaKlqr {
    let mut ctl = SaKlqr::from_gains(config(bound), &[&[0.0]], std::slice::from_ref(&r.gains)).unwrap();
    ctl.set_preview(std::slice::from_ref(&r.design), 200).unwrap();
    ctl
}

fn obs<'a>(z: &'a [f64], y: &'a [f64], r: &'a [f64]) -> Obs<'a> {
    Obs { z, y, r, schedule: &[0.0], orientation: nalgebra::UnitQuaternion::identity() }
}

// With the bounds slack and the reference held over the horizon, the preview's first move is the region's
// LQR law u = u0 - K (z - z0) + K_r (r - y0) + K_I xi (the terminal weight is the DARE's cost-to-go), at an
// operating point away from the origin, over many random states and references.
#[test]
fn unconstrained_first_move_is_the_lqr_law() {
    let n = 4;
    let z0 = [0.3, -0.2, 0.1, 0.5];
    let reg = region(n, 11, 30, &z0, 0.7);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut worst: f64 = 0.0;
    for _ in 0..50 {
        let mut ctl = controller(&reg, 1e6);
        let mut cmd: Cmd = ctl.new_cmd();
        ctl.reset(&[0.7]).unwrap();
        let z: Vec<f64> = (0..n).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect();
        let (y, r) = ([rng.random::<f64>()], [rng.random::<f64>() * 3.0]);
        ctl.step_with_preview(&obs(&z, &y, &r), &[], &mut cmd).unwrap();
        let qp = ctl.last_qp().expect("preview set");
        assert!(qp.converged && qp.active == 0, "{qp:?}");
        // The law at the integrator value the step started from (zero after reset).
        let mut u = [0.0];
        reg.gains.control(&z, &r, &[0.0], &mut u);
        let rel = (cmd.u[0] - u[0]).abs() / u[0].abs().max(1.0);
        worst = worst.max(rel);
    }
    assert!(worst < 1e-7, "preview first move differs from the LQR law by {worst:e} (relative)");
}

// The solver's answer satisfies the KKT conditions of min v'Hv + 2g'v, lo <= v <= hi, on random problems
// where many bounds are active, from a cold and from a warm start; and it never leaves the bounds.
#[test]
fn box_qp_meets_the_kkt_conditions() {
    let nv = 12;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for trial in 0..40 {
        let m = Mat::<f64>::from_fn(nv, nv, |_, _| rng.random::<f64>() * 2.0 - 1.0);
        let hm = m.transpose() * &m + Mat::<f64>::identity(nv, nv) * 0.1;
        let h: Vec<f64> = (0..nv * nv).map(|k| hm[(k / nv, k % nv)]).collect();
        let g: Vec<f64> = (0..nv).map(|_| (rng.random::<f64>() * 2.0 - 1.0) * 5.0).collect();
        let lo = vec![-1.0; nv];
        let hi: Vec<f64> = (0..nv).map(|i| if i % 3 == 0 { -0.5 } else { 1.0 }).collect();
        let mut qp = BoxQp::new(nv, 200);
        for warm in [false, true] {
            let mut v: Vec<f64> =
                if warm { (0..nv).map(|_| rng.random::<f64>() * 4.0 - 2.0).collect() } else { vec![0.0; nv] };
            let out = qp.solve(&h, &g, &lo, &hi, &mut v);
            assert!(out.converged, "trial {trial} warm {warm}: {out:?}");
            for i in 0..nv {
                assert!(v[i] >= lo[i] && v[i] <= hi[i], "trial {trial}: v[{i}] = {} outside", v[i]);
                let grad: f64 = g[i] + (0..nv).map(|j| h[i * nv + j] * v[j]).sum::<f64>();
                let tol = 1e-8 * (1.0 + g[i].abs());
                if v[i] > lo[i] && v[i] < hi[i] {
                    assert!(grad.abs() < tol, "trial {trial}: free v[{i}] has gradient {grad:e}");
                } else if v[i] == lo[i] {
                    assert!(grad > -tol, "trial {trial}: v[{i}] at lower bound with gradient {grad:e}");
                } else {
                    assert!(grad < tol, "trial {trial}: v[{i}] at upper bound with gradient {grad:e}");
                }
            }
        }
    }
}

// A step of the reference announced 10 steps ahead: the preview starts moving the input before the step
// arrives, the static law (same gains, no future given, so the reference is held) does not move at all;
// with tight input bounds the preview's input rests on the bound.
#[test]
fn preview_anticipates_a_known_step() {
    let n = 4;
    let zero = [0.0; 4];
    let reg = region(n, 3, 40, &zero, 0.0);
    let mut ahead = vec![0.0; 40];
    ahead[9..].iter_mut().for_each(|v| *v = 1.0);
    let (z, y, r) = (vec![0.0; n], [0.0], [0.0]);
    let mut ctl = controller(&reg, 1e6);
    let mut cmd = ctl.new_cmd();
    ctl.step_with_preview(&obs(&z, &y, &r), &[], &mut cmd).unwrap();
    assert!(cmd.u[0].abs() < 1e-12, "at rest with a held zero reference the input is {}", cmd.u[0]);
    let mut ctl = controller(&reg, 1e6);
    ctl.step_with_preview(&obs(&z, &y, &r), &ahead, &mut cmd).unwrap();
    let free = cmd.u[0];
    assert!(free.abs() > 1e-4, "the preview did not anticipate the step: u = {free:e}");
    let bound = free.abs() / 4.0;
    let mut ctl = controller(&reg, bound);
    ctl.step_with_preview(&obs(&z, &y, &r), &ahead, &mut cmd).unwrap();
    assert!((cmd.u[0].abs() - bound).abs() < 1e-12 && cmd.saturated, "u = {}, bound {bound}", cmd.u[0]);
    assert!(ctl.last_qp().unwrap().active > 0);
}

// A future reference with a NaN, or of a length that is not a whole number of outputs, is refused with a
// fault before anything changes; designs that do not match the controller are refused when set.
#[test]
fn malformed_preview_input_is_refused() {
    let n = 4;
    let zero = [0.0; 4];
    let reg = region(n, 3, 20, &zero, 0.0);
    let mut ctl = controller(&reg, 1.0);
    let mut cmd = ctl.new_cmd();
    let (z, y, r) = (vec![0.1; n], [0.0], [0.5]);
    let bad = [0.5, f64::NAN, 0.5];
    let err = ctl.step_with_preview(&obs(&z, &y, &r), &bad, &mut cmd).unwrap_err();
    assert!(matches!(err, Fault::NonFinite { field: "r_future", index: 1, .. }), "{err:?}");
    assert_eq!(ctl.integrator(), &[0.0], "a refused step must not integrate");

    let two = region(n, 4, 30, &zero, 0.0);
    let mut other = SaKlqr::from_gains(config(1.0), &[&[0.0]], std::slice::from_ref(&reg.gains)).unwrap();
    assert!(
        other.set_preview(&[reg.design.clone(), two.design.clone()], 10).is_err(),
        "two designs, one region"
    );
    let mut wrong = reg.design.clone();
    wrong.h.pop();
    assert!(other.set_preview(&[wrong], 10).is_err(), "a short H");
    let mut nan = reg.design.clone();
    nan.f_r[3] = f64::NAN;
    assert!(other.set_preview(&[nan], 10).is_err(), "a NaN in the design");
    let mut empty = reg.design.clone();
    (empty.horizon, empty.h, empty.f_z, empty.f_xi, empty.f_r, empty.g0) =
        (0, vec![], vec![], vec![], vec![], vec![]);
    assert!(other.set_preview(&[empty], 10).is_err(), "a hand-built design of horizon 0");
    assert_eq!(other.preview_horizon(), 0);
    let w = weights(n, &model(n, 3).2);
    let (a, b, c) = model(n, 3);
    assert!(design_preview(a.as_ref(), b.as_ref(), c.as_ref(), &w, &reg.gains, 0).is_err(), "horizon 0");
}
