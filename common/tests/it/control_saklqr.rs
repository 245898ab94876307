//! SA-KLQR: closed-loop stability of every region's design, tracking with integral action on a mismatched
//! plant, continuity of blending across a region switch, saturation/rate limits, the roll quaternion, faults.

use faer::Mat;
use nalgebra::{Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::control::{
    design_tracking_lqr, Cmd, ControlError, DareOptions, Fault, Obs, RegionSpec, SaKlqr, SaKlqrBuilder,
    SaKlqrConfig, TrackingWeights,
};

/// A stable random lifted model (n states, m inputs, 1 output), spectral radius ~0.9, seeded.
fn model(n: usize, m: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = 0.9 / (n as f64).sqrt();
    let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
    let b = Mat::<f64>::from_fn(n, m, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    let c = Mat::<f64>::from_fn(1, n, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    (a, b, c)
}

fn weights(n: usize, m: usize) -> TrackingWeights {
    TrackingWeights {
        q: Mat::identity(n, n),
        q_integral: Mat::from_fn(1, 1, |_, _| 0.1),
        r: Mat::from_fn(m, m, |i, j| if i == j { 1.0 } else { 0.0 }),
    }
}

fn config(m: usize, s: usize) -> SaKlqrConfig {
    SaKlqrConfig {
        scheduling_scale: vec![1.0; s],
        u_min: vec![-1e6; m],
        u_max: vec![1e6; m],
        du_max: vec![f64::INFINITY; m],
        beta_min: 0.05,
        beta_max: 0.5,
        switch_ramp_steps: 20,
        roll_input: Some(0),
        roll_axis: SaKlqrConfig::TOOL_Y,
    }
}

/// 16 regions on a 4 x 4 grid in a 2-D scheduling space, each with its own model.
fn controller(n: usize, m: usize, regions: usize) -> SaKlqr {
    let mut builder = SaKlqrBuilder::new();
    for i in 0..regions {
        let (a, b, c) = model(n, m, 100 + i as u64);
        builder.add_region(RegionSpec {
            centre: vec![(i % 4) as f64, (i / 4) as f64],
            a,
            b,
            c,
            z0: vec![0.0; n],
            u0: vec![0.0; m],
            weights: weights(n, m),
        });
    }
    builder.build(config(m, 2), &DareOptions::default()).expect("regions design")
}

// Every region's augmented closed loop [A - BK, B K_I; -C, I] is stable, checked independently of the DARE's
// own certificate by recomputing its eigenvalues.
#[test]
fn every_region_closed_loop_is_stable() {
    let (n, m) = (12, 2);
    let ctl = controller(n, m, 16);
    for (i, g) in ctl.region_gains().iter().enumerate() {
        let (a, b, c) = model(n, m, 100 + i as u64);
        let acl = Mat::<f64>::from_fn(n + 1, n + 1, |r, col| match (r < n, col < n) {
            (true, true) => a[(r, col)] - (0..m).map(|k| b[(r, k)] * g.k[(k, col)]).sum::<f64>(),
            (true, false) => (0..m).map(|k| b[(r, k)] * g.k_i[(k, 0)]).sum(),
            (false, true) => -c[(0, col)],
            (false, false) => 1.0,
        });
        let rho = acl.eigenvalues().unwrap().iter().map(|z| z.norm()).fold(0.0, f64::max);
        assert!(rho < 1.0 - 1e-6, "region {i}: rho {rho}");
        assert!(
            (rho - g.dare.spectral_radius).abs() < 1e-8,
            "region {i}: certificate {} vs {rho}",
            g.dare.spectral_radius
        );
    }
}

// Tracking on a plant whose B is 20 % off the design model: the integrator removes the steady-state error.
// After 400 steps of a loop with rho < 1, the residual error is below 1e-6 of the reference.
#[test]
fn integral_action_removes_model_error() {
    let (n, m) = (8, 1);
    let (a, b, c) = model(n, m, 7);
    let gains = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap();
    let mut ctl = SaKlqr::from_gains(config(m, 1), &[&[0.0]], &[gains]).unwrap();
    let b_true = &b * 1.2;
    let mut z = vec![0.0; n];
    let mut cmd = ctl.new_cmd();
    let r = [2.0];
    let mut y = [0.0];
    for _ in 0..2000 {
        y[0] = (0..n).map(|j| c[(0, j)] * z[j]).sum();
        let obs = Obs { z: &z, y: &y, r: &r, schedule: &[0.0], orientation: UnitQuaternion::identity() };
        ctl.step(&obs, &mut cmd).unwrap();
        z = (0..n)
            .map(|i| (0..n).map(|j| a[(i, j)] * z[j]).sum::<f64>() + b_true[(i, 0)] * cmd.u[0])
            .collect();
    }
    assert!((y[0] - r[0]).abs() < 1e-6 * r[0], "y = {}", y[0]);
}

/// The (unsaturated) command of the blended law for a frozen state: used to measure jumps.
fn run_switch(beta_min: f64, beta_max: f64) -> (f64, f64, f64) {
    let (n, m) = (10, 1);
    let mut builder = SaKlqrBuilder::new();
    for i in 0..2 {
        let (a, b, c) = model(n, m, 40 + i);
        builder.add_region(RegionSpec {
            centre: vec![i as f64],
            a,
            b,
            c,
            z0: vec![0.1 * i as f64; n],
            u0: vec![0.5 * i as f64],
            weights: weights(n, m),
        });
    }
    let mut cfg = config(m, 1);
    cfg.beta_min = beta_min;
    cfg.beta_max = beta_max;
    let mut ctl = builder.build(cfg, &DareOptions::default()).unwrap();
    let mut cmd = ctl.new_cmd();
    let z = vec![0.3; n];
    let (r, y) = ([1.0], [1.0]); // e = 0: the integrator stays frozen at 0, so only the gains move u
    let mut u_prev = 0.0;
    let mut jump = 0.0;
    // Settle in region 0, then cross the boundary at s = 0.5 and stay just past it.
    for k in 0..200 {
        let s = if k < 100 { 0.2 } else { 0.55 };
        let obs = Obs { z: &z, y: &y, r: &r, schedule: &[s], orientation: UnitQuaternion::identity() };
        ctl.step(&obs, &mut cmd).unwrap();
        if k == 100 {
            jump = (cmd.u[0] - u_prev).abs();
            assert_eq!(cmd.region, 1);
        }
        u_prev = cmd.u[0];
    }
    // The two regions' own commands at this state, for the bound.
    let g = ctl.region_gains();
    let mut u0 = [0.0];
    let mut u1 = [0.0];
    g[0].control(&z, &r, &[0.0], &mut u0);
    g[1].control(&z, &r, &[0.0], &mut u1);
    (jump, (u1[0] - u0[0]).abs(), u_prev - u1[0])
}

// Continuity across a switch. With z, r frozen and e = 0, eq. k2 is linear in the parameters, so the command
// moves by exactly beta * (u_selected - u_current) at the switch step, and right after a switch beta = beta_min
// (ramp = 0). Bound: jump <= beta_min * |u_1 - u_0| (+1e-12 round-off). The hard switch (beta = 1) jumps by
// the full difference, which shows the bound is not vacuous.
#[test]
fn blending_is_continuous_across_a_region_switch() {
    let (jump, full, _) = run_switch(0.05, 0.5);
    assert!(full > 1e-3, "the two regions must command differently for this test to mean anything");
    assert!(jump <= 0.05 * full + 1e-12, "jump {jump} > beta_min * {full}");
    let (hard_jump, full2, settled) = run_switch(1.0, 1.0);
    assert!((hard_jump - full2).abs() < 1e-9, "hard switch jumps {hard_jump}, difference {full2}");
    assert!(settled.abs() < 1e-12);
    // Blended: after 100 steps inside region 1 the blend has converged to region 1's law (error decays at least
    // like (1 - beta_min)^100 ~ 6e-3 of the difference).
    let (_, full3, residual) = run_switch(0.05, 0.5);
    assert!(residual.abs() <= 6e-3 * full3, "residual {residual}");
}

// Saturation and rate limits hold, and the integrator freezes while saturated against the error.
#[test]
fn limits_and_anti_windup() {
    let (n, m) = (6, 1);
    let (a, b, c) = model(n, m, 9);
    let gains = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap();
    let mut cfg = config(m, 1);
    cfg.u_min = vec![-0.01];
    cfg.u_max = vec![0.01];
    cfg.du_max = vec![0.004];
    let mut ctl = SaKlqr::from_gains(cfg, &[&[0.0]], &[gains]).unwrap();
    let mut cmd = ctl.new_cmd();
    let z = vec![0.0; n];
    let mut last = 0.0;
    let mut frozen_steps = 0;
    for _ in 0..50 {
        // y stuck far below r (the plant does not respond): the law wants a large input and the error persists.
        let obs =
            Obs { z: &z, y: &[0.0], r: &[100.0], schedule: &[0.0], orientation: UnitQuaternion::identity() };
        ctl.step(&obs, &mut cmd).unwrap();
        assert!(cmd.u[0].abs() <= 0.01 + 1e-15);
        assert!((cmd.u[0] - last).abs() <= 0.004 + 1e-15);
        last = cmd.u[0];
        frozen_steps += cmd.integrator_frozen as usize;
    }
    assert!(cmd.saturated);
    assert!(frozen_steps >= 40, "integrator should be frozen once saturated, frozen {frozen_steps} / 50");
    assert!(ctl.integrator()[0] <= 10.0 * 100.0, "xi wound up to {}", ctl.integrator()[0]);
}

fn single_region(roll_axis: Unit<Vector3<f64>>) -> Result<SaKlqr, ControlError> {
    let (n, m) = (4, 1);
    let (a, b, c) = model(n, m, 3);
    let gains = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap();
    SaKlqr::from_gains(SaKlqrConfig { roll_axis, ..config(m, 1) }, &[&[0.0]], &[gains])
}

/// One step from orientation q0 with a nonzero roll input; returns (theta, commanded orientation).
fn roll_once(ctl: &mut SaKlqr, q0: UnitQuaternion<f64>) -> (f64, UnitQuaternion<f64>) {
    let mut cmd = ctl.new_cmd();
    let obs = Obs { z: &[0.1, -0.2, 0.3, 0.0], y: &[0.0], r: &[0.5], schedule: &[0.0], orientation: q0 };
    ctl.step(&obs, &mut cmd).unwrap();
    assert!(cmd.u[0].abs() > 1e-6, "the test needs a nonzero roll input, got {}", cmd.u[0]);
    (cmd.u[0], cmd.orientation)
}

// Eq. q with the default axis, tool +y (the paper's "end-effector y-axis rolling angle"): the target is
// q_current * (0, sin(theta/2), 0, cos(theta/2)) in (i, j, k, w) order. Tolerances: one quaternion product
// and one axis-angle extraction in f64, so 1e-12 on coordinates and angle, 1e-9 on the axis (acos-sensitive).
#[test]
fn roll_increment_is_a_quaternion_product_about_tool_y() {
    let mut ctl = single_region(SaKlqrConfig::TOOL_Y).unwrap();
    assert_eq!(ctl.config().roll_axis, Vector3::y_axis());
    let q0 = UnitQuaternion::from_euler_angles(0.1, -0.4, 0.7);
    let (theta, q_new) = roll_once(&mut ctl, q0);
    let half = theta / 2.0;
    let inc = UnitQuaternion::new_normalize(nalgebra::Quaternion::new(half.cos(), 0.0, half.sin(), 0.0));
    assert!((q_new.coords - (q0 * inc).coords).norm() < 1e-12);
    // The relative rotation, in the tool frame, is a pure roll about +y by theta.
    let rel = q0.inverse() * q_new;
    let (axis, angle) = rel.axis_angle().unwrap();
    assert!((angle - theta.abs()).abs() < 1e-12, "angle {angle} vs theta {theta}");
    assert!((axis.into_inner() - Vector3::y() * theta.signum()).norm() < 1e-9, "axis {axis:?}");
    // Right-multiplication means a tool-frame axis: the tool's y axis in the world is unchanged by the roll,
    // while its x axis moves by exactly theta.
    assert!((q_new * Vector3::y() - q0 * Vector3::y()).norm() < 1e-12);
    let (x0, x1) = (q0 * Vector3::x(), q_new * Vector3::x());
    assert!((x0.dot(&x1).clamp(-1.0, 1.0).acos() - theta.abs()).abs() < 1e-7);
}

// A configured axis is honoured: roll about the normalised tool axis (1, 0, 1) / sqrt(2).
#[test]
fn roll_axis_is_configurable() {
    let axis = Unit::new_normalize(Vector3::new(1.0, 0.0, 1.0));
    let mut ctl = single_region(axis).unwrap();
    let q0 = UnitQuaternion::from_euler_angles(-0.3, 0.2, 1.1);
    let (theta, q_new) = roll_once(&mut ctl, q0);
    let expected = q0 * UnitQuaternion::from_axis_angle(&axis, theta);
    assert!((q_new.coords - expected.coords).norm() < 1e-12);
    assert!((q_new * axis.into_inner() - q0 * axis.into_inner()).norm() < 1e-12);
}

// A non-unit or non-finite axis (possible through Unit::new_unchecked) is rejected at build time, by name.
#[test]
fn bad_roll_axis_is_rejected() {
    for (axis, value) in [
        (Unit::new_unchecked(Vector3::new(0.0, 2.0, 0.0)), 2.0),
        (Unit::new_unchecked(Vector3::new(0.0, 0.0, 0.0)), 0.0),
    ] {
        match single_region(axis) {
            Err(ControlError::InvalidParameter { name: "roll_axis", value: v, .. }) => assert_eq!(v, value),
            other => panic!("expected InvalidParameter(roll_axis), got {other:?}"),
        }
    }
    match single_region(Unit::new_unchecked(Vector3::new(f64::NAN, 1.0, 0.0))) {
        Err(ControlError::InvalidParameter { name: "roll_axis", value, .. }) => assert!(value.is_nan()),
        other => panic!("expected InvalidParameter(roll_axis), got {other:?}"),
    }
}

#[test]
fn bad_observations_fault_without_a_command() {
    let mut ctl = controller(6, 2, 4);
    let mut cmd: Cmd = ctl.new_cmd();
    cmd.u[0] = 42.0;
    let z = [0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0];
    let obs =
        Obs { z: &z, y: &[0.0], r: &[1.0], schedule: &[0.0, 0.0], orientation: UnitQuaternion::identity() };
    assert!(matches!(ctl.step(&obs, &mut cmd), Err(Fault::NonFinite { field: "z", index: 2, .. })));
    assert_eq!(cmd.u[0], 42.0, "a faulted step must not write a command");
    let obs = Obs {
        z: &[0.0; 5],
        y: &[0.0],
        r: &[1.0],
        schedule: &[0.0, 0.0],
        orientation: UnitQuaternion::identity(),
    };
    assert_eq!(ctl.step(&obs, &mut cmd), Err(Fault::Dimension { field: "z", got: 5, expected: 6 }));
    let obs = Obs {
        z: &[0.0; 6],
        y: &[f64::INFINITY],
        r: &[1.0],
        schedule: &[0.0, 0.0],
        orientation: UnitQuaternion::identity(),
    };
    assert!(matches!(ctl.step(&obs, &mut cmd), Err(Fault::NonFinite { field: "y", index: 0, .. })));
}

#[test]
fn bad_designs_are_typed_errors() {
    let (n, m) = (4, 1);
    let (a, b, c) = model(n, m, 5);
    let mut w = weights(n, m);
    w.q_integral = Mat::zeros(1, 1); // the integrator mode at 1 is then unweighted
    let err = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &w,
        &DareOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(err, ControlError::UnobservableUnitCircleMode { .. }), "{err}");
    // C = 0: no steady state reaches the reference.
    let c0 = Mat::<f64>::zeros(1, n);
    let err = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c0.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(err, ControlError::ReferenceNotTrackable { .. }), "{err}");
    let err = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n + 1],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(err, ControlError::Dimension { name: "z0", rows: 5, expected_rows: 4, .. }), "{err}");
    let mut builder = SaKlqrBuilder::new();
    builder.add_region(RegionSpec {
        centre: vec![0.0],
        a: a.clone(),
        b: b.clone(),
        c: c0,
        z0: vec![0.0; n],
        u0: vec![0.0],
        weights: weights(n, m),
    });
    let err = builder.build(config(m, 1), &DareOptions::default()).unwrap_err();
    assert!(matches!(err, ControlError::Region { index: 0, .. }), "{err}");
    assert!(matches!(
        SaKlqrBuilder::new().build(config(m, 1), &DareOptions::default()),
        Err(ControlError::NoRegions)
    ));
}

// The reference preview (lqr module doc) comes from the nominal closed loop's impulse-response moments
// mu1 = sum j h_j and mu2 = sum j^2 h_j: checked against a simulated unit step on the design model itself,
// h_j = y_j - y_(j-1). 3000 steps of a loop with rho < 1 leave tails far below the tolerances.
fn step_response(
    gains: &swab_common::control::LqrGains,
    a: &Mat<f64>,
    b: &Mat<f64>,
    c: &Mat<f64>,
    r: impl Fn(usize) -> (f64, f64, f64),
    preview: bool,
    steps: usize,
) -> Vec<(f64, f64)> {
    let n = a.nrows();
    let mut ctl = SaKlqr::from_gains(config(1, 1), &[&[0.0]], std::slice::from_ref(gains)).unwrap();
    let (a1, a2) = (gains.preview_steps[0], gains.preview_steps2[0]);
    let mut z = vec![0.0; n];
    let mut cmd = ctl.new_cmd();
    let mut out = Vec::with_capacity(steps);
    for k in 0..steps {
        let y = [(0..n).map(|j| c[(0, j)] * z[j]).sum::<f64>()];
        let (rk, rd, rdd) = r(k);
        out.push((y[0], rk));
        let rp = if preview { rk + a1 * rd + a2 * rdd } else { rk };
        let obs = Obs { z: &z, y: &y, r: &[rp], schedule: &[0.0], orientation: UnitQuaternion::identity() };
        ctl.step(&obs, &mut cmd).unwrap();
        z = (0..n).map(|i| (0..n).map(|j| a[(i, j)] * z[j]).sum::<f64>() + b[(i, 0)] * cmd.u[0]).collect();
    }
    out
}

#[test]
fn preview_matches_the_closed_loop_moments_and_removes_the_lag() {
    let (n, m) = (8, 1);
    let (a, b, c) = model(n, m, 7);
    let gains = design_tracking_lqr(
        a.as_ref(),
        b.as_ref(),
        c.as_ref(),
        &vec![0.0; n],
        &[0.0],
        &weights(n, m),
        &DareOptions::default(),
    )
    .unwrap();
    let s = step_response(&gains, &a, &b, &c, |_| (1.0, 0.0, 0.0), false, 3000);
    let (mut mu1, mut mu2, mut prev) = (0.0, 0.0, 0.0);
    for (j, (y, _)) in s.iter().enumerate() {
        let h = y - prev;
        prev = *y;
        mu1 += j as f64 * h;
        mu2 += (j * j) as f64 * h;
    }
    let (a1, a2) = (gains.preview_steps[0], gains.preview_steps2[0]);
    // With integral action and exact feedforward the error area is the integrator's final value, 0.
    assert!(a1.abs() < 1e-8 && mu1.abs() < 1e-8, "a1 {a1}, simulated mu1 {mu1}");
    let expected = mu1 * mu1 - 0.5 * mu2;
    assert!(a2.abs() > 1.0, "a lagging loop needs curvature preview: {a2}");
    assert!((a2 - expected).abs() < 1e-6 * expected.abs(), "a2 {a2} vs simulated {expected}");

    // A slow sine (w = 0.01 rad per step): without preview the error is O(w^2), with it O(w^3); after the
    // transient (last 1000 of 4000 steps) the preview cuts the error by far more than half.
    let w = 0.01;
    let sine = move |k: usize| {
        let t = k as f64;
        ((w * t).sin(), w * (w * t).cos(), -w * w * (w * t).sin())
    };
    let err = |preview: bool| {
        let tr = step_response(&gains, &a, &b, &c, sine, preview, 4000);
        tr[3000..].iter().map(|(y, r)| (y - r).abs()).fold(0.0, f64::max)
    };
    let (plain, previewed) = (err(false), err(true));
    assert!(previewed < 0.2 * plain, "preview {previewed} vs plain {plain}");
}
