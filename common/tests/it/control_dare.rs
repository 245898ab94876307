//! DARE solver: DAREX analytic cases (Abels & Benner 1999 / Benner, Laub & Mehrmann 1995), random systems up
//! to n = 100, and every failure mode.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::control::dare::{relative_residual, solve_dare, DareOptions};
use swab_common::control::ControlError;

fn mat(rows: usize, cols: usize, v: &[f64]) -> Mat<f64> {
    Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
}

fn rel_err(x: &Mat<f64>, exact: &Mat<f64>) -> f64 {
    (x - exact).norm_l2() / exact.norm_l2()
}

fn solve(a: &Mat<f64>, b: &Mat<f64>, q: &Mat<f64>, r: &Mat<f64>) -> swab_common::control::DareSolution {
    solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &DareOptions::default()).expect("solvable")
}

// DAREX example 1.1 (Jonckheere 1981): X = (1 + sqrt 5)/2 [9 6; 6 4]. Well conditioned: a backward-stable
// solver reaches ~10 eps; 1e-12 leaves two orders of margin.
#[test]
fn darex_1_1_golden_ratio() {
    let a = mat(2, 2, &[4.0, 3.0, -4.5, -3.5]);
    let b = mat(2, 1, &[1.0, -1.0]);
    let q = mat(2, 2, &[9.0, 6.0, 6.0, 4.0]);
    let r = mat(1, 1, &[1.0]);
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    let exact = mat(2, 2, &[9.0 * phi, 6.0 * phi, 6.0 * phi, 4.0 * phi]);
    let sol = solve(&a, &b, &q, &r);
    assert!(rel_err(&sol.p, &exact) < 1e-12, "rel err {}", rel_err(&sol.p, &exact));
    assert!(sol.relative_residual < 1e-14);
    assert!(sol.spectral_radius < 1.0);
}

// DAREX example 1.5 (Pappas, Laub & Sandell 1980): X = [1 2; 2 2 + sqrt 5].
#[test]
fn darex_1_5() {
    let a = mat(2, 2, &[0.0, 1.0, 0.0, 0.0]);
    let b = mat(2, 1, &[0.0, 1.0]);
    let q = mat(2, 2, &[1.0, 2.0, 2.0, 4.0]);
    let r = mat(1, 1, &[1.0]);
    let exact = mat(2, 2, &[1.0, 2.0, 2.0, 2.0 + 5f64.sqrt()]);
    let sol = solve(&a, &b, &q, &r);
    assert!(rel_err(&sol.p, &exact) < 1e-13, "rel err {}", rel_err(&sol.p, &exact));
}

// DAREX example 1.3 has R = 0: outside this solver's contract (R must be PD), so it is refused by name.
#[test]
fn darex_1_3_singular_r_is_refused() {
    let a = mat(2, 2, &[2.0, -1.0, 1.0, 0.0]);
    let b = mat(2, 1, &[1.0, 0.0]);
    let q = mat(2, 2, &[0.0, 0.0, 0.0, 1.0]);
    let r = mat(1, 1, &[0.0]);
    let err =
        solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &DareOptions::default()).unwrap_err();
    assert!(matches!(err, ControlError::NotPositiveDefinite { name: "R", .. }), "{err}");
}

// DAREX example 2.1: A = [0 d; 0 0], X = diag(1, 1 + d^2). cond(X) = 1 + d^2, so the attainable relative error
// grows like d^2 eps; the tolerance is 100 d^2 eps (floored at 1e-13), the Schur-method accuracy the report
// tabulates for this example.
#[test]
fn darex_2_1_parameter_sweep() {
    for d in [1.0, 1e2, 1e4, 1e6] {
        let a = mat(2, 2, &[0.0, d, 0.0, 0.0]);
        let b = mat(2, 1, &[0.0, 1.0]);
        let q = Mat::<f64>::identity(2, 2);
        let r = mat(1, 1, &[1.0]);
        let exact = mat(2, 2, &[1.0, 0.0, 0.0, 1.0 + d * d]);
        let sol = solve(&a, &b, &q, &r);
        let tol = (100.0 * d * d * f64::EPSILON).max(1e-13);
        assert!(rel_err(&sol.p, &exact) < tol, "d = {d}: rel err {} tol {tol}", rel_err(&sol.p, &exact));
    }
}

// DAREX example 2.2: U = I - 2/3 ones, A = U diag(0,1,3) U, B = I, Q = R = d I,
// X = d U diag(1, (1+sqrt5)/2, (9+sqrt85)/2) U. Scaling Q and R together leaves the problem's conditioning
// unchanged, so 1e-12 holds for every d.
#[test]
fn darex_2_2_scaling_sweep() {
    let u = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 1.0 } else { 0.0 } - 2.0 / 3.0);
    for d in [1e-6, 1.0, 1e6] {
        let a = &u * Mat::<f64>::from_fn(3, 3, |i, j| if i == j { [0.0, 1.0, 3.0][i] } else { 0.0 }) * &u;
        let b = Mat::<f64>::identity(3, 3);
        let q = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { d } else { 0.0 });
        let r = q.clone();
        let diag = [1.0, (1.0 + 5f64.sqrt()) / 2.0, (9.0 + 85f64.sqrt()) / 2.0];
        let exact = &u * Mat::<f64>::from_fn(3, 3, |i, j| if i == j { d * diag[i] } else { 0.0 }) * &u;
        let sol = solve(&a, &b, &q, &r);
        assert!(rel_err(&sol.p, &exact) < 1e-12, "d = {d}: rel err {}", rel_err(&sol.p, &exact));
    }
}

// DAREX example 2.3 (Pappas et al.): a first-order lag with three delays; X = I except X11 in closed form.
// tau -> infinity makes alpha -> 1 (a mode approaching the unit circle); the tolerance 1e-10 covers
// tau <= 1e4 where cond(X) stays below ~1e4.
#[test]
fn darex_2_3_lag_with_delays() {
    for tau in [10.0, 1e2, 1e4] {
        let (dd_, k, rr) = (1.0, 1.0, 0.25);
        let alpha = 1.0 - dd_ / tau;
        let beta = k * dd_ / tau;
        let mut a = Mat::<f64>::zeros(4, 4);
        a[(0, 0)] = alpha;
        for i in 1..4 {
            a[(i, i - 1)] = 1.0;
        }
        let b = mat(4, 1, &[beta, 0.0, 0.0, 0.0]);
        let q = Mat::<f64>::from_fn(4, 4, |i, j| if i == 3 && j == 3 { 1.0 } else { 0.0 });
        let r = mat(1, 1, &[rr]);
        let d = (alpha + 1.0) * (alpha - 1.0);
        let dd = (rr * tau / k / dd_) * tau / k / dd_;
        let mut exact = Mat::<f64>::identity(4, 4);
        exact[(0, 0)] = dd * d / 2.0 + 0.5 + (0.25 * (dd * d + 1.0).powi(2) + dd).sqrt();
        let sol = solve(&a, &b, &q, &r);
        assert!(rel_err(&sol.p, &exact) < 1e-10, "tau = {tau}: rel err {}", rel_err(&sol.p, &exact));
    }
}

// DAREX example 2.4 at n = 100: the shift A, B = e_n, Q = I, R = 1 has X = diag(1, ..., n). Exact in
// finitely many doubling steps (A is nilpotent), so 1e-13.
#[test]
fn darex_2_4_shift_n100() {
    let n = 100;
    let a = Mat::<f64>::from_fn(n, n, |i, j| if j == i + 1 { 1.0 } else { 0.0 });
    let b = Mat::<f64>::from_fn(n, 1, |i, _| if i == n - 1 { 1.0 } else { 0.0 });
    let q = Mat::<f64>::identity(n, n);
    let r = mat(1, 1, &[1.0]);
    let exact = Mat::<f64>::from_fn(n, n, |i, j| if i == j { (i + 1) as f64 } else { 0.0 });
    let sol = solve(&a, &b, &q, &r);
    assert!(rel_err(&sol.p, &exact) < 1e-13, "rel err {}", rel_err(&sol.p, &exact));
}

/// A random system: A with N(0,1)/sqrt(n) entries scaled to spectral radius ~1.2 (unstable modes included),
/// B n x m Gaussian, which is stabilisable with probability one.
fn random_system(n: usize, m: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = 1.2 / (n as f64).sqrt();
    let a = Mat::<f64>::from_fn(n, n, |_, _| s * (rng.random::<f64>() * 2.0 - 1.0) * 3f64.sqrt());
    let b = Mat::<f64>::from_fn(n, m, |_, _| rng.random::<f64>() * 2.0 - 1.0);
    (a, b)
}

// Residual below 1e-10 relative on well-conditioned random cases (Q = I, R = I), the bar, up to n = 100.
#[test]
fn random_stabilisable_systems_up_to_100() {
    for (n, m, seed) in [(5, 1, 1), (10, 2, 2), (20, 1, 3), (40, 2, 4), (70, 3, 5), (100, 2, 6)] {
        let (a, b) = random_system(n, m, seed);
        let q = Mat::<f64>::identity(n, n);
        let r = Mat::<f64>::identity(m, m);
        let sol = solve(&a, &b, &q, &r);
        assert!(sol.relative_residual < 1e-10, "n = {n}: residual {}", sol.relative_residual);
        // Independent recomputation of the residual from P alone.
        let rr = relative_residual(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), sol.p.as_ref());
        assert!(rr < 1e-10, "n = {n}: recomputed residual {rr}");
        assert!(sol.spectral_radius < 1.0, "n = {n}: rho {}", sol.spectral_radius);
        // P is symmetric positive semidefinite.
        let ev = sol.p.self_adjoint_eigenvalues(faer::Side::Lower).unwrap();
        assert!(ev[0] > -1e-10 * ev[n - 1], "n = {n}: min eig {}", ev[0]);
    }
}

#[test]
fn uncontrollable_unstable_mode_is_named() {
    let a = mat(2, 2, &[2.0, 0.0, 0.0, 0.5]);
    let b = mat(2, 1, &[0.0, 1.0]);
    let q = Mat::<f64>::identity(2, 2);
    let r = mat(1, 1, &[1.0]);
    let err =
        solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &DareOptions::default()).unwrap_err();
    match err {
        ControlError::NotStabilisable { re, modulus, .. } => {
            assert!((re - 2.0).abs() < 1e-12 && (modulus - 2.0).abs() < 1e-12)
        }
        other => panic!("expected NotStabilisable, got {other}"),
    }
}

// A repeated unstable eigenvalue with a one-column B: A = 1.5 I (2 x 2) is never stabilisable by one input.
#[test]
fn repeated_unstable_eigenvalue_with_one_input_is_not_stabilisable() {
    let a = mat(2, 2, &[1.5, 0.0, 0.0, 1.5]);
    let b = mat(2, 1, &[1.0, 1.0]);
    let q = Mat::<f64>::identity(2, 2);
    let r = mat(1, 1, &[1.0]);
    let err =
        solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &DareOptions::default()).unwrap_err();
    assert!(matches!(err, ControlError::NotStabilisable { .. }), "{err}");
}

// A = diag(1, 2): the mode at 1 is controllable but unweighted by Q, so the symplectic pencil has
// eigenvalues on the unit circle and no stabilising solution exists.
#[test]
fn unobservable_unit_circle_mode_is_named() {
    let a = mat(2, 2, &[1.0, 0.0, 0.0, 2.0]);
    let b = mat(2, 1, &[1.0, 1.0]);
    let q = mat(2, 2, &[0.0, 0.0, 0.0, 1.0]);
    let r = mat(1, 1, &[1.0]);
    let err =
        solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &DareOptions::default()).unwrap_err();
    assert!(matches!(err, ControlError::UnobservableUnitCircleMode { .. }), "{err}");
}

#[test]
fn bad_inputs_are_typed_errors() {
    let a = Mat::<f64>::identity(2, 2);
    let b = mat(2, 1, &[1.0, 1.0]);
    let q = Mat::<f64>::identity(2, 2);
    let r = mat(1, 1, &[1.0]);
    let o = DareOptions::default();
    let mut an = a.clone();
    an[(1, 0)] = f64::NAN;
    assert!(matches!(
        solve_dare(an.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &o),
        Err(ControlError::NonFinite { name: "A", row: 1, col: 0, .. })
    ));
    let b3 = Mat::<f64>::zeros(3, 1);
    assert!(matches!(
        solve_dare(a.as_ref(), b3.as_ref(), q.as_ref(), r.as_ref(), &o),
        Err(ControlError::Dimension { name: "B", rows: 3, cols: 1, expected_rows: 2, expected_cols: 1 })
    ));
    let qa = mat(2, 2, &[1.0, 0.5, 0.0, 1.0]);
    assert!(matches!(
        solve_dare(a.as_ref(), b.as_ref(), qa.as_ref(), r.as_ref(), &o),
        Err(ControlError::NotSymmetric { name: "Q", row: 1, col: 0, .. })
    ));
    let qn = mat(2, 2, &[1.0, 0.0, 0.0, -1.0]);
    assert!(matches!(
        solve_dare(a.as_ref(), b.as_ref(), qn.as_ref(), r.as_ref(), &o),
        Err(ControlError::NotPositiveSemidefinite { name: "Q", .. })
    ));
    let rn = mat(1, 1, &[-2.0]);
    assert!(matches!(
        solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), rn.as_ref(), &o),
        Err(ControlError::NotPositiveDefinite { name: "R", .. })
    ));
}
