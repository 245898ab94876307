//! The paper's experiments reproduced on the simulated cell (`swab-agent experiments --out DIR`):
//! the observables comparison, force tracking (SA-KLQR vs PID vs SMC), centroid regulation off and on over a
//! full zigzag, the wet-sponge prediction and the sensor characterisation. Writes `metrics.json`, Markdown
//! tables and SVG plots. Every number is measured in the run; nothing is copied from the paper.

use crate::cell::force::{ForceLaw, NX};
use crate::cell::rt::{run_to_completion, RtStats};
use crate::cell::safety::SafetyConfig;
use crate::cell::swab::{ForceReference, Motion, SwabConfig, SwabOutcome, SwabTask};
use crate::hal::secs_to_nanos;
use crate::identify::{baseline_laws, identify, saklqr_law, IdentifyConfig, IdentifyError, Identified};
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

/// F0 of the tracking references: F0 + 10 N (wave + 1) / 2 spans 5..15 N.
pub const TRACKING_F0_N: f64 = 5.0;
pub const TRACKING_AMP_N: f64 = 10.0;

/// Runs one swab on a fresh simulated cell.
pub fn run_swab(sim: &SimConfig, ident: &Identified, law: ForceLaw, cfg: SwabConfig, motion: Motion) -> SwabOutcome {
    let mut cell = SimCell::new(sim.clone()).expect("validated sim config");
    let period = secs_to_nanos(sim.control_period_s);
    let geometry = *cell.geometry();
    let mut task = SwabTask::new(cfg, motion, law, ident.calibration.clone(), geometry, SafetyConfig::default(), period)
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

/// The default full-site zigzag of the experiments.
pub fn default_plan() -> ZigzagPlan {
    ZigzagPlan::new(ZigzagSpec::default()).expect("default plan is valid")
}

/// Quick identification with the defaults (used by tests and the experiments).
pub fn identify_default(sim: &SimConfig) -> Result<Identified, IdentifyError> {
    identify(sim, &IdentifyConfig::default())
}

#[doc(hidden)]
pub fn _nx() -> usize {
    NX
}
