//! Experiment 2, force tracking: SA-KLQR against PID, `pid-ff` and SMC on sine and triangle references, and
//! the tuning every law gets alike: the same budget of candidate runs of the same pattern search over three
//! knobs per law, on tuning references and a noise seed disjoint from the test's ([`tune_all`]).

use super::{run_swab_observed, ExperimentError};
use crate::cell::force::saklqr_law;
use crate::cell::force::ForceLaw;
use crate::cell::swab::{ForceReference, Motion, Phase, SwabConfig};
use crate::identify::{baseline_laws, design_models, pid_ff_law, Identified, IdentifyConfig, IdentifyError};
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

/// The controllers compared, by their metrics names: the paper's three and `pid-ff`.
pub const CONTROLLERS: [&str; 4] = ["sa-klqr", "pid", "pid-ff", "smc"];
/// The classical baselines SA-KLQR is judged against.
pub const BASELINES: [&str; 3] = ["pid", "pid-ff", "smc"];

/// SA-KLQR with the constrained reference preview (`swab_common::control::preview`) switched on, same models
/// and tuned weights: tracked beside the paper's three so every run shows what the preview does (it is not
/// the default law; README, "The paper's experiments").
pub const PREVIEW_CONTROLLER: &str = "sa-klqr-preview";
/// Its horizon, control periods (30 ms): longer horizons were worse on every case measured (30 steps: 2 Hz
/// sine 0.79 N against 0.48 N at 15, seed 1), the linear regional model's prediction being what limits it.
pub const PREVIEW_HORIZON: usize = 15;
/// Every controller the force-tracking table holds: [`CONTROLLERS`], then the preview variant.
pub const TRACKED: [&str; 5] = ["sa-klqr", "pid", "pid-ff", "smc", PREVIEW_CONTROLLER];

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
        "pid-ff" => Ok(pid_ff_law(&ident.pid_ff)?),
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
            let run = run_case(sim, ident, law(ident, controller)?, case.reference(), 2.0 / case.hz)?;
            let (out, true_force_n, true_rmse_n) = (run.outcome, run.true_force_n, run.true_rmse_n);
            let track: Vec<_> = out.trace.iter().filter(|r| r.phase == Phase::Track).collect();
            let t0 = track.first().map_or(0.0, |r| r.t_s);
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

/// One tuning candidate.
#[derive(Debug, Clone, Serialize)]
pub struct TuningRow {
    pub controller: String,
    /// Candidate index in the law's search (0: the starting point).
    pub candidate: usize,
    /// The knobs' multipliers of the starting point, in the order of [`knobs`].
    pub multipliers: Vec<f64>,
    /// The first multiplier: the overall gain scale for the baselines, R's for SA-KLQR.
    pub gain_scale: f64,
    /// Mean true-force RMSE over the tuning references, N (what the search minimises; infinite when a run
    /// did not complete).
    pub true_rmse_n: f64,
    /// Mean FSR RMSE over them, N.
    pub rmse_n: f64,
    pub complete: bool,
    /// Why a run stopped, when one did not complete.
    pub fault: Option<String>,
}

/// Candidate runs every law's tuning gets (the starting point included).
pub const TUNING_BUDGET: usize = 16;
/// Offset of the tuning runs' noise seed from the test's: tuning never sees the test's noise.
pub const TUNING_SEED_OFFSET: u64 = 0x7E57_5EED;

/// The tuning references: a 1 Hz sine and a 1.25 Hz triangle over the test's 2..12 N span, two cycles each —
/// neither is a test reference (0.5 and 2 Hz), and between them they ask for both smooth and cornered motion.
pub fn tuning_references() -> [(ForceReference, f64); 2] {
    [
        (ForceReference::Sine { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: 1.0 }, 2.0),
        (ForceReference::Triangle { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: 1.25 }, 1.6),
    ]
}

/// The three knobs of a law's tuning, each a multiplier of its starting value.
pub fn knobs(controller: &str) -> [&'static str; 3] {
    match controller {
        "pid" => ["gain", "Ti", "Td"],
        "pid-ff" => ["gain", "Ti", "lead"],
        "smc" => ["gain", "lambda2", "phi"],
        _ => ["R", "Q_I", "du_max"],
    }
}

/// log2 bounds of the search: 1/64x .. 16x of every starting value; SA-KLQR's increment bound only down
/// (its start is the safety envelope's roll-rate limit, which clamps anything above it).
fn knob_bounds(controller: &str) -> ([f64; 3], [f64; 3]) {
    if controller == "sa-klqr" {
        ([-6.0, -6.0, -3.0], [4.0, 4.0, 0.0])
    } else {
        ([-6.0; 3], [4.0; 3])
    }
}

/// Compass (pattern) search in log2 of the knobs (Kolda, Lewis & Torczon 2003): from the starting point,
/// try +-step on each knob in turn, move to the first improvement, halve the step when none improves; stop
/// after `budget` evaluations. Moves outside the bounds, and points already evaluated, are skipped without
/// spending budget. Returns the best point.
fn pattern_search<E>(
    budget: usize,
    (lo, hi): ([f64; 3], [f64; 3]),
    mut eval: impl FnMut(&[f64; 3]) -> Result<f64, E>,
) -> Result<[f64; 3], E> {
    let mut x = [0.0; 3];
    let mut fx = eval(&x)?;
    let mut seen = vec![x];
    let (mut used, mut step) = (1, 1.0);
    while used < budget && step >= 0.125 {
        let mut improved = false;
        'knobs: for i in 0..3 {
            for sign in [1.0, -1.0] {
                let mut y = x;
                y[i] += sign * step;
                if y[i] < lo[i] || y[i] > hi[i] || seen.iter().any(|p| p == &y) {
                    continue;
                }
                if used >= budget {
                    break 'knobs;
                }
                let fy = eval(&y)?;
                seen.push(y);
                used += 1;
                if fy < fx {
                    (x, fx, improved) = (y, fy, true);
                    break;
                }
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    Ok(x)
}

/// A candidate law of `controller` at knob multipliers `m` (and, for SA-KLQR, its redesigned models).
fn candidate(
    sim: &SimConfig,
    ident: &Identified,
    icfg: &IdentifyConfig,
    controller: &str,
    m: [f64; 3],
) -> Result<(ForceLaw, Option<swab_common::models::CellModelSet>), ExperimentError> {
    Ok(match controller {
        "pid" => {
            let p = scaled_pid(&ident.pid, m[0], m[1], m[2]);
            (baseline_laws(&p, &ident.smc)?.0, None)
        }
        "pid-ff" => {
            let mut c = ident.pid_ff.clone();
            c.pid = scaled_pid(&c.pid, m[0], m[1], 1.0);
            c.lead_s *= m[2];
            (pid_ff_law(&c)?, None)
        }
        "smc" => {
            let mut c = ident.smc;
            c.k1 *= m[0];
            c.k2 *= m[0];
            c.k_s *= m[0];
            c.epsilon *= m[0] * m[2];
            c.phi *= m[2];
            c.lambda2 *= m[1];
            (baseline_laws(&ident.pid, &c)?.1, None)
        }
        _ => {
            let mut c = icfg.clone();
            c.r_roll_increment *= m[0];
            c.q_integral *= m[1];
            c.max_roll_increment_rad *= m[2];
            let models = design_models(sim, &c, &ident.runs, ident.models.fsr_calibration.clone())?;
            (saklqr_law(&models).map_err(IdentifyError::from)?, Some(models))
        }
    })
}

/// PID gains scaled: all by `gain`, the integral time by `ti`, the derivative time by `td`; the derivative
/// filter (Td / 10) and the tracking time (Ti / 2) follow.
fn scaled_pid(
    p0: &swab_common::control::PidConfig,
    gain: f64,
    ti: f64,
    td: f64,
) -> swab_common::control::PidConfig {
    let mut p = *p0;
    p.gains.kp *= gain;
    p.gains.ki *= gain / ti;
    p.gains.kd *= gain * td;
    p.derivative_filter_tau = (p.gains.kd / p.gains.kp.max(1e-12)) / 10.0;
    p.tracking_time = (p.gains.kp / p.gains.ki.max(1e-12)).max(p.dt) / 2.0;
    p
}

/// Tunes every law of [`CONTROLLERS`] alike: [`pattern_search`] over its three [`knobs`] with the same
/// `budget` of candidates, each scored by its mean true-force RMSE over [`tuning_references`] on a cell whose
/// noise seed is offset by [`TUNING_SEED_OFFSET`] from `sim`'s; a candidate that does not complete every
/// reference scores infinity. The best candidate is kept in `ident` (SA-KLQR's redesigned models included).
/// `icfg` is the identification's configuration (SA-KLQR's starting weights and bound). Returns the log.
pub fn tune_all(
    sim: &SimConfig,
    ident: &mut Identified,
    icfg: &IdentifyConfig,
    budget: usize,
) -> Result<Vec<TuningRow>, ExperimentError> {
    if budget == 0 {
        return Err(ExperimentError::InvalidParameter {
            name: "tuning budget",
            reason: "at least one candidate (the starting point) is needed".into(),
        });
    }
    let mut tsim = sim.clone();
    tsim.seed = sim.seed.wrapping_add(TUNING_SEED_OFFSET);
    let mut log = Vec::new();
    for controller in CONTROLLERS {
        let mut index = 0;
        let best = pattern_search(budget, knob_bounds(controller), |x| {
            let m = x.map(f64::exp2);
            let (mut sum_true, mut sum_fsr, mut fault) = (0.0, 0.0, None);
            for (reference, duration_s) in tuning_references() {
                // A candidate the design refuses (SA-KLQR's DARE at extreme weights) scores infinity.
                let law = match candidate(sim, ident, icfg, controller, m) {
                    Ok((law, _)) => law,
                    Err(e) => {
                        fault = Some(format!("design refused: {e}"));
                        break;
                    }
                };
                let run = run_case(&tsim, ident, law, reference, duration_s)?;
                sum_true += run.true_rmse_n;
                sum_fsr += run.outcome.metrics.force_rmse_n;
                if fault.is_none() {
                    fault = run.outcome.fault.map(|f| format!("{f} (in {:?})", run.outcome.last_phase));
                }
            }
            let n = tuning_references().len() as f64;
            let complete = fault.is_none();
            let score = if complete { sum_true / n } else { f64::INFINITY };
            log.push(TuningRow {
                controller: controller.into(),
                candidate: index,
                multipliers: m.to_vec(),
                gain_scale: m[0],
                true_rmse_n: score,
                rmse_n: sum_fsr / n,
                complete,
                fault,
            });
            index += 1;
            Ok::<f64, ExperimentError>(score)
        })?;
        let (law, models) = candidate(sim, ident, icfg, controller, best.map(f64::exp2))?;
        match law {
            ForceLaw::Pid { .. } => {
                ident.pid = scaled_pid(&ident.pid, best[0].exp2(), best[1].exp2(), best[2].exp2())
            }
            ForceLaw::PidFf(_) => {
                ident.pid_ff.pid = scaled_pid(&ident.pid_ff.pid, best[0].exp2(), best[1].exp2(), 1.0);
                ident.pid_ff.lead_s *= best[2].exp2();
            }
            ForceLaw::Smc { cfg, .. } => ident.smc = cfg,
            ForceLaw::SaKlqr(_) => {
                if let Some(models) = models {
                    ident.models = models;
                }
            }
        }
    }
    Ok(log)
}

/// One tracking run and what the surface felt during it.
pub struct CaseRun {
    pub outcome: crate::cell::swab::SwabOutcome,
    /// The simulator's contact force at each tracking-phase trace row, N (NaN where none was logged).
    pub true_force_n: Vec<f64>,
    /// RMSE of that force against the reference over the tracking phase, N.
    pub true_rmse_n: f64,
}

/// Holds `reference` for `duration_s` after alignment with `law` on a fresh cell `sim`.
pub fn run_case(
    sim: &SimConfig,
    ident: &Identified,
    law: ForceLaw,
    reference: ForceReference,
    duration_s: f64,
) -> Result<CaseRun, ExperimentError> {
    run_case_with(sim, ident, law, reference, duration_s, hold_config(false))
}

/// The swab settings of a hold case: centroid regulation off, the force estimate on or off.
pub fn hold_config(estimate: bool) -> SwabConfig {
    SwabConfig {
        centroid_regulation: false,
        force_estimate: crate::cell::estimate::ForceEstimateConfig {
            enabled: estimate,
            ..crate::cell::estimate::ForceEstimateConfig::default()
        },
        ..SwabConfig::default()
    }
}

/// [`run_case`] with the swab's settings `cfg` (the force estimate off, for one).
pub fn run_case_with(
    sim: &SimConfig,
    ident: &Identified,
    law: ForceLaw,
    reference: ForceReference,
    duration_s: f64,
    cfg: SwabConfig,
) -> Result<CaseRun, ExperimentError> {
    let motion = Motion::Hold { duration_s, reference };
    let (outcome, _, truth) = run_swab_observed(sim, ident, law, cfg, motion)?;
    let true_force_n: Vec<f64> =
        outcome.trace.iter().filter(|r| r.phase == Phase::Track).map(|r| truth_at(&truth, r.t_s)).collect();
    let (sum_e2, n) = outcome
        .trace
        .iter()
        .filter(|r| r.phase == Phase::Track)
        .zip(&true_force_n)
        .filter(|(_, f)| f.is_finite())
        .fold((0.0, 0usize), |(s, n), (r, f)| (s + (f - r.force_ref_n).powi(2), n + 1));
    // No tracking sample at all (a fault before tracking): no measured error, infinite.
    let true_rmse_n = if n == 0 { f64::INFINITY } else { (sum_e2 / n as f64).sqrt() };
    Ok(CaseRun { outcome, true_force_n, true_rmse_n })
}
