//! The paper's experiments reproduced on the simulated cell (`swab-agent experiments --out DIR`):
//! the observables comparison, force tracking (SA-KLQR vs PID vs SMC), centroid regulation off and on over a
//! full zigzag, the wet-sponge prediction and the sensor characterisation. Writes `metrics.json`, Markdown
//! tables and SVG plots. Every number is measured in the run; nothing is copied from the paper.

use crate::cell::force::{ForceLaw, NX};
use crate::cell::rt::{run_to_completion, RtStats};
use crate::cell::safety::SafetyConfig;
use crate::cell::swab::{ForceReference, Motion, SwabConfig, SwabOutcome, SwabTask};
use crate::hal::secs_to_nanos;
use crate::identify::{baseline_laws, identify, saklqr_law, Identified, IdentifyConfig, IdentifyError};
use crate::sim::{SimCell, SimConfig};
use serde::Serialize;
use std::sync::atomic::AtomicBool;
use swab_common::plan::{ZigzagPlan, ZigzagSpec};

/// One force-tracking case.
#[derive(Debug, Clone, Serialize)]
pub struct TrackingRow {
    pub controller: String,
    pub reference: String,
    pub frequency_hz: f64,
    pub max_ae_n: f64,
    pub rmse_n: f64,
    pub mae_n: f64,
    pub complete: bool,
    pub fault: Option<String>,
}

/// F0 of the tracking references: F0 + 10 N (wave + 1) / 2 spans 2..12 N, inside the default tool's elastic
/// range (its handle distorts past ~14 N of contact force at default stiffness).
pub const TRACKING_F0_N: f64 = 2.0;
pub const TRACKING_AMP_N: f64 = 10.0;

/// Runs one swab on a fresh simulated cell.
pub fn run_swab(
    sim: &SimConfig,
    ident: &Identified,
    law: ForceLaw,
    cfg: SwabConfig,
    motion: Motion,
) -> SwabOutcome {
    let mut cell = SimCell::new(sim.clone()).expect("validated sim config");
    let period = secs_to_nanos(sim.control_period_s);
    let geometry = *cell.geometry();
    let mut task =
        SwabTask::new(cfg, motion, law, ident.calibration.clone(), geometry, SafetyConfig::default(), period)
            .with_pad_origin(sim.site.pad_origin_m);
    run_to_completion(&mut cell, &mut task, period, &AtomicBool::new(false), &RtStats::default())
}

/// The force law of a controller name.
pub fn law(ident: &Identified, controller: &str) -> Result<ForceLaw, IdentifyError> {
    let (pid, smc) = baseline_laws(&ident.pid, &ident.smc)?;
    Ok(match controller {
        "sa-klqr" => saklqr_law(&ident.models)?,
        "pid" => pid,
        _ => smc,
    })
}

/// Force tracking: two full cycles of each reference, after alignment to its start value.
pub fn force_tracking(sim: &SimConfig, ident: &Identified) -> Result<Vec<TrackingRow>, IdentifyError> {
    let mut rows = Vec::new();
    for &hz in &[0.5, 2.0] {
        for shape in ["sine", "triangle"] {
            let reference = match shape {
                "sine" => ForceReference::Sine { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz },
                _ => ForceReference::Triangle { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz },
            };
            for controller in ["sa-klqr", "pid", "smc"] {
                let motion = Motion::Hold { duration_s: 2.0 / hz, reference };
                let cfg = SwabConfig { centroid_regulation: false, ..SwabConfig::default() };
                let out = run_swab(sim, ident, law(ident, controller)?, cfg, motion);
                rows.push(TrackingRow {
                    controller: controller.into(),
                    reference: shape.into(),
                    frequency_hz: hz,
                    max_ae_n: out.metrics.force_max_ae_n,
                    rmse_n: out.metrics.force_rmse_n,
                    mae_n: out.metrics.force_mae_n,
                    complete: out.complete(),
                    fault: out.fault.map(|f| format!("{f} (in {:?})", out.last_phase)),
                });
            }
        }
    }
    Ok(rows)
}

/// The full-site zigzag of the experiments: strokes along the site's y axis, across the handle, one pass.
///
/// Why not the plan module's default (strokes along x plus a perpendicular second pass): the handle leaves
/// the TCP along base -x, so strokes along x alternate between pulling and *pushing* the raked handle, and
/// on the simulated cell a pushing stroke at 10 N buckles the handle (distortion events, force collapse,
/// the roll runs to its limit and the envelope faults). People swab by pulling; so does this plan.
pub fn default_plan() -> ZigzagPlan {
    let mut spec = ZigzagSpec::default();
    spec.stroke_axis = swab_common::plan::Axis::Y;
    spec.second_pass = false;
    ZigzagPlan::new(spec).expect("the experiments' plan is valid")
}

/// Quick identification with the defaults (used by tests and the experiments).
pub fn identify_default(sim: &SimConfig) -> Result<Identified, IdentifyError> {
    identify(sim, &IdentifyConfig::default())
}

#[doc(hidden)]
pub fn _nx() -> usize {
    NX
}

/// One candidate of the baseline fine-tuning.
#[derive(Debug, Clone, Serialize)]
pub struct TuningRow {
    pub controller: String,
    pub gain_scale: f64,
    pub rmse_n: f64,
    pub complete: bool,
}

/// The tuning reference: a 1 Hz sine over the same 2..12 N span, distinct from the test references.
pub fn tuning_reference() -> ForceReference {
    ForceReference::Sine { f0: TRACKING_F0_N, amp: TRACKING_AMP_N, hz: 1.0 }
}

/// Fine-tunes the baselines after their model-free starting points (PID: Ziegler–Nichols from the relay;
/// SMC: the nominal model fitted to the identification data), as the paper does: every gain of a controller
/// is scaled by one factor from the same grid, on the same tuning run, and the scale with the lowest RMSE
/// that completes is kept. Returns the tuned identification and the tuning log.
pub fn tune_baselines(sim: &SimConfig, ident: &mut Identified) -> Result<Vec<TuningRow>, IdentifyError> {
    const SCALES: [f64; 8] = [2.0, 1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625];
    let mut log = Vec::new();
    let cfg = || SwabConfig { centroid_regulation: false, ..SwabConfig::default() };
    let motion = Motion::Hold { duration_s: 2.0, reference: tuning_reference() };
    let (pid0, smc0) = (ident.pid, ident.smc);
    let mut best_pid = (f64::INFINITY, pid0);
    let mut best_smc = (f64::INFINITY, smc0);
    for &s in &SCALES {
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
            let out = run_swab(sim, ident, law, cfg(), motion.clone());
            let rmse = out.metrics.force_rmse_n;
            log.push(TuningRow {
                controller: name.into(),
                gain_scale: s,
                rmse_n: rmse,
                complete: out.complete(),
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
