//! Experiment 2, force tracking: SA-KLQR against PID and SMC on sine and triangle references, and the
//! fair fine-tuning of the baselines (one gain scale per controller on a separate tuning reference).

use super::{run_swab, run_swab_observed, ExperimentError};
use crate::cell::force::saklqr_law;
use crate::cell::force::ForceLaw;
use crate::cell::swab::{ForceReference, Motion, Phase, SwabConfig};
use crate::identify::{baseline_laws, design_models, Identified, IdentifyConfig, IdentifyError};
use crate::sim::SimConfig;
use serde::Serialize;

/// One force-tracking case.
#[derive(Debug, Clone, Serialize)]
pub struct TrackingRow {
    pub controller: String,
    pub reference: String,
    pub frequency_hz: f64,
    pub max_ae_n: f64,
    pub rmse_n: f64,
    pub mae_n: f64,
    /// RMSE of the simulator's true contact force against the reference (N): what the surface felt. The
    /// columns above are the FSR reading's, as on a robot (and in the paper); a loop that chases the sensor's
    /// noise lowers those and raises this one.
    pub true_rmse_n: f64,
    /// Share of tracking cycles whose commanded roll moved by the safety envelope's roll-rate limit or more
    /// (%): the law riding its rate limit (SA-KLQR's own increment bound equals it), or asking for more (the
    /// baselines, which the envelope then clamps). High at 0.5 Hz means the command chatters.
    pub rate_limited_pct: f64,
    pub complete: bool,
    pub fault: Option<String>,
}

/// F0 of the tracking references: F0 + 10 N (wave + 1) / 2 spans 2..12 N, inside the default tool's elastic
/// range (its handle distorts past ~14 N of contact force at default stiffness).
pub const TRACKING_F0_N: f64 = 2.0;
pub const TRACKING_AMP_N: f64 = 10.0;

/// The controllers compared, by their metrics names (the paper's three).
pub const CONTROLLERS: [&str; 3] = ["sa-klqr", "pid", "smc"];

/// SA-KLQR with the constrained reference preview (`swab_common::control::preview`) switched on, same models
/// and tuned weights: tracked beside the paper's three so every run shows what the preview does (it is not
/// the default law; README, "The paper's experiments").
pub const PREVIEW_CONTROLLER: &str = "sa-klqr-preview";
/// Its horizon, control periods (30 ms): longer horizons were worse on every case measured (30 steps: 2 Hz
/// sine 0.79 N against 0.48 N at 15, seed 1), the linear regional model's prediction being what limits it.
pub const PREVIEW_HORIZON: usize = 15;
/// Every controller the force-tracking table holds: the paper's three, then the preview variant.
pub const TRACKED: [&str; 4] = ["sa-klqr", "pid", "smc", PREVIEW_CONTROLLER];

/// The force law of a controller name.
pub fn law(ident: &Identified, controller: &str) -> Result<ForceLaw, ExperimentError> {
    let (pid, smc) = baseline_laws(&ident.pid, &ident.smc)?;
    match controller {
        "sa-klqr" => Ok(saklqr_law(&ident.models).map_err(IdentifyError::from)?),
        PREVIEW_CONTROLLER => {
            let mut models = ident.models.clone();
            models.settings.preview_horizon = PREVIEW_HORIZON;
            Ok(saklqr_law(&models).map_err(IdentifyError::from)?)
        }
        "pid" => Ok(pid),
        "smc" => Ok(smc),
        other => Err(ExperimentError::InvalidParameter {
            name: "controller",
            reason: format!("unknown controller {other:?}"),
        }),
    }
}

/// One tracking case: a reference shape at a frequency.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackingCase {
    pub shape: Shape,
    pub hz: f64,
}

/// Reference shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    Sine,
    Triangle,
}

impl Shape {
    pub fn name(self) -> &'static str {
        match self {
            Shape::Sine => "sine",
            Shape::Triangle => "triangle",
        }
    }
}

impl TrackingCase {
    /// The paper's reference F0 + 10 N (wave + 1) / 2.
    pub fn reference(&self) -> ForceReference {
        match self.shape {
            Shape::Sine => ForceReference::Sine { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: self.hz },
            Shape::Triangle => {
                ForceReference::Triangle { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: self.hz }
            }
        }
    }
}

/// The paper's four cases: sine and triangle at 0.5 Hz and 2 Hz.
pub fn paper_cases() -> Vec<TrackingCase> {
    let mut v = Vec::new();
    for hz in [0.5, 2.0] {
        for shape in [Shape::Sine, Shape::Triangle] {
            v.push(TrackingCase { shape, hz });
        }
    }
    v
}

/// Measured and reference force over the tracking phase of one case (for the plots).
#[derive(Debug, Clone)]
pub struct TrackingTrace {
    pub controller: String,
    pub case: TrackingCase,
    /// (time since tracking began s, measured N, reference N).
    pub samples: Vec<(f64, f64, f64)>,
    /// Commanded roll (rad) and SA-KLQR region per sample (region 0 for the baselines).
    pub roll_rad: Vec<f64>,
    pub region: Vec<usize>,
    /// The simulator's true contact force per sample, N (NaN where no truth was logged).
    pub true_force_n: Vec<f64>,
}

/// The traces as CSV (controller, reference, frequency, t, measured, reference, roll, region), for analysis
/// outside the suite.
pub fn traces_csv(traces: &[TrackingTrace]) -> String {
    let mut out = String::from(
        "controller,reference,frequency_hz,t_s,force_n,reference_n,roll_rad,region,true_force_n\n",
    );
    for tr in traces {
        for (i, s) in tr.samples.iter().enumerate() {
            out.push_str(&format!(
                "{},{},{},{:.4},{:.5},{:.5},{:.6},{},{:.5}\n",
                tr.controller,
                tr.case.shape.name(),
                tr.case.hz,
                s.0,
                s.1,
                s.2,
                tr.roll_rad.get(i).copied().unwrap_or(f64::NAN),
                tr.region.get(i).copied().unwrap_or(0),
                tr.true_force_n.get(i).copied().unwrap_or(f64::NAN)
            ));
        }
    }
    out
}

/// Force tracking: two full cycles of each case's reference, after alignment to its start value, for
/// every controller. Returns the table rows and the traces.
pub fn force_tracking(
    sim: &SimConfig,
    ident: &Identified,
    cases: &[TrackingCase],
) -> Result<(Vec<TrackingRow>, Vec<TrackingTrace>), ExperimentError> {
    let mut rows = Vec::new();
    let mut traces = Vec::new();
    for case in cases {
        for controller in TRACKED {
            let motion = Motion::Hold { duration_s: 2.0 / case.hz, reference: case.reference() };
            let cfg = SwabConfig { centroid_regulation: false, ..SwabConfig::default() };
            let (out, _, truth) = run_swab_observed(sim, ident, law(ident, controller)?, cfg, motion)?;
            let track: Vec<_> = out.trace.iter().filter(|r| r.phase == Phase::Track).collect();
            let t0 = track.first().map_or(0.0, |r| r.t_s);
            let true_force_n: Vec<f64> = track.iter().map(|r| truth_at(&truth, r.t_s)).collect();
            let (sum_e2, n) = track
                .iter()
                .zip(&true_force_n)
                .filter(|(_, f)| f.is_finite())
                .fold((0.0, 0usize), |(s, n), (r, f)| (s + (f - r.force_ref_n).powi(2), n + 1));
            let true_rmse_n = (sum_e2 / n.max(1) as f64).sqrt();
            traces.push(TrackingTrace {
                controller: controller.into(),
                case: *case,
                samples: track.iter().map(|r| (r.t_s - t0, r.force_n, r.force_ref_n)).collect(),
                roll_rad: track.iter().map(|r| r.roll_rad).collect(),
                region: track.iter().map(|r| r.region).collect(),
                true_force_n,
            });
            let max_step =
                crate::cell::safety::SafetyConfig::default().max_roll_rate_rad_s * sim.control_period_s;
            let steps = track.windows(2).map(|w| (w[1].roll_rad - w[0].roll_rad).abs());
            let limited = steps.clone().filter(|d| *d >= max_step * (1.0 - 1e-6)).count();
            let rate_limited_pct = 100.0 * limited as f64 / steps.count().max(1) as f64;
            rows.push(TrackingRow {
                controller: controller.into(),
                reference: case.shape.name().into(),
                frequency_hz: case.hz,
                max_ae_n: out.metrics.force_max_ae_n,
                rmse_n: out.metrics.force_rmse_n,
                mae_n: out.metrics.force_mae_n,
                true_rmse_n,
                rate_limited_pct,
                complete: out.complete(),
                fault: out.fault.map(|f| format!("{f} (in {:?})", out.last_phase)),
            });
        }
    }
    Ok((rows, traces))
}

/// The ground-truth sample logged at `t_s` (the same cycle's time, to within a microsecond), NaN if none.
fn truth_at(truth: &[(f64, f64)], t_s: f64) -> f64 {
    let i = truth.partition_point(|(t, _)| *t < t_s - 1e-6);
    match truth.get(i) {
        Some((t, f)) if (t - t_s).abs() <= 1e-6 => *f,
        _ => f64::NAN,
    }
}

/// One candidate of the baseline fine-tuning.
#[derive(Debug, Clone, Serialize)]
pub struct TuningRow {
    pub controller: String,
    pub gain_scale: f64,
    pub rmse_n: f64,
    pub complete: bool,
    /// Why the run stopped, when it did not complete.
    pub fault: Option<String>,
}

/// The tuning reference: a 1 Hz sine over the same 2..12 N span, distinct from the test references.
pub fn tuning_reference() -> ForceReference {
    ForceReference::Sine { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: 1.0 }
}

/// The gain scales of the fine-tuning, the same grid for every controller: 2^(k/2) from 4x down to 1/16x of the
/// starting gains (half-octave steps, so the kept scale is within ~19 % of the grid's best).
pub const TUNING_SCALES: [f64; 13] = [
    4.0,
    2.0 * std::f64::consts::SQRT_2,
    2.0,
    std::f64::consts::SQRT_2,
    1.0,
    std::f64::consts::FRAC_1_SQRT_2,
    0.5,
    0.353_553_390_593_273_8,
    0.25,
    0.176_776_695_296_636_9,
    0.125,
    0.088_388_347_648_318_4,
    0.0625,
];

/// Fine-tunes the baselines after their model-free starting points (PID: Ziegler–Nichols from the relay;
/// SMC: the nominal model fitted to the identification data), as the paper does: every gain of a controller
/// is scaled by one factor from the same grid, on the same tuning run, and the scale with the lowest RMSE
/// that completes is kept. Returns the tuned identification and the tuning log.
pub fn tune_baselines(
    sim: &SimConfig,
    ident: &mut Identified,
    scales: &[f64],
) -> Result<Vec<TuningRow>, ExperimentError> {
    let mut log = Vec::new();
    let cfg = || SwabConfig { centroid_regulation: false, ..SwabConfig::default() };
    let motion = Motion::Hold { duration_s: 2.0, reference: tuning_reference() };
    let (pid0, smc0) = (ident.pid, ident.smc);
    let mut best_pid = (f64::INFINITY, pid0);
    let mut best_smc = (f64::INFINITY, smc0);
    for &s in scales {
        let mut p = pid0;
        p.gains.kp *= s;
        p.gains.ki *= s;
        p.gains.kd *= s;
        let mut m = smc0;
        m.k1 *= s;
        m.k2 *= s;
        m.k_s *= s;
        m.epsilon *= s;
        let (pl, ml) = baseline_laws(&p, &m)?;
        for (name, law) in [("pid", pl), ("smc", ml)] {
            let (out, _) = run_swab(sim, ident, law, cfg(), motion.clone())?;
            let rmse = out.metrics.force_rmse_n;
            log.push(TuningRow {
                controller: name.into(),
                gain_scale: s,
                rmse_n: rmse,
                complete: out.complete(),
                fault: out.fault.map(|f| format!("{f} (in {:?})", out.last_phase)),
            });
            if out.complete() {
                if name == "pid" && rmse < best_pid.0 {
                    best_pid = (rmse, p);
                }
                if name == "smc" && rmse < best_smc.0 {
                    best_smc = (rmse, m);
                }
            }
        }
    }
    ident.pid = best_pid.1;
    ident.smc = best_smc.1;
    Ok(log)
}

/// Fine-tunes SA-KLQR with the same effort as the baselines ([`tune_baselines`]): its one knob, the LQR weight
/// of the force-error integral, is set to Q_I = Q_I0 s^2 for each scale s of the same grid (the integral gain
/// grows roughly like Q_I^1/2, so s is comparable to the baselines' gain scale), every region redesigned from
/// the same identified models, run on the same tuning reference; the lowest RMSE that completes is kept (Q_I0,
/// the identification default, if none does). Why this knob and not the input weight R: scaling R (the first
/// version of this tuning) left the RMSE flat over a 64x range, the loop's proportional bandwidth being far
/// above what the arm delivers either way; the integral weight is what moves it. Returns the tuning log rows
/// ("sa-klqr").
pub fn tune_saklqr(
    sim: &SimConfig,
    ident: &mut Identified,
    icfg: &IdentifyConfig,
    scales: &[f64],
) -> Result<Vec<TuningRow>, ExperimentError> {
    let cfg = SwabConfig { centroid_regulation: false, ..SwabConfig::default() };
    let motion = Motion::Hold { duration_s: 2.0, reference: tuning_reference() };
    let table = ident.models.fsr_calibration.clone();
    let mut log = Vec::new();
    let mut best: Option<(f64, swab_common::models::CellModelSet)> = None;
    for &s in scales {
        if !(s.is_finite() && s > 0.0) {
            return Err(ExperimentError::InvalidParameter {
                name: "tuning scale",
                reason: format!("{s} is not a positive finite number"),
            });
        }
        let mut c = icfg.clone();
        c.q_integral = icfg.q_integral * s * s;
        let models = design_models(sim, &c, &ident.runs, table.clone())?;
        let law = saklqr_law(&models).map_err(IdentifyError::from)?;
        let (out, _) = run_swab(sim, ident, law, cfg.clone(), motion.clone())?;
        let rmse = out.metrics.force_rmse_n;
        log.push(TuningRow {
            controller: "sa-klqr".into(),
            gain_scale: s,
            rmse_n: rmse,
            complete: out.complete(),
            fault: out.fault.map(|f| format!("{f} (in {:?})", out.last_phase)),
        });
        if out.complete() && best.as_ref().is_none_or(|(b, _)| rmse < *b) {
            best = Some((rmse, models));
        }
    }
    if let Some((_, models)) = best {
        ident.models = models;
    }
    Ok(log)
}
