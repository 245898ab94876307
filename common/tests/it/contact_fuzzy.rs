//! Fuzzy Entropy: hand-computed values, the constant series, and sliding == batch on every window.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swab_common::contact::{fuzzy_entropy, ContactError, FuzzyEnParams, SlidingFuzzyEn, Tolerance};

fn abs_params(m: usize, r: f64, n: f64) -> FuzzyEnParams {
    FuzzyEnParams { m, r: Tolerance::Absolute(r), n }
}

// Closed forms below are evaluated in f64 the same way; 1e-12 allows a few ulps of ln/exp.
const TOL: f64 = 1e-12;

#[test]
fn hand_computed_m1() {
    // u = [0, 1, 0, 2], m = 1, r = 1, n = 2. The three 1-templates minus their mean are all 0, so
    // phi^1 = 1. The 2-templates (0,1), (1,0), (0,2) become (-.5,.5), (.5,-.5), (-1,1): Chebyshev
    // distances 1, 0.5, 1.5, so phi^2 = (e^-1 + e^-0.25 + e^-2.25) / 3.
    let v = fuzzy_entropy(&[0.0, 1.0, 0.0, 2.0], &abs_params(1, 1.0, 2.0)).unwrap();
    let phi2 = ((-1.0f64).exp() + (-0.25f64).exp() + (-2.25f64).exp()) / 3.0;
    assert!((v + phi2.ln()).abs() < TOL, "{v}");
    assert!((v - 0.873_806_560_491_795_2).abs() < 1e-12);
}

#[test]
fn hand_computed_m2() {
    // u = [1, 2, 4, 3, 5], m = 2, r = 1, n = 2, N - m = 3 templates each.
    // 2-templates minus mean: (-.5,.5), (-1,1), (.5,-.5): distances 0.5, 1, 1.5.
    // 3-templates minus mean: (-4/3,-1/3,5/3), (-1,1,0), (0,-1,1): distances 5/3, 4/3, 2.
    let v = fuzzy_entropy(&[1.0, 2.0, 4.0, 3.0, 5.0], &abs_params(2, 1.0, 2.0)).unwrap();
    let phi2 = ((-0.25f64).exp() + (-1.0f64).exp() + (-2.25f64).exp()) / 3.0;
    let phi3 = ((-25.0f64 / 9.0).exp() + (-16.0f64 / 9.0).exp() + (-4.0f64).exp()) / 3.0;
    assert!((v - (phi2.ln() - phi3.ln())).abs() < TOL);
    assert!((v - 1.613_080_135_025_903).abs() < 1e-12);
    // n = 1 changes the membership to exp(-d / r): phi2 = (e^-.5 + e^-1 + e^-1.5) / 3 ...
    let v1 = fuzzy_entropy(&[1.0, 2.0, 4.0, 3.0, 5.0], &abs_params(2, 1.0, 1.0)).unwrap();
    let phi2 = ((-0.5f64).exp() + (-1.0f64).exp() + (-1.5f64).exp()) / 3.0;
    let phi3 = ((-5.0f64 / 3.0).exp() + (-4.0f64 / 3.0).exp() + (-2.0f64).exp()) / 3.0;
    assert!((v1 - (phi2.ln() - phi3.ln())).abs() < TOL);
}

#[test]
fn tolerance_carries_units_of_d_to_the_n() {
    // exp(-d^n / r) (Chen et al. 2007, as specified) is not scale-free: scaling the series by c
    // leaves FuzzyEn unchanged only if r scales by c^n. This is why the D series is fed in mm.
    let u: Vec<f64> = (0..300).map(|k| ((k * 37) % 101) as f64 * 0.1 + (k as f64 * 0.3).sin()).collect();
    let a = fuzzy_entropy(&u, &abs_params(2, 0.5, 2.0)).unwrap();
    let scaled: Vec<f64> = u.iter().map(|v| 1e-3 * v + 7.0).collect();
    let b = fuzzy_entropy(&scaled, &abs_params(2, 0.5e-6, 2.0)).unwrap();
    // Scaling perturbs the last bits of every distance; 1e-9 is far above that, far below any
    // real difference (r scaled by c instead of c^2 gives a different value, checked below).
    assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    let c = fuzzy_entropy(&scaled, &abs_params(2, 0.5e-3, 2.0)).unwrap();
    assert!((a - c).abs() > 0.1, "{a} vs {c}");
    // The relative tolerance resolves to k x sample SD and equals the absolute form with that r.
    let p = FuzzyEnParams::default();
    let r = p.resolve_r(&u).unwrap();
    let mean = u.iter().sum::<f64>() / 300.0;
    let sd = (u.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 299.0).sqrt();
    assert!((r - 0.2 * sd).abs() < 1e-12);
    let rel = fuzzy_entropy(&u, &p).unwrap();
    let abs = fuzzy_entropy(&u, &abs_params(2, r, 2.0)).unwrap();
    assert!((rel - abs).abs() < TOL);
}

#[test]
fn constant_series_gives_zero() {
    let u = [0.004; 64];
    assert_eq!(fuzzy_entropy(&u, &FuzzyEnParams::default()).unwrap(), 0.0);
    assert_eq!(fuzzy_entropy(&u, &abs_params(2, 0.001, 2.0)).unwrap(), 0.0);
    let mut s = SlidingFuzzyEn::new(32, &abs_params(2, 0.001, 2.0)).unwrap();
    let mut last = None;
    for &v in &u {
        last = s.push(v).unwrap();
    }
    assert_eq!(last, Some(0.0));
}

#[test]
fn regular_series_less_entropic_than_noise() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise: Vec<f64> = (0..512).map(|_| rng.random::<f64>()).collect();
    let sine: Vec<f64> = (0..512).map(|k| (k as f64 * 0.2).sin()).collect();
    let p = FuzzyEnParams::default();
    let (h_noise, h_sine) = (fuzzy_entropy(&noise, &p).unwrap(), fuzzy_entropy(&sine, &p).unwrap());
    assert!(h_sine < 0.5 * h_noise, "sine {h_sine} noise {h_noise}");
}

fn check_sliding_equals_batch(series: &[f64], window: usize, params: FuzzyEnParams) -> usize {
    let mut s = SlidingFuzzyEn::new(window, &params).unwrap();
    let mut checked = 0;
    for (k, &v) in series.iter().enumerate() {
        let got = s.push(v).unwrap();
        if k + 1 < window {
            assert_eq!(got, None, "window not full at sample {k}");
            continue;
        }
        let want = fuzzy_entropy(&series[k + 1 - window..=k], &params).unwrap();
        let got = got.expect("window full");
        // Same memberships summed in a different order (and updated incrementally): agreement to
        // 1e-11 relative is rounding; a missed or double-counted pair moves it by ~1/M^2 = 1.5e-5.
        assert!((got - want).abs() <= 1e-11 * want.abs().max(1.0), "window ending {k}: {got} vs {want}");
        checked += 1;
    }
    checked
}

#[test]
fn sliding_equals_batch_on_every_window() {
    // A centroid-error-like series: drift, oscillation at a turn frequency, and noise (m).
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let series: Vec<f64> = (0..1400)
        .map(|k| {
            let t = k as f64 / 500.0;
            0.002 + 0.001 * (2.0 * t).sin() + 0.0005 * (31.0 * t).sin() + 0.0003 * rng.random::<f64>()
        })
        .collect();
    let r = FuzzyEnParams::default().resolve_r(&series[..256]).unwrap();
    let n = check_sliding_equals_batch(&series, 256, abs_params(2, r, 2.0));
    assert_eq!(n, 1400 - 255);
    // A general membership exponent and embedding dimension, on a short window.
    let n = check_sliding_equals_batch(&series[..300], 40, abs_params(3, 2.0 * r, 1.5));
    assert_eq!(n, 300 - 39);
}

#[test]
fn sliding_rejects_bad_input_without_corrupting_state() {
    assert!(matches!(
        SlidingFuzzyEn::new(256, &FuzzyEnParams::default()),
        Err(ContactError::InvalidParameter { name: "r (multiple of SD)", .. })
    ));
    assert!(matches!(
        SlidingFuzzyEn::new(3, &abs_params(2, 0.1, 2.0)),
        Err(ContactError::SeriesTooShort { len: 3, m: 2 })
    ));
    let series: Vec<f64> = (0..120).map(|k| (k as f64 * 0.37).sin()).collect();
    let params = abs_params(2, 0.2, 2.0);
    let mut s = SlidingFuzzyEn::new(50, &params).unwrap();
    let mut last = None;
    for (k, &v) in series.iter().enumerate() {
        if k == 60 {
            assert!(matches!(s.push(f64::NAN), Err(ContactError::NonFiniteSample { index: 60, .. })));
        }
        last = s.push(v).unwrap();
    }
    let want = fuzzy_entropy(&series[70..], &params).unwrap();
    assert!((last.unwrap() - want).abs() < 1e-11);
}

#[test]
fn batch_rejects_bad_input() {
    assert!(matches!(
        fuzzy_entropy(&[1.0, 2.0, f64::NAN, 3.0], &abs_params(1, 1.0, 2.0)),
        Err(ContactError::NonFiniteSample { index: 2, .. })
    ));
    assert!(matches!(
        fuzzy_entropy(&[1.0, 2.0, 3.0], &abs_params(2, 1.0, 2.0)),
        Err(ContactError::SeriesTooShort { len: 3, m: 2 })
    ));
    assert!(matches!(
        fuzzy_entropy(&[1.0; 10], &abs_params(0, 1.0, 2.0)),
        Err(ContactError::InvalidParameter { name: "m", .. })
    ));
    assert!(matches!(
        fuzzy_entropy(&[1.0; 10], &abs_params(2, -1.0, 2.0)),
        Err(ContactError::InvalidParameter { name: "r (absolute)", .. })
    ));
    assert!(matches!(
        fuzzy_entropy(&[1.0; 10], &abs_params(2, 1.0, 0.0)),
        Err(ContactError::InvalidParameter { name: "n", .. })
    ));
    // Distances of 1e3 with r = 1e-3: every membership underflows to 0; undefined, not -inf.
    let spiky: Vec<f64> = (0..10).map(|k| if k % 2 == 0 { 0.0 } else { 1e3 * k as f64 }).collect();
    assert!(matches!(
        fuzzy_entropy(&spiky, &abs_params(2, 1e-3, 2.0)),
        Err(ContactError::UndefinedEntropy { .. })
    ));
}
