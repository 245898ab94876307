//! Observables, centre placement, SINDy and the paper's input-lifted form.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::koopman::centres::{gmm_em, kmeans_pp};
use swab_common::koopman::*;

fn blobs(seed: u64) -> Vec<f64> {
    // Three 2-D blobs of std 0.1 around (0,0), (3,0), (0,3).
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centres = [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]];
    (0..600)
        .flat_map(|i| {
            let c = centres[i % 3];
            let (a, b): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            // Uniform on [-0.17, 0.17] has std 0.1.
            [c[0] + 0.17 * a, c[1] + 0.17 * b]
        })
        .collect()
}

#[test]
fn polynomial_dimensions_and_values() {
    // Identity (3) + degree 2 (6) + degree 3 (10): C(n + d - 1, d) monomials of degree d.
    let l = Lifting::new(LiftingSpec::polynomial(3, 3, None)).unwrap();
    assert_eq!(l.dim(), 19);
    let mut z = vec![0.0; 19];
    l.lift_into(&[2.0, 3.0, 5.0], &mut z);
    assert_eq!(&z[..3], &[2.0, 3.0, 5.0]);
    assert_eq!(&z[3..9], &[4.0, 6.0, 10.0, 9.0, 15.0, 25.0]);
    assert_eq!(z[18], 125.0);
    // The scaler affects the nonlinear block only; identity reads the raw state.
    let s = Scaler { mean: vec![1.0, 1.0, 1.0], std: vec![2.0, 2.0, 2.0] };
    let l = Lifting::new(LiftingSpec::polynomial(3, 2, Some(s))).unwrap();
    let mut z = vec![0.0; 9];
    l.lift_into(&[3.0, 1.0, 5.0], &mut z);
    assert_eq!(&z[..3], &[3.0, 1.0, 5.0]);
    assert_eq!(z[3], 1.0); // ((3 - 1) / 2)^2
    assert_eq!(z[8], 4.0); // ((5 - 1) / 2)^2
}

#[test]
fn jacobian_matches_finite_differences_for_every_block() {
    let rff = ObservableSpec::random_fourier(3, 5, 1.5, 9).unwrap();
    let rbf = ObservableSpec::Rbf {
        centres: swab_common::linalg::DMat { rows: 2, cols: 2, data: vec![0.1, -0.2, 0.5, 0.3] },
        widths: vec![0.7, 1.3],
    };
    let spec = LiftingSpec {
        state_dim: 3,
        scaler: Some(Scaler { mean: vec![0.1, 0.0, -0.2], std: vec![1.5, 0.5, 2.0] }),
        observables: vec![
            ObservableSpec::Identity,
            ObservableSpec::Polynomial { min_degree: 2, max_degree: 3 },
            rbf,
            rff,
            ObservableSpec::Fourier { dims: 3, harmonics: 2, period: 6.0 },
            ObservableSpec::Delays { lags: 1 },
        ],
    };
    let l = Lifting::new(spec).unwrap();
    assert_eq!(l.input_dim(), 6);
    let (md, p) = (l.dim(), l.input_dim());
    let x = [0.3, -0.4, 0.8, 0.1, 0.2, 0.3];
    let mut jac = vec![0.0; md * p];
    l.jacobian_into(&x, &mut jac).unwrap();
    let (mut zp, mut zm) = (vec![0.0; md], vec![0.0; md]);
    let h = 1e-6;
    for j in 0..p {
        let (mut xp, mut xm) = (x, x);
        xp[j] += h;
        xm[j] -= h;
        l.lift_into(&xp, &mut zp);
        l.lift_into(&xm, &mut zm);
        for i in 0..md {
            let fd = (zp[i] - zm[i]) / (2.0 * h);
            // Central differences: truncation O(h^2 f''') ~ 1e-11, cancellation ~ eps / h ~ 1e-10.
            assert!((fd - jac[i * p + j]).abs() < 1e-7, "d psi_{i} / d x_{j}: fd {fd} vs {}", jac[i * p + j]);
        }
    }
}

#[test]
fn centres_are_seeded_and_find_the_clusters() {
    let data = blobs(1);
    let a = kmeans_pp(&data, 2, 3, 50, 7).unwrap();
    let b = kmeans_pp(&data, 2, 3, 50, 7).unwrap();
    assert_eq!(a, b, "same seed, same centres, bit for bit");
    let mut found: Vec<(f64, f64)> = a.centres.chunks(2).map(|c| (c[0], c[1])).collect();
    found.sort_by(|p, q| (p.0 + 10.0 * p.1).total_cmp(&(q.0 + 10.0 * q.1)));
    // Each blob mean of 200 points with std 0.1 is within ~0.007 of its centre; 0.05 is 7 standard errors.
    for (f, t) in found.iter().zip([(0.0, 0.0), (3.0, 0.0), (0.0, 3.0)]) {
        assert!((f.0 - t.0).abs() < 0.05 && (f.1 - t.1).abs() < 0.05, "{f:?} vs {t:?}");
    }
    let other =
        ObservableSpec::rbf_from_data(&data, 2, 3, Placement::RangeSampling, WidthRule::Fixed(1.0), 8)
            .unwrap();
    let again =
        ObservableSpec::rbf_from_data(&data, 2, 3, Placement::RangeSampling, WidthRule::Fixed(1.0), 8)
            .unwrap();
    let third =
        ObservableSpec::rbf_from_data(&data, 2, 3, Placement::RangeSampling, WidthRule::Fixed(1.0), 9)
            .unwrap();
    assert_eq!(other, again);
    assert_ne!(other, third);

    let g = gmm_em(&data, 2, 3, 200, 1e-10, 7).unwrap();
    for (w, v) in g.weights.iter().zip(g.variances.chunks(2)) {
        assert!((w - 1.0 / 3.0).abs() < 1e-6, "equal blobs, equal weights: {w}");
        // Sample variance of 200 uniform points: 0.01 +- ~0.001 (relative std sqrt(0.8/200) = 6%).
        assert!(v.iter().all(|v| (v - 0.01).abs() < 0.003), "{v:?}");
    }
    let spec = ObservableSpec::rbf_from_data(
        &data,
        2,
        3,
        Placement::Gmm { iters: 100 },
        WidthRule::ClusterSpread { factor: 1.0 },
        7,
    )
    .unwrap();
    let ObservableSpec::Rbf { widths, .. } = spec else { panic!() };
    // w = sqrt(2 sigma^2) with sigma^2 ~ 0.01.
    assert!(widths.iter().all(|w| (w - 0.1414).abs() < 0.02), "{widths:?}");
    assert!(matches!(
        ObservableSpec::rbf_from_data(
            &data,
            2,
            3,
            Placement::RangeSampling,
            WidthRule::ClusterSpread { factor: 1.0 },
            1
        ),
        Err(KoopmanError::InvalidParameter { name: "width rule", .. })
    ));
}

#[test]
fn random_fourier_features_approximate_the_gaussian_kernel() {
    let sigma = 1.2;
    let l = Lifting::new(LiftingSpec {
        state_dim: 2,
        scaler: None,
        observables: vec![ObservableSpec::random_fourier(2, 4000, sigma, 3).unwrap()],
    })
    .unwrap();
    let (mut za, mut zb) = (vec![0.0; 4000], vec![0.0; 4000]);
    for (a, b) in [([0.0, 0.0], [0.5, -0.3]), ([1.0, 0.2], [-0.4, 0.9]), ([0.3, 0.3], [0.3, 0.3])] {
        l.lift_into(&a, &mut za);
        l.lift_into(&b, &mut zb);
        let k: f64 = za.iter().zip(&zb).map(|(p, q)| p * q).sum();
        let d2 = (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
        let exact = (-d2 / (2.0 * sigma * sigma)).exp();
        // Monte-Carlo error of D = 4000 features: std <= 1/sqrt(D) ~ 0.016; 0.08 is 5 standard deviations.
        assert!((k - exact).abs() < 0.08, "{k} vs {exact}");
    }
}

#[test]
fn invalid_lifting_specs_are_refused() {
    let bad = |obs: ObservableSpec| {
        Lifting::new(LiftingSpec { state_dim: 2, scaler: None, observables: vec![obs] })
    };
    assert!(matches!(
        bad(ObservableSpec::Polynomial { min_degree: 0, max_degree: 2 }),
        Err(KoopmanError::InvalidParameter { .. })
    ));
    assert!(matches!(
        bad(ObservableSpec::Monomials { terms: vec![vec![0, 5]] }),
        Err(KoopmanError::DimensionMismatch { got: 5, .. })
    ));
    let c = swab_common::linalg::DMat { rows: 2, cols: 2, data: vec![0.0, 1.0, f64::NAN, 0.0] };
    assert!(matches!(
        bad(ObservableSpec::Rbf { centres: c, widths: vec![1.0] }),
        Err(KoopmanError::Matrix { .. })
    ));
    let c = swab_common::linalg::DMat { rows: 2, cols: 3, data: vec![0.0; 6] };
    assert!(matches!(
        bad(ObservableSpec::Rbf { centres: c, widths: vec![1.0] }),
        Err(KoopmanError::DimensionMismatch { .. })
    ));
    let c = swab_common::linalg::DMat { rows: 2, cols: 2, data: vec![0.0; 4] };
    assert!(matches!(
        bad(ObservableSpec::Rbf { centres: c, widths: vec![1.0, -1.0] }),
        Err(KoopmanError::InvalidParameter { .. })
    ));
    let l = Lifting::new(LiftingSpec::polynomial(2, 2, None)).unwrap();
    let mut z = vec![0.0; 5];
    assert!(matches!(
        l.lift_checked(&[1.0, f64::NAN], &mut z),
        Err(KoopmanError::NonFinite { index: 1, .. })
    ));
    assert!(matches!(l.lift_checked(&[1.0], &mut z), Err(KoopmanError::DimensionMismatch { .. })));
    assert!(matches!(Scaler::fit(&[1.0, 2.0, 3.0], 2), Err(KoopmanError::DimensionMismatch { .. })));
}

#[test]
fn sindy_recovers_a_sparse_system_with_exact_zeros() {
    // x0' = 0.9 x0 + 0.2 x1^2 + 0.1 u ; x1' = 0.7 x1 - 0.3 x0 x1, in a degree-3 library.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (mut x, mut xn, mut u) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..2000 {
        let (a, b, c): (f64, f64, f64) =
            (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        x.extend([a, b]);
        u.push(c);
        xn.extend([0.9 * a + 0.2 * b * b + 0.1 * c, 0.7 * b - 0.3 * a * b]);
    }
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(LiftingSpec::polynomial(2, 3, None), 1)).unwrap();
    acc.push_batch(&x, &u, &xn, None).unwrap();
    let (model, rep) = acc.fit_sindy(&SindyOptions { threshold: 1e-3, ..SindyOptions::default() }).unwrap();
    // Library order: x0, x1, x0^2, x0 x1, x1^2, cubics..., then u.
    let (a, b) = (model.a(), model.b());
    let expect0 = [(0, 0.9), (4, 0.2)];
    let expect1 = [(1, 0.7), (3, -0.3)];
    for (row, exp) in [(0, &expect0[..]), (1, &expect1[..])] {
        for j in 0..a.ncols() {
            let want = exp.iter().find(|(k, _)| *k == j).map_or(0.0, |(_, v)| *v);
            if want == 0.0 {
                assert_eq!(a[(row, j)], 0.0, "row {row} col {j} must be pruned exactly");
            } else {
                assert!((a[(row, j)] - want).abs() < 1e-9);
            }
        }
    }
    assert!((b[(0, 0)] - 0.1).abs() < 1e-9 && b[(1, 0)] == 0.0);
    assert_eq!(rep.support[..2], [3, 2]);
}

#[test]
fn input_lifted_form_recovers_a_linear_system_and_linearises() {
    // x' = A x + B u with the paper's Psi(x, u) = [x, u, x^2, u^2, x u]: K_d's x rows are [A B 0 ...].
    let a = [[0.9, 0.1], [-0.2, 0.8]];
    let b = [0.5, -0.3];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut x = vec![0.2, -0.1];
    let mut u = Vec::new();
    for k in 0..800 {
        let uk: f64 = rng.random_range(-1.0..1.0);
        let (x0, x1) = (x[2 * k], x[2 * k + 1]);
        x.extend([a[0][0] * x0 + a[0][1] * x1 + b[0] * uk, a[1][0] * x0 + a[1][1] * x1 + b[1] * uk]);
        u.push(uk);
    }
    x.truncate(x.len() - 2);
    u.truncate(u.len() - 1); // T = 800 states, T - 1 inputs
    let spec = LiftingSpec::paper_combined(2, 1, None, None);
    let model = InputLiftedModel::fit_trajectory(spec, 2, 1, &x, &u, &FitOptions::default()).unwrap();
    let kd = model.k_d();
    for i in 0..2 {
        assert!((kd[(0, i)] - a[i][0]).abs() < 1e-9 && (kd[(1, i)] - a[i][1]).abs() < 1e-9);
        assert!((kd[(2, i)] - b[i]).abs() < 1e-9);
        for r in 3..kd.nrows() {
            assert!(kd[(r, i)].abs() < 1e-9);
        }
    }
    let (al, bl) = model.linearise(&[0.3, -0.2], &[0.1]).unwrap();
    let want_a = Mat::from_fn(2, 2, |i, j| a[i][j]);
    for i in 0..2 {
        for j in 0..2 {
            assert!((al[(i, j)] - want_a[(i, j)]).abs() < 1e-9);
        }
        assert!((bl[(i, 0)] - b[i]).abs() < 1e-9);
    }
    let back: InputLiftedModel = serde_json::from_str(&serde_json::to_string(&model).unwrap()).unwrap();
    assert_eq!(back, model);
    let ev = metrics::evaluate(&model, &x, &u, None, 5).unwrap();
    assert!(ev.n_step.mean_rmse() < 1e-9);
}

#[test]
fn block_lifting_equals_per_sample_lifting_bit_for_bit() {
    // Every block type, a scaler and delays: the batch path (one observable per column) must give exactly
    // the bits of `lift_into`, so a model fitted in blocks and the 500 Hz loop see the same observables.
    let data = blobs(5);
    let rbf = ObservableSpec::rbf_from_data(
        &data,
        2,
        7,
        Placement::KMeansPlusPlus { iters: 10 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        3,
    )
    .unwrap();
    let mut spec = LiftingSpec::polynomial(2, 3, Some(Scaler::fit(&data, 2).unwrap()));
    spec.observables.push(rbf);
    spec.observables.push(ObservableSpec::Monomials { terms: vec![vec![1], vec![0, 1, 1]] });
    spec.observables.push(ObservableSpec::random_fourier(2, 5, 0.7, 9).unwrap());
    spec.observables.push(ObservableSpec::Fourier { dims: 2, harmonics: 3, period: 4.0 });
    spec.observables.push(ObservableSpec::Delays { lags: 2 });
    let l = Lifting::new(spec).unwrap();
    let x = DelayStack::stack_trajectory(&data, 2, 2).unwrap();
    let rows = x.len() / l.input_dim();
    assert!(rows > 40, "more rows than one 16-lane exp step, with a remainder");
    let mut block = Mat::<f64>::zeros(rows, l.dim());
    let mut scratch = vec![0.0; rows * l.state_dim()];
    l.lift_rows_into(&x, block.as_mut(), &mut scratch);
    let mut z = vec![0.0; l.dim()];
    for r in 0..rows {
        l.lift_into(&x[r * l.input_dim()..(r + 1) * l.input_dim()], &mut z);
        for (j, zj) in z.iter().enumerate() {
            assert_eq!(block[(r, j)].to_bits(), zj.to_bits(), "row {r}, observable {j}");
        }
    }
}
