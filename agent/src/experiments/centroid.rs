//! Experiment 3, centroid regulation off and on: the same full zigzag with SA-KLQR force control, once as
//! standard force tracking and once with the centroid-based fuzzy regulation (Algorithm 2) on top — on the
//! experiments' plan, and on a case built so that regulation off loses coverage ([`coverage_case`]), where
//! the study can fail.
//!
//! The regulator lowers the force reference while it corrects (its force factor), so the force error is
//! reported twice: against the reference actually applied (what the force loop was asked to hold: the
//! target's measure) and against the unscaled reference (`force_error_pct`, named as such).

use super::{run_swab, tracking::law, ExperimentError};
use crate::cell::swab::{Motion, Phase, SwabConfig};
use crate::identify::Identified;
use crate::sim::SimConfig;
use serde::Serialize;
use swab_common::plan::{ZigzagPlan, ZigzagSpec};

/// One zigzag run's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct CentroidRow {
    /// Mean eq. D (pad centroid to planned sponge position) over the tracking phase, cm.
    pub centroid_error_cm: f64,
    /// Pad-measured coverage of the site, %.
    pub coverage_pct: f64,
    /// Mean |F - F_ref| / F_ref over the tracking phase against the *unscaled* reference, %.
    pub force_error_pct: f64,
    /// The same against the reference actually applied (the unscaled one times the regulator's force
    /// factor), %.
    pub force_error_applied_pct: f64,
    /// Time spent tracking the zigzag (phase 2), s.
    pub completion_s: f64,
    /// Tool distortion events counted by the simulated cell over the whole swab.
    pub distortion_events: u64,
    pub force_rmse_n: f64,
    pub roll_corrections: u32,
    pub complete: bool,
    pub fault: Option<String>,
}

/// A case run off and on.
#[derive(Debug, Clone, Serialize)]
pub struct CentroidPair {
    /// What the case is.
    pub case: String,
    pub standard: CentroidRow,
    pub regulated: CentroidRow,
}

/// Both runs and their centroid-error series (time since tracking began s, D cm) for the plot, and the
/// coverage case.
#[derive(Debug, Clone, Serialize)]
pub struct CentroidStudy {
    pub standard: CentroidRow,
    pub regulated: CentroidRow,
    /// The case where regulation off loses coverage ([`coverage_case`]).
    pub coverage_case: CentroidPair,
    #[serde(skip)]
    pub series: [Vec<(f64, f64)>; 2],
}

/// The coverage case: the experiments' zigzag with its strokes spaced for the sponge's whole footprint
/// across the strokes (40 mm along the handle, no overlap), so the strokes only tile the site while the
/// contact keeps its full width; the cell and its identification are the experiments' own.
pub fn coverage_case(spec: &ZigzagSpec) -> (ZigzagSpec, &'static str) {
    let mut s = spec.clone();
    s.sponge_width = 0.04;
    s.spacing = swab_common::plan::Spacing::Overlap(0.0);
    (s, "strokes spaced for the full 40 mm footprint, no overlap")
}

/// The rows of a zigzag with centroid regulation off and on, and their D series (t, D).
type PairRun = ([CentroidRow; 2], [Vec<(f64, f64)>; 2]);

/// One zigzag off and on; returns the rows and the D series.
fn run_pair(sim: &SimConfig, ident: &Identified, plan: &ZigzagPlan) -> Result<PairRun, ExperimentError> {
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
            force_error_applied_pct: m.force_error_applied_pct,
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
    Ok(([standard, regulated], series))
}

/// Runs the zigzag `plan` with SA-KLQR, centroid regulation off then on, and the same on the coverage case.
pub fn centroid_regulation(
    sim: &SimConfig,
    ident: &Identified,
    plan: &ZigzagPlan,
) -> Result<CentroidStudy, ExperimentError> {
    let ([standard, regulated], series) = run_pair(sim, ident, plan)?;
    let (spec, case) = coverage_case(plan.spec());
    let spaced = ZigzagPlan::new(spec).map_err(|e| ExperimentError::Plan(e.to_string()))?;
    let ([s, r], _) = run_pair(sim, ident, &spaced)?;
    let coverage_case = CentroidPair { case: case.into(), standard: s, regulated: r };
    Ok(CentroidStudy { standard, regulated, coverage_case, series })
}
