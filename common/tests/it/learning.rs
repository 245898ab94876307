//! Fleet learning: statistics from transitions, residuals from sums, refit, held-out gate, refusals.

use swab_common::koopman::ObservableSpec;
use swab_common::region_stats::{force_residual_mse, refit, LearningError, RefitOptions, SwabLearning};

use swab_common::region_stats::testing::{learn, set_with, transitions, A_TRUE, B_TRUE};

#[test]
fn residual_from_sums_equals_the_direct_residual() {
    let set = set_with(A_TRUE, B_TRUE);
    let data = transitions(A_TRUE, B_TRUE, 2000, 0.05, 1);
    let l = learn(&set, &data);
    // Predictor row for the first state: [a00, a01, b0, d0] with a deliberate error and offset.
    let t = [0.85, 0.1, 0.45, 0.02];
    let direct = data
        .iter()
        .map(|(x, u, xn)| (xn[0] - (t[0] * x[0] + t[1] * x[1] + t[2] * u + t[3])).powi(2))
        .sum::<f64>()
        / data.len() as f64;
    let from_sums = force_residual_mse(&l.regions[0], &t).expect("residual");
    // Sums of 2000 O(1) terms in double precision: agreement to ~1e-12 relative.
    assert!((from_sums - direct).abs() <= 1e-10 * direct.max(1e-12), "{from_sums} vs {direct}");
}

#[test]
fn refit_recovers_the_true_model_and_passes_the_held_out_gate() {
    // The fleet runs a model that is off (A and B 10-20 % wrong); the cells' data come from the true system.
    let wrong_a = [[0.8, 0.0], [0.0, 0.7]];
    let base = set_with(wrong_a, [0.4, 0.1]);
    let train = learn(&base, &transitions(A_TRUE, B_TRUE, 6000, 0.01, 2));
    let held = learn(&base, &transitions(A_TRUE, B_TRUE, 2000, 0.01, 3));
    // The free least-squares refit (no pull toward the current model): exact recovery.
    let opts = RefitOptions { min_region_samples: 1000, prior_weight: 0.0, ..RefitOptions::default() };
    // With the default pull toward the current model the well-excited open-loop data still win: the
    // estimate moves most of the way from the wrong model (0.1 off) to the truth, and passes the gate.
    let held_toward =
        refit(&base, &train, &held, 2, &RefitOptions { prior_weight: 0.01, ..opts }).expect("refit");
    assert!(held_toward.regions[0].updated, "{:?}", held_toward.regions[0]);
    let (before, after) =
        (held_toward.regions[0].residual_before.unwrap(), held_toward.regions[0].residual_after.unwrap());
    assert!(before > 10.0 * after, "held toward the base: before {before} after {after}");
    // The price of the pull is a bias: B stays nearer the base's (0.4 against 0.5) and A absorbs some of it
    // (measured: A(0,1) 0.082 against 0.05), a few hundredths, not the base's 0.1.
    let a_held = &held_toward.set.as_ref().expect("a new set").regions[0].a.data;
    for (got, want) in a_held.iter().zip(A_TRUE.iter().flatten()) {
        assert!((got - want).abs() < 0.05, "A held toward the base {a_held:?}");
    }
    let out = refit(&base, &train, &held, 2, &opts).expect("refit");
    let r = &out.regions[0];
    assert!(r.updated, "{r:?}");
    let (before, after) = (r.residual_before.unwrap(), r.residual_after.unwrap());
    // Noise variance 0.01^2/3 = 3.3e-5 is the floor; the wrong model is far above it.
    assert!(after < 2.0 * 0.01f64.powi(2) / 3.0 + 1e-6, "after {after}");
    assert!(before > 10.0 * after, "before {before} after {after}");
    let set = out.set.expect("a new set");
    assert_eq!(set.version, 2);
    let a = &set.regions[0].a.data;
    for (got, want) in a.iter().zip(A_TRUE.iter().flatten()) {
        // 6000 samples with 1 % noise: the least-squares estimate is within a few 1e-3.
        assert!((got - want).abs() < 5e-3, "A {a:?}");
    }
    assert!((set.regions[0].b.data[0] - B_TRUE[0]).abs() < 5e-3);
    // Gains were re-solved for the new model: the set validates (gains re-derived, closed loop stable).
    set.validate().expect("valid refitted set");
    assert_ne!(set.regions[0].k, base.regions[0].k);
    assert!(set.provenance.contains("fleet refit of v1"));
}

#[test]
fn a_refit_worse_on_held_out_data_is_not_taken() {
    // Training data from one system, held-out data from the system the base already models well:
    // the refit must lose on held-out data and the region must keep its model.
    let other_a = [[0.6, 0.0], [0.1, 0.5]];
    let base = set_with(other_a, [0.2, 0.3]);
    let train = learn(&base, &transitions(A_TRUE, B_TRUE, 4000, 0.01, 4));
    let held = learn(&base, &transitions(other_a, [0.2, 0.3], 2000, 0.01, 5));
    let opts = RefitOptions { min_region_samples: 1000, ..RefitOptions::default() };
    let out = refit(&base, &train, &held, 2, &opts).expect("refit");
    assert!(!out.regions[0].updated, "{:?}", out.regions[0]);
    assert!(out.regions[0].why.contains("worse"), "{}", out.regions[0].why);
    assert!(out.set.is_none());
}

#[test]
fn too_few_samples_leave_the_region_alone() {
    let base = set_with([[0.8, 0.0], [0.0, 0.7]], [0.4, 0.1]);
    let train = learn(&base, &transitions(A_TRUE, B_TRUE, 500, 0.01, 6));
    let held = learn(&base, &transitions(A_TRUE, B_TRUE, 500, 0.01, 7));
    let out = refit(&base, &train, &held, 2, &RefitOptions::default()).expect("refit");
    assert!(out.set.is_none());
    assert!(out.regions[0].why.contains("fewer than"), "{}", out.regions[0].why);
}

#[test]
fn statistics_from_another_model_or_with_bad_sums_are_refused() {
    let base = set_with(A_TRUE, B_TRUE);
    let mut other = base.clone();
    other.lifting.observables.push(ObservableSpec::Polynomial { min_degree: 2, max_degree: 2 });
    let foreign = learn(&other, &transitions(A_TRUE, B_TRUE, 100, 0.0, 8));
    assert!(matches!(foreign.check(&base), Err(LearningError::ConfigMismatch { region: 0 })));

    let mut l = learn(&base, &transitions(A_TRUE, B_TRUE, 100, 0.0, 9));
    l.regions[0].next_force_sq_sum = f64::NAN;
    assert!(matches!(l.check(&base), Err(LearningError::BadValue { region: 0, .. })));

    let mut l = learn(&base, &transitions(A_TRUE, B_TRUE, 100, 0.0, 10));
    l.regions[0].region = 3;
    assert!(matches!(l.check(&base), Err(LearningError::UnknownRegion { region: 3, regions: 1 })));

    let mut l = SwabLearning::new(&base);
    assert!(matches!(
        l.push(&base, 1, &[0.0; 2], &[0.0], &[0.0; 2]),
        Err(LearningError::UnknownRegion { .. })
    ));
    assert!(l.push(&base, 0, &[f64::NAN, 0.0], &[0.0], &[0.0; 2]).is_err(), "non-finite state refused");
    assert_eq!(l.samples(), 0, "nothing added by refused pushes");
}

#[test]
fn merged_statistics_equal_one_pass_over_all_data() {
    let base = set_with(A_TRUE, B_TRUE);
    let (d1, d2) = (transitions(A_TRUE, B_TRUE, 700, 0.02, 11), transitions(A_TRUE, B_TRUE, 900, 0.02, 12));
    let mut merged = learn(&base, &d1);
    merged.merge(&learn(&base, &d2)).expect("merge");
    let all: Vec<_> = d1.iter().chain(&d2).cloned().collect();
    let one = learn(&base, &all);
    assert_eq!(merged.samples(), 1600);
    let t = [0.9, 0.05, 0.5, 0.0];
    let (a, b) = (
        force_residual_mse(&merged.regions[0], &t).unwrap(),
        force_residual_mse(&one.regions[0], &t).unwrap(),
    );
    // The residual is a difference of O(1) sums leaving O(1e-4): cancellation costs ~4 digits, and the
    // two summation orders differ by rounding; 1e-8 relative still fails any real mismatch.
    assert!((a - b).abs() <= 1e-8 * b, "{a} vs {b}");
    // And the wire form round-trips.
    let back: SwabLearning = serde_json::from_str(&serde_json::to_string(&merged).unwrap()).unwrap();
    assert_eq!(back.samples(), 1600);
}

#[test]
fn a_model_set_with_an_unbounded_rate_limit_round_trips_through_json() {
    // JSON has no infinity: the unbounded input-rate limit must survive the bundle's wire form.
    let set = set_with(A_TRUE, B_TRUE);
    assert_eq!(set.settings.du_max, vec![f64::INFINITY]);
    let text = serde_json::to_string(&set).unwrap();
    let back: swab_common::models::CellModelSet = serde_json::from_str(&text).unwrap();
    assert_eq!(back, set);
    back.validate().expect("valid after the round trip");
}

#[test]
fn a_model_set_builds_its_preview_and_refuses_an_oversized_one() {
    // A set written before the preview existed (no preview_horizon) reads as the static law.
    let set = set_with(A_TRUE, B_TRUE);
    let mut json: serde_json::Value = serde_json::to_value(&set).unwrap();
    json["settings"].as_object_mut().unwrap().remove("preview_horizon");
    let old: swab_common::models::CellModelSet = serde_json::from_value(json).unwrap();
    assert_eq!(old.settings.preview_horizon, 0);
    assert_eq!(old.build().unwrap().0.preview_horizon(), 0);
    // With a horizon, build designs every region's QP.
    let mut with = set.clone();
    with.settings.preview_horizon = 25;
    assert_eq!(with.build().unwrap().0.preview_horizon(), 25);
    // Past the supported horizon the set is refused, naming the setting.
    with.settings.preview_horizon = swab_common::control::MAX_PREVIEW_HORIZON + 1;
    let err = with.validate().unwrap_err().to_string();
    assert!(err.contains("preview_horizon"), "{err}");
}
