//! Experiment 3, centroid regulation off and on: the same full zigzag with SA-KLQR force control, once as
//! standard force tracking and once with the centroid-based fuzzy regulation (Algorithm 2) on top.

use super::{run_swab, tracking::law, ExperimentError};
use crate::cell::swab::{Motion, Phase, SwabConfig};
use crate::identify::Identified;
use crate::sim::SimConfig;
use serde::Serialize;
use swab_common::plan::ZigzagPlan;

/// One zigzag run's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct CentroidRow {
    /// Mean eq. D (pad centroid to planned sponge position) over the tracking phase, cm.
    pub centroid_error_cm: f64,
    /// Pad-measured coverage of the site, %.
    pub coverage_pct: f64,
    /// Mean |F - F_ref| / F_ref over the tracking phase, %.
    pub force_error_pct: f64,
    /// Time spent tracking the zigzag (phase 2), s.
    pub completion_s: f64,
    /// Tool distortion events counted by the simulated cell over the whole swab.
    pub distortion_events: u64,
    pub force_rmse_n: f64,
    pub roll_corrections: u32,
    pub complete: bool,
    pub fault: Option<String>,
}

/// Both runs and their centroid-error series (time since tracking began s, D cm) for the plot.
#[derive(Debug, Clone, Serialize)]
pub struct CentroidStudy {
    pub standard: CentroidRow,
    pub regulated: CentroidRow,
    #[serde(skip)]
    pub series: [Vec<(f64, f64)>; 2],
}

/// Runs the zigzag `plan` with SA-KLQR, centroid regulation off then on.
pub fn centroid_regulation(
    sim: &SimConfig,
    ident: &Identified,
    plan: &ZigzagPlan,
) -> Result<CentroidStudy, ExperimentError> {
    let mut rows = Vec::with_capacity(2);
    let mut series: [Vec<(f64, f64)>; 2] = [Vec::new(), Vec::new()];
    for (i, regulate) in [false, true].into_iter().enumerate() {
        let cfg = SwabConfig { centroid_regulation: regulate, ..SwabConfig::default() };
        let (out, counters) =
            run_swab(sim, ident, law(ident, "sa-klqr")?, cfg, Motion::Zigzag(plan.clone()))?;
        let track = out.trace.iter().filter(|r| r.phase == Phase::Track);
        let t0 = out.trace.iter().find(|r| r.phase == Phase::Track).map_or(0.0, |r| r.t_s);
        series[i] = track.filter_map(|r| r.centroid_error_m.map(|d| (r.t_s - t0, 100.0 * d))).collect();
        let m = out.metrics;
        rows.push(CentroidRow {
            centroid_error_cm: 100.0 * m.centroid_error_m,
            coverage_pct: m.coverage_pct,
            force_error_pct: m.force_error_pct,
            completion_s: m.tracking_s,
            distortion_events: counters.distortion_events,
            force_rmse_n: m.force_rmse_n,
            roll_corrections: m.roll_corrections,
            complete: out.fault.is_none(),
            fault: out.fault.map(|f| format!("{f} (in {:?})", out.last_phase)),
        });
    }
    let regulated = rows.pop().expect("two runs");
    let standard = rows.pop().expect("two runs");
    Ok(CentroidStudy { standard, regulated, series })
}
