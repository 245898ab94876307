//! EDMD with control: exact recovery, additivity, serialisation and every error path.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::koopman::metrics::evaluate;
use swab_common::koopman::*;

fn linear_system() -> (Mat<f64>, Mat<f64>) {
    let a = Mat::from_fn(3, 3, |i, j| [[0.9, 0.1, 0.0], [-0.05, 0.8, 0.2], [0.0, -0.1, 0.7]][i][j]);
    let b = Mat::from_fn(3, 2, |i, j| [[0.5, 0.0], [0.1, 0.3], [0.0, -0.4]][i][j]);
    (a, b)
}

/// A trajectory of `x' = A x + B u (+ d)` under uniform random inputs.
fn simulate(a: &Mat<f64>, b: &Mat<f64>, d: Option<&[f64]>, t: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let (n, m) = (a.nrows(), b.ncols());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut xs = x.clone();
    let mut us = Vec::new();
    for _ in 1..t {
        let u: Vec<f64> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
        let next: Vec<f64> = (0..n)
            .map(|i| {
                (0..n).map(|j| a[(i, j)] * x[j]).sum::<f64>()
                    + (0..m).map(|j| b[(i, j)] * u[j]).sum::<f64>()
                    + d.map_or(0.0, |d| d[i])
            })
            .collect();
        us.extend_from_slice(&u);
        xs.extend_from_slice(&next);
        x = next;
    }
    (xs, us)
}

fn max_diff(a: faer::MatRef<'_, f64>, b: faer::MatRef<'_, f64>) -> f64 {
    assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()));
    let mut m: f64 = 0.0;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            m = m.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    m
}

fn identity_config(n: usize, m: usize) -> EdmdConfig {
    EdmdConfig::new(
        LiftingSpec { state_dim: n, scaler: None, observables: vec![ObservableSpec::Identity] },
        m,
    )
}

#[test]
fn recovers_exactly_linear_system_to_1e9() {
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, None, 500, 1);
    let mut acc = EdmdAccumulator::new(identity_config(3, 2)).unwrap();
    acc.push_trajectory(&x, &u, None).unwrap();
    let model = acc.fit(&FitOptions::default()).unwrap();
    // Noise-free data: the only error is round-off of a 5x5 well-conditioned solve (~1e-14); 1e-9 is the brief.
    assert!(max_diff(model.a(), a.as_ref()) < 1e-9, "A error {}", max_diff(model.a(), a.as_ref()));
    assert!(max_diff(model.b(), b.as_ref()) < 1e-9);
    assert!(max_diff(model.c(), Mat::<f64>::identity(3, 3).as_ref()) < 1e-9);
    let r = model.report();
    assert_eq!((r.dim, r.rank, r.samples), (5, 5, 499));
    assert!(r.condition.unwrap() < 1e3, "random inputs excite every direction: {:?}", r.condition);
}

#[test]
fn recovers_affine_term_and_folds_input_scale() {
    let (a, b) = linear_system();
    let d = [0.3, -0.2, 0.1];
    let (x, u) = simulate(&a, &b, Some(&d), 400, 2);
    let mut cfg = identity_config(3, 2);
    cfg.affine = true;
    cfg.input_scale = Some(vec![10.0, 0.01]);
    let mut acc = EdmdAccumulator::new(cfg).unwrap();
    acc.push_trajectory(&x, &u, None).unwrap();
    let model = acc.fit(&FitOptions::default()).unwrap();
    assert!(max_diff(model.a(), a.as_ref()) < 1e-9);
    // B is returned in raw input units whatever the internal scaling.
    assert!(max_diff(model.b(), b.as_ref()) < 1e-9);
    let got = model.affine().unwrap();
    for i in 0..3 {
        assert!((got[i] - d[i]).abs() < 1e-9);
    }
}

#[test]
fn dropping_the_affine_regressor_equals_accumulating_without_it() {
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, Some(&[0.3, -0.2, 0.1]), 400, 5);
    let mut with = identity_config(3, 2);
    with.affine = true;
    let mut acc = EdmdAccumulator::new(with).unwrap();
    acc.push_trajectory(&x, &u, None).unwrap();
    let mut plain = EdmdAccumulator::new(identity_config(3, 2)).unwrap();
    plain.push_trajectory(&x, &u, None).unwrap();
    let dropped = acc.without_affine().unwrap();
    assert!(!dropped.config().affine);
    assert_eq!((dropped.regression_dim(), dropped.count()), (5, 399));
    // The same sums, so the same fit, to round-off of the summation order.
    let (m1, m2) = (dropped.fit(&FitOptions::default()).unwrap(), plain.fit(&FitOptions::default()).unwrap());
    assert!(max_diff(m1.a(), m2.a()) < 1e-12 && max_diff(m1.b(), m2.b()) < 1e-12);
    assert!(m1.affine().is_none());
    // With the offset in the data and no d to absorb it, A and B are no longer the true ones.
    assert!(max_diff(m1.a(), a.as_ref()) > 1e-3);
}

#[test]
fn recovers_the_finite_koopman_operator_of_the_closed_system() {
    // x1' = mu x1, x2' = lambda (x2 - x1^2): span{x1, x2, x1^2} is invariant (Brunton et al. 2016).
    let (mu, lambda) = (0.9, 0.5);
    let spec = LiftingSpec {
        state_dim: 2,
        scaler: None,
        observables: vec![ObservableSpec::Identity, ObservableSpec::Monomials { terms: vec![vec![0, 0]] }],
    };
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 0)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut x, mut xn) = (Vec::new(), Vec::new());
    for _ in 0..200 {
        let (x1, x2): (f64, f64) = (rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
        x.extend([x1, x2]);
        xn.extend([mu * x1, lambda * (x2 - x1 * x1)]);
    }
    acc.push_batch(&x, &[], &xn, None).unwrap();
    let model = acc.fit(&FitOptions::default()).unwrap();
    let exact =
        Mat::from_fn(3, 3, |i, j| [[mu, 0.0, 0.0], [0.0, lambda, -lambda], [0.0, 0.0, mu * mu]][i][j]);
    assert!(max_diff(model.a(), exact.as_ref()) < 1e-9, "{:?}", model.a());
    assert_eq!(model.b().ncols(), 0);
    // The linear model then predicts the nonlinear system exactly over many steps.
    let y = model.predict_n(&[1.5, -0.5], &[]).unwrap();
    assert!((y[0] - mu * 1.5).abs() < 1e-9 && (y[1] - lambda * (-0.5 - 2.25)).abs() < 1e-9);
}

#[test]
fn merged_halves_equal_the_whole_and_batch_equals_samples() {
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, None, 3001, 4);
    let spec = LiftingSpec::polynomial(3, 2, None);
    let cfg = EdmdConfig::new(spec, 2);
    let mut whole = EdmdAccumulator::new(cfg.clone()).unwrap();
    whole.push_trajectory(&x, &u, None).unwrap();
    // Split at a state shared by both halves (transition 1500 -> 1501 belongs to the second half).
    let (mut h1, mut h2) =
        (EdmdAccumulator::new(cfg.clone()).unwrap(), EdmdAccumulator::new(cfg.clone()).unwrap());
    h1.push_trajectory(&x[..1501 * 3], &u[..1500 * 2], None).unwrap();
    h2.push_trajectory(&x[1500 * 3..], &u[1500 * 2..], None).unwrap();
    h1.merge(&h2).unwrap();
    assert_eq!(h1.count(), whole.count());
    let scale =
        max_diff(whole.gram(), Mat::<f64>::zeros(whole.gram().nrows(), whole.gram().ncols()).as_ref());
    // Sums of 3000 terms in a different order: relative round-off ~ 3000 * eps ~ 1e-12.
    assert!(max_diff(h1.gram(), whole.gram()) < 1e-11 * scale);
    assert!(max_diff(h1.cross(), whole.cross()) < 1e-11 * scale);
    let opts = FitOptions { allow_rank_deficient: false, ..FitOptions::default() };
    let (mw, mm) = (whole.fit(&opts).unwrap(), h1.fit(&opts).unwrap());
    assert!(max_diff(mw.a(), mm.a()) < 1e-9 && max_diff(mw.b(), mm.b()) < 1e-9);

    // One push per sample (rank-one path) accumulates the same sums as the block path.
    let mut single = EdmdAccumulator::new(cfg).unwrap();
    for k in 0..3000 {
        single.push(&x[k * 3..k * 3 + 3], &u[k * 2..k * 2 + 2], &x[(k + 1) * 3..(k + 2) * 3], None).unwrap();
    }
    assert!(max_diff(single.gram(), whole.gram()) < 1e-11 * scale);
    assert!(max_diff(single.cross(), whole.cross()) < 1e-11 * scale);
    assert!(max_diff(single.output_cross(), whole.output_cross()) < 1e-11 * scale);
    // The block path accumulates only the lower triangle of G and mirrors it: exactly symmetric.
    for acc in [&whole, &single, &h1] {
        let g = acc.gram();
        for i in 0..g.nrows() {
            for j in 0..i {
                assert_eq!(g[(i, j)].to_bits(), g[(j, i)].to_bits(), "G[{i}, {j}]");
            }
        }
    }
}

#[test]
fn accumulator_and_model_round_trip_through_json() {
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, None, 300, 5);
    let rbf = ObservableSpec::rbf_from_data(
        &x,
        3,
        5,
        Placement::KMeansPlusPlus { iters: 20 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        7,
    )
    .unwrap();
    let spec = LiftingSpec::combined_control(3, Some(Scaler::fit(&x, 3).unwrap()), rbf);
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 2)).unwrap();
    acc.push_trajectory(&x, &u, None).unwrap();
    let json = serde_json::to_string(&acc).unwrap();
    let back: EdmdAccumulator = serde_json::from_str(&json).unwrap();
    assert_eq!(back.count(), acc.count());
    // With serde_json's `float_roundtrip`, floats come back bit for bit: a coordinator must see the very
    // same centres to merge, and the very same sums.
    assert_eq!(max_diff(back.gram(), acc.gram()), 0.0);
    assert_eq!(max_diff(back.cross(), acc.cross()), 0.0);
    assert_eq!(back.config(), acc.config());
    let opts = FitOptions { tikhonov: 1e-8, ..FitOptions::default() };
    let model = acc.fit(&opts).unwrap();
    let model_back: KoopmanModel = serde_json::from_str(&serde_json::to_string(&model).unwrap()).unwrap();
    assert_eq!(model_back, model);

    // A tampered payload is refused with a precise error, not loaded.
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["g"]["rows"] = serde_json::json!(2);
    v["g"]["data"] = serde_json::json!([1.0, 0.0, 0.0, 1.0]);
    let err = serde_json::from_value::<EdmdAccumulator>(v).unwrap_err().to_string();
    assert!(err.contains("accumulator G"), "{err}");
}

#[test]
fn delays_identify_a_second_order_system_exactly() {
    // x_{k+1} = 1.5 x_k - 0.7 x_{k-1} + 0.2 u_k is linear in z = [x_k, x_{k-1}].
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut x = vec![0.3, -0.1];
    let mut u = vec![];
    for k in 1..400 {
        let uk: f64 = rng.random_range(-1.0..1.0);
        let next = 1.5 * x[k] - 0.7 * x[k - 1] + 0.2 * uk;
        u.push(uk);
        x.push(next);
    }
    let stacked = DelayStack::stack_trajectory(&x, 1, 1).unwrap();
    let spec = LiftingSpec {
        state_dim: 1,
        scaler: None,
        observables: vec![ObservableSpec::Identity, ObservableSpec::Delays { lags: 1 }],
    };
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 1)).unwrap();
    // Stacked row r is time k = r + 1; u[r] (drawn at k = r + 1) drives row r -> r + 1.
    acc.push_trajectory(&stacked, &u, None).unwrap();
    let model = acc.fit(&FitOptions::default()).unwrap();
    let exact_a = Mat::from_fn(2, 2, |i, j| [[1.5, -0.7], [1.0, 0.0]][i][j]);
    assert!(max_diff(model.a(), exact_a.as_ref()) < 1e-9);
    assert!((model.b()[(0, 0)] - 0.2).abs() < 1e-9 && model.b()[(1, 0)].abs() < 1e-9);
    // The online stack feeds the same vector as the offline one.
    let mut ds = DelayStack::new(1, 1);
    ds.push(&[x[0]]).unwrap();
    assert!(!ds.ready());
    ds.push(&[x[1]]).unwrap();
    assert!(ds.ready());
    assert_eq!(ds.stacked(), &stacked[..2]);
}

#[test]
fn prediction_and_evaluation_on_held_out_data() {
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, None, 300, 8);
    let mut acc = EdmdAccumulator::new(identity_config(3, 2)).unwrap();
    acc.push_trajectory(&x, &u, None).unwrap();
    let model = acc.fit(&FitOptions::default()).unwrap();
    let (xt, ut) = simulate(&a, &b, None, 100, 9);
    let y = model.predict_n(&xt[..3], &ut[..10 * 2]).unwrap();
    for i in 0..3 {
        assert!((y[9 * 3 + i] - xt[10 * 3 + i]).abs() < 1e-9, "10-step prediction");
    }
    let ev = evaluate(&model, &xt, &ut, None, 10).unwrap();
    assert_eq!(ev.one_step.samples, 99);
    assert_eq!(ev.n_step.samples, 90);
    assert!(ev.n_step.mean_rmse() < 1e-9 && ev.n_step.mean_mae() < 1e-9);
    assert!(ev.one_step.r2.iter().all(|r| (r - 1.0).abs() < 1e-12));
    // A wrong model is measurably worse: metrics are not constant.
    let wrong = KoopmanModel::from_parts(
        model.lifting().clone(),
        Mat::identity(3, 3),
        model.b().to_owned(),
        model.c().to_owned(),
        None,
        model.report().clone(),
    )
    .unwrap();
    let ev2 = evaluate(&wrong, &xt, &ut, None, 10).unwrap();
    assert!(ev2.n_step.mean_rmse() > 1e-2 && ev2.n_step.mean_r2() < 0.99);
}

#[test]
fn measured_outputs_fit_c() {
    // y = 2 x_0 - x_2, a measured output: C is fitted by least squares on the identity block.
    let (a, b) = linear_system();
    let (x, u) = simulate(&a, &b, None, 200, 10);
    let y: Vec<f64> = x.chunks(3).map(|r| 2.0 * r[0] - r[2]).collect();
    let mut cfg = identity_config(3, 2);
    cfg.output = OutputKind::Measured { dim: 1 };
    let mut acc = EdmdAccumulator::new(cfg).unwrap();
    acc.push_trajectory(&x, &u, Some(&y)).unwrap();
    let c = acc.fit(&FitOptions::default()).unwrap().c().to_owned();
    assert!((c[(0, 0)] - 2.0).abs() < 1e-9 && c[(0, 1)].abs() < 1e-9 && (c[(0, 2)] + 1.0).abs() < 1e-9);
    // Missing outputs for a measured-output accumulator are refused.
    assert!(matches!(
        acc.push_trajectory(&x, &u, None),
        Err(KoopmanError::InvalidParameter { name: "outputs", .. })
    ));
}

#[test]
fn error_paths_are_typed_and_precise() {
    let (a, b) = linear_system();
    let (mut x, u) = simulate(&a, &b, None, 50, 11);
    let mut acc = EdmdAccumulator::new(identity_config(3, 2)).unwrap();

    // Too few samples for the regression dimension 5.
    acc.push_trajectory(&x[..4 * 3], &u[..3 * 2], None).unwrap();
    assert_eq!(
        acc.fit(&FitOptions::default()).unwrap_err(),
        KoopmanError::TooFewSamples { samples: 3, needed: 5 }
    );

    // NaN names the sample and the component; nothing is added.
    x[7 * 3 + 2] = f64::NAN;
    let e = acc.push_trajectory(&x, &u, None).unwrap_err();
    assert!(matches!(e, KoopmanError::NonFinite { sample: 7, index: 2, .. }), "{e:?}");
    assert_eq!(acc.count(), 3);
    x[7 * 3 + 2] = 0.0;
    let e = acc.push(&x[..3], &[f64::INFINITY, 0.0], &x[3..6], None).unwrap_err();
    assert!(matches!(e, KoopmanError::NonFinite { what: "inputs", sample: 0, index: 0, .. }));

    // Dimension mismatch: inputs of the wrong width.
    let e = acc.push_trajectory(&x, &u[..u.len() - 2], None).unwrap_err();
    assert!(matches!(e, KoopmanError::DimensionMismatch { what: "trajectory inputs", .. }), "{e:?}");
    let e = acc.push(&x[..2], &[0.0, 0.0], &x[3..6], None).unwrap_err();
    assert!(matches!(e, KoopmanError::DimensionMismatch { what: "states", .. }), "{e:?}");

    // Singular Gram: x_0 is lifted twice (identity and the degree-1 monomial).
    let dup = LiftingSpec {
        state_dim: 3,
        scaler: None,
        observables: vec![ObservableSpec::Identity, ObservableSpec::Monomials { terms: vec![vec![0]] }],
    };
    let mut sing = EdmdAccumulator::new(EdmdConfig::new(dup, 2)).unwrap();
    sing.push_trajectory(&x, &u, None).unwrap();
    assert!(matches!(
        sing.fit(&FitOptions::default()),
        Err(KoopmanError::SingularGram { rank: 5, dim: 6, .. })
    ));
    // ...which the truncated pseudo-inverse or Tikhonov regularisation accept.
    let m = sing.fit(&FitOptions { allow_rank_deficient: true, ..FitOptions::default() }).unwrap();
    assert_eq!(m.report().rank, 5);
    assert!(sing.fit(&FitOptions { tikhonov: 1e-6, ..FitOptions::default() }).is_ok());

    // Ill-conditioned: one input excited 1e5 times less (cond(G) ~ 1e10, above a limit of 1e8).
    let mut cfg = identity_config(3, 2);
    cfg.input_dim = 2;
    let mut ill = EdmdAccumulator::new(cfg).unwrap();
    let u_tiny: Vec<f64> =
        u.iter().enumerate().map(|(i, v)| if i % 2 == 1 { v * 1e-5 } else { *v }).collect();
    ill.push_trajectory(&x, &u_tiny, None).unwrap();
    let strict = FitOptions { max_condition: 1e8, ..FitOptions::default() };
    assert!(matches!(ill.fit(&strict), Err(KoopmanError::IllConditioned { max, .. }) if max == 1e8));
    assert!(ill.fit(&FitOptions::default()).is_ok(), "within the default limit of 1e12");

    // Incompatible merges.
    let other = EdmdAccumulator::new(identity_config(3, 1)).unwrap();
    assert!(matches!(acc.merge(&other), Err(KoopmanError::IncompatibleMerge { .. })));
    let poly = EdmdAccumulator::new(EdmdConfig::new(LiftingSpec::polynomial(3, 2, None), 2)).unwrap();
    let e = acc.merge(&poly).unwrap_err();
    assert!(e.to_string().contains("liftings differ"), "{e}");

    // Invalid parameters.
    assert!(matches!(
        acc.fit(&FitOptions { rel_tol: 0.0, ..FitOptions::default() }),
        Err(KoopmanError::InvalidParameter { name: "rel_tol", .. })
    ));
    assert!(matches!(
        acc.fit(&FitOptions { tikhonov: -1.0, ..FitOptions::default() }),
        Err(KoopmanError::InvalidParameter { name: "tikhonov", .. })
    ));
    let mut bad = identity_config(3, 2);
    bad.input_scale = Some(vec![1.0, 0.0]);
    assert!(matches!(
        EdmdAccumulator::new(bad),
        Err(KoopmanError::InvalidParameter { name: "input_scale", .. })
    ));
}

/// `fit_toward` (ridge centred on a prior model): with `kappa = 0` it is the plain fit; a regressor
/// direction the data do not excite stays at the prior instead of being fitted to noise; a huge `kappa`
/// returns the prior.
#[test]
fn fit_toward_keeps_the_prior_where_the_data_do_not_excite() {
    let (a_true, b_true) = ([[0.9, 0.05], [0.0, 0.8]], [0.5, 0.1]);
    // `gain` feeds the state back into the input (closed loop); `dither` is the input's own excitation.
    let data = |gain: f64, dither: f64| {
        let mut acc = EdmdAccumulator::new(EdmdConfig {
            lifting: LiftingSpec { state_dim: 2, scaler: None, observables: vec![ObservableSpec::Identity] },
            input_dim: 1,
            affine: false,
            input_scale: None,
            output: OutputKind::State,
        })
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut x = [1.0, -0.5];
        let (mut xs, mut us) = (x.to_vec(), Vec::new());
        for _ in 0..4000 {
            let u = -gain * x[0] + dither * rng.random_range(-1.0..1.0);
            let w: [f64; 2] = [rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05)];
            x = [
                a_true[0][0] * x[0] + a_true[0][1] * x[1] + b_true[0] * u + w[0],
                a_true[1][0] * x[0] + a_true[1][1] * x[1] + b_true[1] * u + w[1],
            ];
            xs.extend_from_slice(&x);
            us.push(u);
        }
        acc.push_trajectory(&xs, &us, None).unwrap();
        acc
    };
    // A prior with the right B but a slightly wrong A.
    let a0 = Mat::from_fn(2, 2, |i, j| a_true[i][j] + if i == j { 0.02 } else { 0.0 });
    let b0 = Mat::from_fn(2, 1, |i, _| b_true[i]);
    let opts = FitOptions::default();

    // Open loop, well excited: kappa = 0 is the plain least-squares fit.
    let open = data(0.0, 0.5);
    let (free, zero) =
        (open.fit(&opts).unwrap(), open.fit_toward(a0.as_ref(), b0.as_ref(), None, 0.0, &opts).unwrap());
    for (i, j) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        assert!((free.a()[(i, j)] - zero.a()[(i, j)]).abs() < 1e-9, "kappa = 0 is the plain fit (A)");
    }
    assert!((free.b()[(0, 0)] - zero.b()[(0, 0)]).abs() < 1e-9, "kappa = 0 is the plain fit (B)");

    // Closed loop, u = -0.4 x0 + a tiny dither: B is poorly determined by the data.
    let closed = data(0.4, 1e-4);
    let free = closed.fit(&FitOptions { tikhonov: 1e-12, ..opts }).unwrap();
    let held = closed.fit_toward(a0.as_ref(), b0.as_ref(), None, 1e-3, &opts).unwrap();
    let b_err = |m: &KoopmanModel| (0..2).map(|i| (m.b()[(i, 0)] - b_true[i]).abs()).fold(0.0, f64::max);
    assert!(b_err(&free) > 10.0 * b_err(&held), "free {} vs held {}", b_err(&free), b_err(&held));
    assert!(b_err(&held) < 0.05, "held B error {}", b_err(&held));
    // The well-excited direction still follows the data: A(1,1) moves from the prior toward the truth.
    assert!((held.a()[(1, 1)] - a_true[1][1]).abs() < 0.5 * 0.02, "A(1,1) {}", held.a()[(1, 1)]);

    let prior = closed.fit_toward(a0.as_ref(), b0.as_ref(), None, 1e9, &opts).unwrap();
    assert!((prior.a()[(0, 0)] - a0[(0, 0)]).abs() < 1e-6 && (prior.b()[(0, 0)] - b0[(0, 0)]).abs() < 1e-6);
    assert!(closed.fit_toward(a0.as_ref(), b0.as_ref(), None, f64::NAN, &opts).is_err(), "NaN kappa refused");
    assert!(
        closed.fit_toward(b0.as_ref(), b0.as_ref(), None, 1e-3, &opts).is_err(),
        "wrong prior shape refused"
    );
}
