//! A reduced run of the experiment suite: shortened identification runs, the full observables study on
//! them, one force-tracking case and the target checks. Asserts structure and sanity bounds that a broken
//! pipeline fails (non-finite scores, a lifting that does not fit, SA-KLQR not completing).

use swab_agent::experiments::tracking::{Shape, PREVIEW_CONTROLLER, TRACKED};
use swab_agent::experiments::{
    centroid_targets, force_tracking, observables::METHODS, observables_study, targets, tune_all,
    ObservablesConfig, TrackingCase,
};
use swab_agent::identify::{identify, IdentifyConfig};
use swab_agent::sim::SimConfig;

#[test]
fn reduced_suite_has_sane_numbers() {
    // Not wall-clock bound itself, but it loads both cores for seconds: the wall-clock tests wait for it.
    let _g = swab_test_support::wall_clock_guard();
    let sim = SimConfig::default();
    let mut icfg = IdentifyConfig::default();
    // Regions spanning the references' 2..12 N: with the lowest at 4.5 N, SA-KLQR's alignment from first
    // contact (~0.8 N, far below every region) did not reach the 2 Hz sine's 7 N start in time.
    icfg.forces_n = vec![2.5, 7.0, 12.5];
    icfg.wetness = vec![0.25];
    icfg.excitation_s = 3.0;
    icfg.sweep_runs = 1;
    let mut ident = identify(&sim, &icfg).expect("identification on the default cell");
    assert_eq!(ident.runs.len(), 3);
    assert_eq!(ident.sweeps.len(), 1, "one closed-loop sweep per wetness");
    // The sweep spans the operating range: 3 s of a 4 s triangle over 80 % of 1..13.5 N covers at least
    // 3/4 x 80 % x 12.5 N = 7.5 N of it whatever its seeded phase; 5 N leaves room for the 1 s fade-in and
    // the loop's lag. A sweep stuck at one point (the old single-point PRBS moves ~0.5 N) fails this.
    let sw = &ident.sweeps[0];
    let (lo, hi) = sw.f.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
    assert!(hi - lo > 5.0 && hi < 14.5 && lo > 0.3, "sweep force span {lo:.2}..{hi:.2} N");

    let ocfg = ObservablesConfig { horizon: 10, ..ObservablesConfig::default() };
    let rows = observables_study(&ident.sweeps, &ocfg).expect("observables study");
    let combined = rows.iter().find(|r| r.method == "combined").expect("combined row");
    // Within-run force SD on a sweep is ~3 N; a 20 ms-ahead error of even 0.5 N would leave R^2 ~0.97, so
    // 0.9 fails only a model that does not predict the sweep.
    assert!(combined.r2 > 0.9, "{combined:?}");
    let names: Vec<&str> = rows.iter().map(|r| r.method.as_str()).collect();
    assert_eq!(names, METHODS);
    for r in &rows {
        assert!(r.rmse.is_finite() && r.mae.is_finite() && r.r2.is_finite(), "{r:?}");
        assert!(r.mae <= r.rmse + 1e-12, "MAE cannot exceed RMSE: {r:?}");
        // One step ahead at 500 Hz every lifting must track the force to well under 0.2 N (the FSR noise is
        // ~0.03 N after calibration) and explain most of the within-run variance; a mis-wired lifting or a
        // shifted target (predicting x_k instead of x_{k+1}) fails this.
        assert!(r.one_step_rmse < 0.2, "{r:?}");
        assert!((0.5..=1.0).contains(&r.one_step_r2), "{r:?}");
        assert!((-1.0..=1.0).contains(&r.r2), "{r:?}");
        assert!(r.samples > 100, "{r:?}");
    }

    // Every law gets the same budget: two candidates each (the start and one compass move).
    let qi0 = ident.models.regions[0].q_integral.data[0];
    let log = tune_all(&sim, &mut ident, &icfg, 2).expect("tuning");
    for c in ["sa-klqr", "pid", "pid-ff", "smc"] {
        let rows: Vec<_> = log.iter().filter(|r| r.controller == c).collect();
        assert_eq!(rows.len(), 2, "{c}: {log:?}");
        assert_eq!(rows[0].multipliers, vec![1.0, 1.0, 1.0], "the first candidate is the starting point");
        // The first compass move doubles the first knob.
        assert_eq!(rows[1].multipliers, vec![2.0, 1.0, 1.0], "{c}");
        // A candidate that completes has a measured, positive score; one that does not says why.
        for r in &rows {
            assert_eq!(r.complete, r.true_rmse_n.is_finite() && r.true_rmse_n > 0.0, "{r:?}");
            assert_eq!(r.complete, r.fault.is_none(), "{r:?}");
        }
    }
    // The model-based SMC design and the feedforward PID align and complete at their starting gains.
    assert!(log.iter().filter(|r| r.controller == "smc" || r.controller == "pid-ff").all(|r| r.complete));
    // SA-KLQR's kept models still validate, with R and Q_I the start's or the candidate's (Q_I untouched by
    // the first move, which scales R).
    assert!((ident.models.regions[0].q_integral.data[0] - qi0).abs() < 1e-12);
    ident.models.validate().expect("tuned models validate");
    assert!(tune_all(&sim, &mut ident, &icfg, 0).is_err(), "a zero budget is refused");
    let case = TrackingCase { shape: Shape::Sine, hz: 2.0 };
    let (tracking, traces) = force_tracking(&sim, &ident, &[case]).expect("tracking");
    assert_eq!(tracking.len(), TRACKED.len());
    assert_eq!(traces.len(), TRACKED.len());
    // The preview variant tracks too, and its law really has the preview.
    let pv = tracking.iter().find(|r| r.controller == PREVIEW_CONTROLLER).expect("preview row");
    assert!(pv.complete && pv.rmse_n.is_finite() && pv.rmse_n < 5.0, "{pv:?}");
    let pv_law = swab_agent::experiments::tracking::law(&ident, PREVIEW_CONTROLLER).unwrap();
    assert!(pv_law.preview_horizon() > 0);
    assert_eq!(swab_agent::experiments::tracking::law(&ident, "sa-klqr").unwrap().preview_horizon(), 0);
    // The true-force RMSE is measured (the simulator's contact force), not copied from the FSR's.
    assert!(k_true_ok(&tracking), "{tracking:?}");
    let k = tracking.iter().find(|r| r.controller == "sa-klqr").expect("sa-klqr row");
    // At 2 Hz the reference asks for about the arm's whole roll rate: SA-KLQR rides the limit part of the
    // time, but not all of it (a share of 0 or 100 would mean the measure is broken).
    assert!(k.rate_limited_pct > 5.0 && k.rate_limited_pct < 99.0, "{k:?}");
    assert!(k.complete, "SA-KLQR must complete the 2 Hz sine: {k:?}");
    // The reference spans 2..12 N: an error as large as the span means the loop did not track at all.
    assert!(k.rmse_n.is_finite() && k.rmse_n < 5.0 && k.max_ae_n >= k.rmse_n && k.rmse_n >= k.mae_n, "{k:?}");
    let trace = traces.iter().find(|t| t.controller == "sa-klqr").expect("sa-klqr trace");
    // Two cycles at 2 Hz are 1 s of tracking at 500 Hz.
    assert!((450..=550).contains(&trace.samples.len()), "{}", trace.samples.len());
    assert_eq!(trace.roll_rad.len(), trace.samples.len());
    let csv = swab_agent::experiments::tracking::traces_csv(&traces);
    let rows_csv = traces.iter().map(|t| t.samples.len()).sum::<usize>();
    assert_eq!(csv.lines().count(), rows_csv + 1, "a header and one line per sample");
    assert!(csv.starts_with(
        "controller,reference,frequency_hz,t_s,force_n,reference_n,roll_rad,region,true_force_n\n"
    ));

    let regulated = swab_agent::experiments::CentroidRow {
        centroid_error_cm: 0.5,
        coverage_pct: 99.5,
        force_error_pct: 2.0,
        force_error_applied_pct: 2.0,
        completion_s: 90.0,
        distortion_events: 0,
        force_rmse_n: 0.2,
        roll_corrections: 3,
        complete: true,
        fault: None,
    };
    let standard = swab_agent::experiments::CentroidRow {
        centroid_error_cm: 1.2,
        coverage_pct: 88.0,
        force_error_pct: 1.8,
        force_error_applied_pct: 1.8,
        completion_s: 88.0,
        ..regulated.clone()
    };
    // One observables check, one per tracking case (against the best baseline).
    assert_eq!(targets(&rows, &tracking).len(), 1 + 1);
    let checks = centroid_targets(&standard, &regulated);
    assert_eq!(checks.len(), 4);
    assert!(checks.iter().all(|c| c.pass), "the rows above meet every centroid target: {checks:?}");
    let bad = swab_agent::experiments::CentroidRow { coverage_pct: 98.9, ..regulated.clone() };
    assert!(!centroid_targets(&standard, &bad)[1].pass, "98.9 % coverage misses the 99 % target");
    // Regulation that costs 0.6 points of force error, or 6 % of time, or does not lower the error, misses.
    let costly = swab_agent::experiments::CentroidRow { force_error_applied_pct: 2.4, ..regulated.clone() };
    assert!(!centroid_targets(&standard, &costly)[2].pass);
    // The unscaled reference's error is reported, not judged: the regulator lowers the reference on purpose.
    let scaled = swab_agent::experiments::CentroidRow { force_error_pct: 4.0, ..regulated.clone() };
    assert!(centroid_targets(&standard, &scaled)[2].pass);
    // The coverage case is one only when regulation off loses coverage.
    let pair =
        |standard: &swab_agent::experiments::CentroidRow| swab_agent::experiments::centroid::CentroidPair {
            case: "test".into(),
            standard: standard.clone(),
            regulated: regulated.clone(),
        };
    let case = swab_agent::experiments::report::coverage_case_targets(&pair(&standard));
    assert_eq!(case.len(), 5);
    assert!(case.iter().all(|c| c.pass), "{case:?}");
    let covered = swab_agent::experiments::CentroidRow { coverage_pct: 95.0, ..standard.clone() };
    assert!(!swab_agent::experiments::report::coverage_case_targets(&pair(&covered))[0].pass);
    let slow = swab_agent::experiments::CentroidRow { completion_s: 93.3, ..regulated.clone() };
    assert!(!centroid_targets(&standard, &slow)[3].pass);
    let useless = swab_agent::experiments::CentroidRow { centroid_error_cm: 1.2, ..regulated };
    assert!(!centroid_targets(&standard, &useless)[0].pass);
}

/// Every row's true-force RMSE is finite, positive and differs from its FSR RMSE (different signals).
fn k_true_ok(rows: &[swab_agent::experiments::TrackingRow]) -> bool {
    rows.iter().all(|r| r.true_rmse_n.is_finite() && r.true_rmse_n > 0.0 && r.true_rmse_n != r.rmse_n)
}

/// The far corner of the plant family (stiff handle, sponge hardening exponent 2.5, an 8 Hz arm, two cycles of
/// latency) identifies: the PID gets an ultimate point (from the relay or, where its cycle is inconsistent,
/// from the fitted model), `pid-ff` a feedforward, and SA-KLQR a model set that validates; the classical laws
/// track, and SA-KLQR tracks or is stopped by the envelope's saturation fault.
#[test]
fn identification_succeeds_on_the_stiff_slow_late_plant() {
    let _g = swab_test_support::wall_clock_guard();
    let sim: SimConfig =
        serde_json::from_str(include_str!("../../../experiments/plants/stiff-slow-late.json"))
            .expect("the shipped plant parses");
    assert_eq!(sim.tool.handle_bending_stiffness_n_per_m, 2500.0);
    assert_eq!(sim.arm.latency_cycles, 2);
    let mut icfg = IdentifyConfig::default();
    icfg.forces_n = vec![4.5, 8.5, 12.5];
    icfg.wetness = vec![0.25];
    icfg.excitation_s = 3.0;
    icfg.sweep_runs = 1;
    let ident = identify(&sim, &icfg).expect("identification on the stiff, slow, late plant");
    let g = ident.pid.gains;
    assert!(g.kp > 0.0 && g.ki > 0.0 && g.kd > 0.0 && g.kp.is_finite(), "{g:?}");
    // The stiff cell needs far less roll per newton than the default's ~0.024 rad/N: 4.5 -> 12.5 N in well
    // under 0.1 rad (the default cell needs ~0.19).
    let ff = &ident.pid_ff.feedforward;
    assert_eq!(ff.len(), 3);
    assert!(ff.windows(2).all(|w| w[1].1 > w[0].1), "roll rises with force: {ff:?}");
    assert!(ff[2].1 - ff[0].1 < 0.1, "{ff:?}");
    ident.models.validate().expect("models validate");
    let case = TrackingCase { shape: Shape::Sine, hz: 0.5 };
    let (rows, _) = force_tracking(&sim, &ident, &[case]).expect("tracking");
    for r in rows.iter().filter(|r| r.controller != PREVIEW_CONTROLLER) {
        if r.controller == "sa-klqr" && !r.complete {
            // Untuned SA-KLQR on this corner is on the edge of a rate-limit cycle (it rides its roll increment
            // in half its cycles when it completes; a constant 0.05 N measurement offset tips it over), the
            // family table's known miss: what must hold is that the envelope ends it, as the saturation fault.
            let fault = r.fault.as_deref().unwrap_or("");
            assert!(fault.contains("actuator saturated"), "SA-KLQR ended otherwise: {r:?}");
            continue;
        }
        // Untuned laws on a reference spanning 2..12 N: completing, and within a third of the span.
        assert!(r.complete && r.true_rmse_n < 3.5, "{r:?}");
    }
}
