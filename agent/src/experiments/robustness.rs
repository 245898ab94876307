//! Robustness and disturbance tests: every law identified and tuned on the nominal cell, then run on
//! mismatched cells (handle stiffness +-30 %, an 8 Hz arm, two cycles of latency, a soaked sponge), and a
//! splash (+0.4 wetness) while holding 8 N. Scored on the true contact force.

use super::tracking::{hold_config, law, run_case, run_case_with, CaseRun, TrackingCase, CONTROLLERS};
use super::ExperimentError;
use crate::cell::swab::{ForceReference, Phase};
use crate::identify::Identified;
use crate::sim::{FaultEvent, FaultKind, SimConfig};
use serde::Serialize;

/// A mismatched cell: a name and the change from the nominal one.
pub struct Mismatch {
    pub name: &'static str,
    pub apply: fn(&mut SimConfig),
}

/// The mismatches of issue-level robustness: the cell changes, the models and gains do not.
pub fn mismatches() -> Vec<Mismatch> {
    vec![
        Mismatch { name: "handle -30 %", apply: |s| s.tool.handle_bending_stiffness_n_per_m *= 0.7 },
        Mismatch { name: "handle +30 %", apply: |s| s.tool.handle_bending_stiffness_n_per_m *= 1.3 },
        Mismatch { name: "arm 8 Hz", apply: |s| s.arm.orientation_bandwidth_hz = 8.0 },
        Mismatch { name: "latency 2 cycles", apply: |s| s.arm.latency_cycles = 2 },
        Mismatch { name: "wetness 1.0", apply: |s| s.tool.initial_wetness = 1.0 },
    ]
}

/// One law on one mismatched cell and case.
#[derive(Debug, Clone, Serialize)]
pub struct RobustnessRow {
    pub plant: String,
    pub controller: String,
    pub reference: String,
    pub frequency_hz: f64,
    pub rmse_n: f64,
    pub true_rmse_n: f64,
    /// The same law's true-force RMSE on the nominal cell (from the force-tracking table), N.
    pub nominal_true_rmse_n: f64,
    /// true_rmse_n / nominal_true_rmse_n.
    pub ratio: f64,
    pub complete: bool,
    pub fault: Option<String>,
}

/// Runs every law of [`CONTROLLERS`] on every mismatch and case; `nominal(controller, case)` gives the
/// nominal true-force RMSE to compare with.
pub fn robustness(
    sim: &SimConfig,
    ident: &Identified,
    cases: &[TrackingCase],
    nominal: impl Fn(&str, &TrackingCase) -> f64,
) -> Result<Vec<RobustnessRow>, ExperimentError> {
    let mut rows = Vec::new();
    for m in mismatches() {
        let mut s = sim.clone();
        (m.apply)(&mut s);
        for case in cases {
            for controller in CONTROLLERS {
                let run = run_case(&s, ident, law(ident, controller)?, case.reference(), 2.0 / case.hz)?;
                let base = nominal(controller, case);
                rows.push(RobustnessRow {
                    plant: m.name.into(),
                    controller: controller.into(),
                    reference: case.shape.name().into(),
                    frequency_hz: case.hz,
                    rmse_n: run.outcome.metrics.force_rmse_n,
                    true_rmse_n: run.true_rmse_n,
                    nominal_true_rmse_n: base,
                    ratio: run.true_rmse_n / base,
                    complete: run.outcome.complete(),
                    fault: run.outcome.fault.map(|f| format!("{f} (in {:?})", run.outcome.last_phase)),
                });
            }
        }
    }
    Ok(rows)
}

/// Held force of the splash test, N.
pub const SPLASH_FORCE_N: f64 = 8.0;
/// Wetness the splash adds.
pub const SPLASH_DELTA: f64 = 0.4;
/// The splash comes this long after tracking starts, s; the hold lasts 2.5 s in all.
pub const SPLASH_AFTER_S: f64 = 1.0;
const SPLASH_HOLD_S: f64 = 2.5;
/// The target's recovery time and band: back within 0.1 N of the reference 0.5 s after the splash.
pub const SPLASH_RECOVERY_S: f64 = 0.5;
pub const SPLASH_BAND_N: f64 = 0.1;

/// One law's response to the splash, on the force estimate (`[force_estimate] enabled`, the pad commissioned)
/// and, in the `fsr_only_*` fields, on the FSR as calibrated.
#[derive(Debug, Clone, Serialize)]
pub struct SplashRow {
    pub controller: String,
    /// Mean true-force error (true - reference) over the second before the splash, N.
    pub offset_before_n: f64,
    /// Mean true-force error from 0.5 s after the splash to the end of the hold, N.
    pub offset_after_n: f64,
    /// Largest |true-force error| from 0.5 s after the splash to the end, N.
    pub max_error_after_n: f64,
    /// |offset_after_n| <= 0.1 N (the target).
    pub recovered: bool,
    /// The same splash with the loop on the FSR as calibrated (the force estimate off): mean and largest
    /// true-force error from 0.5 s after it, N.
    pub fsr_only_offset_after_n: f64,
    pub fsr_only_max_error_after_n: f64,
    pub complete: bool,
    pub fault: Option<String>,
}

/// The splash test for every law: the tracking start is found by a run without the splash (the simulator is
/// deterministic, so the run with it is the same up to the splash), then the splash is set 1 s into tracking.
pub fn splash(sim: &SimConfig, ident: &Identified) -> Result<Vec<SplashRow>, ExperimentError> {
    let reference = ForceReference::Constant(SPLASH_FORCE_N);
    let mut rows = Vec::new();
    for controller in CONTROLLERS {
        let dry = run_case(sim, ident, law(ident, controller)?, reference, SPLASH_HOLD_S)?;
        let Some(t_track) = dry.outcome.trace.iter().find(|r| r.phase == Phase::Track).map(|r| r.t_s) else {
            rows.push(SplashRow {
                controller: controller.into(),
                offset_before_n: f64::NAN,
                offset_after_n: f64::NAN,
                max_error_after_n: f64::NAN,
                recovered: false,
                fsr_only_offset_after_n: f64::NAN,
                fsr_only_max_error_after_n: f64::NAN,
                complete: false,
                fault: dry.outcome.fault.map(|f| format!("{f} (in {:?})", dry.outcome.last_phase)),
            });
            continue;
        };
        let t_splash = t_track + SPLASH_AFTER_S;
        let mut wet = sim.clone();
        wet.faults.push(FaultEvent::new(t_splash, FaultKind::WetnessJump { delta: SPLASH_DELTA }));
        let run =
            run_case_with(&wet, ident, law(ident, controller)?, reference, SPLASH_HOLD_S, hold_config(true))?;
        let (offset_before_n, offset_after_n, max_error_after_n) = splash_errors(&run, t_splash);
        let raw = run_case_with(
            &wet,
            ident,
            law(ident, controller)?,
            reference,
            SPLASH_HOLD_S,
            hold_config(false),
        )?;
        let (_, fsr_only_offset_after_n, fsr_only_max_error_after_n) = splash_errors(&raw, t_splash);
        rows.push(SplashRow {
            controller: controller.into(),
            offset_before_n,
            offset_after_n,
            max_error_after_n,
            recovered: run.outcome.complete() && offset_after_n.abs() <= SPLASH_BAND_N,
            fsr_only_offset_after_n,
            fsr_only_max_error_after_n,
            complete: run.outcome.complete(),
            fault: run.outcome.fault.map(|f| format!("{f} (in {:?})", run.outcome.last_phase)),
        });
    }
    Ok(rows)
}

/// A splash run's mean true-force error over the second before the splash at `t_splash`, its mean and its
/// largest |error| from [`SPLASH_RECOVERY_S`] after it to the end, N.
fn splash_errors(run: &CaseRun, t_splash: f64) -> (f64, f64, f64) {
    let track = run.outcome.trace.iter().filter(|r| r.phase == Phase::Track);
    let (mut before, mut after, mut max_after) = ((0.0, 0usize), (0.0, 0usize), 0.0f64);
    for (r, f) in track.zip(&run.true_force_n) {
        let e = f - r.force_ref_n;
        if !e.is_finite() {
            continue;
        }
        if r.t_s >= t_splash - 1.0 && r.t_s < t_splash {
            before = (before.0 + e, before.1 + 1);
        } else if r.t_s >= t_splash + SPLASH_RECOVERY_S {
            after = (after.0 + e, after.1 + 1);
            max_after = max_after.max(e.abs());
        }
    }
    let mean = |(s, n): (f64, usize)| if n == 0 { f64::NAN } else { s / n as f64 };
    (mean(before), mean(after), max_after)
}
