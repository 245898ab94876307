//! The paper's experiments reproduced on the simulated cell (`swab-agent experiments --out DIR`):
//! the observables comparison, force tracking (SA-KLQR vs PID, `pid-ff` and SMC, every law tuned alike on
//! references and a seed disjoint from the test), robustness to a mismatched cell and a splash, centroid
//! regulation off and on over a full zigzag, the wet-sponge prediction and the sensor characterisation. Writes `metrics.json`, Markdown
//! tables and SVG plots. Every number is measured in the run; nothing is copied from the paper, and the
//! paper's targets are checked against the measured numbers ([`report::targets`]).

pub mod centroid;
pub mod observables;
pub mod plots;
pub mod report;
pub mod robustness;
pub mod tracking;
pub mod wet;

use crate::cell::force::ForceLaw;
use crate::cell::rt::{run_to_completion, Cycle, CycleTask, RtStats};
use crate::cell::safety::SafetyConfig;
use crate::cell::swab::{Motion, SwabConfig, SwabError, SwabOutcome, SwabTask};
use crate::hal::secs_to_nanos;
use crate::identify::{identify, Identified, IdentifyConfig, IdentifyError};
use crate::sim::pad::pad_force_calibration;
use crate::sim::{SimCell, SimConfig, SimCounters};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use swab_common::plan::{ZigzagPlan, ZigzagSpec};

pub use centroid::{centroid_regulation, CentroidRow, CentroidStudy};
pub use observables::{observables_study, ObservableRow, ObservablesConfig};
pub use report::{centroid_targets, targets, Metrics, TargetCheck};
pub use robustness::{robustness, splash, RobustnessRow, SplashRow};
pub use tracking::{force_tracking, law, paper_cases, tune_all, TrackingCase, TrackingRow, TuningRow};
pub use wet::{soaked_sponge, wet_sponge, SoakedRow, WetConfig, WetSponge};

/// Errors of the experiments.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("identification: {0}")]
    Identify(#[from] IdentifyError),
    #[error("simulated cell: {0}")]
    Sim(#[from] crate::sim::SimError),
    #[error("swab: {0}")]
    Swab(#[from] SwabError),
    #[error("koopman: {0}")]
    Koopman(#[from] swab_common::koopman::KoopmanError),
    #[error("zigzag plan: {0}")]
    Plan(String),
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    #[error("{what} {index} has {samples} samples, too few to split into training and held-out parts")]
    TooShort { what: &'static str, index: usize, samples: usize },
    #[error("writing {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("serialising metrics: {0}")]
    Json(#[from] serde_json::Error),
    #[error("plotting {path}: {message}")]
    Plot { path: String, message: String },
}

/// Runs one swab on a fresh simulated cell; returns the outcome and the cell's event counters (tool
/// distortion events and the like), read after the swab.
pub fn run_swab(
    sim: &SimConfig,
    ident: &Identified,
    law: ForceLaw,
    cfg: SwabConfig,
    motion: Motion,
) -> Result<(SwabOutcome, SimCounters), ExperimentError> {
    run_swab_observed(sim, ident, law, cfg, motion).map(|(out, counters, _)| (out, counters))
}

/// [`run_swab`] that also returns the simulator's ground truth of every cycle: (time since the swab
/// started, s, true contact force on the surface, N), read at the instant the cycle measured. The cell loop
/// sees only the FSR; this is what the surface felt, noise and calibration error aside.
pub fn run_swab_observed(
    sim: &SimConfig,
    ident: &Identified,
    law: ForceLaw,
    cfg: SwabConfig,
    motion: Motion,
) -> Result<(SwabOutcome, SimCounters, Truth), ExperimentError> {
    let mut cell = SimCell::new(sim.clone())?;
    let period = secs_to_nanos(sim.control_period_s);
    let geometry = *cell.geometry();
    let estimate = cfg.force_estimate.enabled;
    let task = SwabTask::new(
        cfg,
        motion,
        law,
        ident.calibration.clone(),
        geometry,
        SafetyConfig::default(),
        period,
    )?
    .with_pad_origin(sim.site.pad_origin_m);
    // The cell's pad commissioned as a force sensor, as `swab-agent run` does on the simulated cell.
    let task = if estimate { task.with_pad_force_calibration(pad_force_calibration(sim)?)? } else { task };
    let mut observed = WithTruth { task, t0: 0, truth: Vec::new() };
    let out =
        run_to_completion(&mut cell, &mut observed, period, &AtomicBool::new(false), &RtStats::default())?;
    Ok((out, cell.counters(), observed.truth))
}

/// Ground truth per cycle: (time since the swab started, s; true contact force, N).
pub type Truth = Vec<(f64, f64)>;

/// A swab task with the simulator's true contact force logged after each cycle (before time advances).
struct WithTruth {
    task: SwabTask,
    t0: crate::hal::Nanos,
    truth: Truth,
}

impl CycleTask<SimCell> for WithTruth {
    type Outcome = SwabOutcome;
    type Error = SwabError;
    fn start(&mut self, hw: &mut SimCell, now: crate::hal::Nanos) -> Result<(), SwabError> {
        self.t0 = now;
        self.task.start(hw, now)
    }
    fn cycle(&mut self, hw: &mut SimCell, now: crate::hal::Nanos, abort: bool) -> Cycle<SwabOutcome> {
        let c = self.task.cycle(hw, now, abort);
        self.truth.push((crate::hal::nanos_to_secs(now.saturating_sub(self.t0)), hw.truth().contact_force_n));
        c
    }
}

/// The full-site zigzag of the experiments: strokes along the site's y axis, across the handle, one pass.
///
/// Why not the plan module's default (strokes along x plus a perpendicular second pass): both complete on the
/// simulated cell (`cell_loop::strokes_along_the_handle_complete_both_ways`), but strokes across the handle
/// are the harder case for the centroid regulation — the sponge's friction lag then lies along the roll axis,
/// where no roll can move the pressure centre — and one pass keeps the run comparable to the paper's ~90 s
/// swab. (An earlier version chose this plan because pushing strokes along x buckled the handle; that was a
/// sign error in the simulated face tilt, since fixed.)
pub fn default_plan() -> Result<ZigzagPlan, ExperimentError> {
    ZigzagPlan::new(pulling_plan_spec()).map_err(|e| ExperimentError::Plan(e.to_string()))
}

/// The spec of [`default_plan`].
pub fn pulling_plan_spec() -> ZigzagSpec {
    let mut spec = ZigzagSpec::default();
    spec.stroke_axis = swab_common::plan::Axis::Y;
    spec.second_pass = false;
    spec
}

/// How much of the suite to run.
#[derive(Debug, Clone)]
pub struct SuiteConfig {
    pub identify: IdentifyConfig,
    pub observables: ObservablesConfig,
    pub tracking_cases: Vec<TrackingCase>,
    /// Candidate runs of every law's tuning ([`tune_all`]).
    pub tuning_budget: usize,
    /// Run the mismatch and splash tests.
    pub robustness: bool,
    /// Run the centroid-regulation zigzags and the wet-sponge prediction (off: a tracking-only run, as the
    /// multi-seed family table uses; `metrics.json` then has no `centroid_regulation` and `wet_sponge`).
    pub zigzag_and_wet: bool,
    /// The zigzag of the centroid-regulation study.
    pub plan: ZigzagSpec,
    pub wet: WetConfig,
    /// Run the sensor characterisation (writes its own files).
    pub characterize: bool,
}

impl Default for SuiteConfig {
    /// The full suite as the paper runs it.
    fn default() -> Self {
        Self {
            identify: IdentifyConfig::default(),
            observables: ObservablesConfig::default(),
            tracking_cases: paper_cases(),
            tuning_budget: tracking::TUNING_BUDGET,
            robustness: true,
            zigzag_and_wet: true,
            plan: pulling_plan_spec(),
            wet: WetConfig::default(),
            characterize: true,
        }
    }
}

/// Everything the suite measured, before it is written.
pub struct SuiteResult {
    pub metrics: Metrics,
    pub traces: Vec<tracking::TrackingTrace>,
    pub centroid: Option<CentroidStudy>,
}

/// Runs every experiment on the simulated cell `sim`.
pub fn run_suite(sim: &SimConfig, cfg: &SuiteConfig) -> Result<SuiteResult, ExperimentError> {
    let progress = swab_host::Progress::new(7, "experiments");
    progress.set_message("identification");
    let icfg = identification_for(sim, &cfg.identify);
    let mut ident = identify(sim, &icfg)?;
    progress.inc(1);
    progress.set_message("observables");
    let observables = observables_study(&ident.sweeps, &cfg.observables)?;
    progress.inc(1);
    progress.set_message("same-budget tuning");
    let tuning = tune_all(sim, &mut ident, &icfg, cfg.tuning_budget)?;
    progress.inc(1);
    progress.set_message("force tracking");
    let (tracking, traces) = force_tracking(sim, &ident, &cfg.tracking_cases)?;
    progress.inc(1);
    progress.set_message("mismatch and splash");
    let (robust, splashes, soaked) = if cfg.robustness {
        let nominal = |c: &str, case: &TrackingCase| {
            tracking
                .iter()
                .find(|r| r.controller == c && r.reference == case.shape.name() && r.frequency_hz == case.hz)
                .map_or(f64::NAN, |r| r.true_rmse_n)
        };
        (
            robustness(sim, &ident, &cfg.tracking_cases, nominal)?,
            splash(sim, &ident)?,
            soaked_sponge(sim, &ident, &cfg.tracking_cases)?,
        )
    } else {
        (Vec::new(), Vec::new(), Vec::new())
    };
    progress.inc(1);
    let (centroid, wet) = if cfg.zigzag_and_wet {
        progress.set_message("centroid regulation");
        let plan = ZigzagPlan::new(cfg.plan.clone()).map_err(|e| ExperimentError::Plan(e.to_string()))?;
        let centroid = centroid_regulation(sim, &ident, &plan)?;
        progress.inc(1);
        progress.set_message("wet sponge");
        let wet = wet_sponge(sim, &ident, &cfg.identify, &cfg.observables, &cfg.wet)?;
        progress.inc(1);
        (Some(centroid), Some(wet))
    } else {
        (None, None)
    };
    progress.finish("done");
    let mut metrics =
        Metrics::new(&ident, observables, cfg.observables.horizon, tuning, tracking, centroid.as_ref(), wet);
    metrics.set_robustness(robust, splashes);
    metrics.set_soaked(soaked);
    Ok(SuiteResult { metrics, traces, centroid })
}

/// The identification settings for the cell `sim`: the configured ones with the runs' noise seed drawn from
/// `sim.seed`, so each experiment seed identifies on its own noise (and never on the test's: the runs use
/// seeds `seed + 1, seed + 2, ...` of this mix, the test `sim.seed` itself).
pub fn identification_for(sim: &SimConfig, cfg: &IdentifyConfig) -> IdentifyConfig {
    let mut c = cfg.clone();
    // SplitMix64's increment: consecutive experiment seeds land far apart.
    c.seed = cfg.seed ^ sim.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    c
}

/// Files the suite wrote.
#[derive(Debug, Clone)]
pub struct SuiteFiles {
    pub metrics: PathBuf,
    pub tables: PathBuf,
    pub plots: Vec<PathBuf>,
}

/// Runs the suite and writes `metrics.json`, `tables.md`, the SVG plots and (unless disabled) the sensor
/// characterisation files into `dir` (created).
pub fn write_suite(
    sim: &SimConfig,
    cfg: &SuiteConfig,
    dir: &Path,
) -> Result<(SuiteResult, SuiteFiles), ExperimentError> {
    std::fs::create_dir_all(dir)
        .map_err(|source| ExperimentError::Io { path: dir.display().to_string(), source })?;
    let mut result = run_suite(sim, cfg)?;
    let mut plots = Vec::new();
    if cfg.characterize {
        let (files, summary) =
            crate::sim::characterize::write_characterization(sim, &Default::default(), dir)?;
        result.metrics.characterization = Some(report::Characterization::new(summary, &files));
        plots.push(files.svg);
    }
    plots.extend(plots::tracking_plots(&result.traces, dir)?);
    plots.extend(plots::observables_plot(&result.metrics.observables, dir)?);
    if let Some(c) = &result.centroid {
        plots.extend(plots::centroid_plot(c, dir)?);
    }
    let metrics = dir.join("metrics.json");
    let json = serde_json::to_string_pretty(&result.metrics)?;
    std::fs::write(&metrics, json)
        .map_err(|source| ExperimentError::Io { path: metrics.display().to_string(), source })?;
    let csv = dir.join("tracking_traces.csv");
    std::fs::write(&csv, tracking::traces_csv(&result.traces))
        .map_err(|source| ExperimentError::Io { path: csv.display().to_string(), source })?;
    let tables = dir.join("tables.md");
    std::fs::write(&tables, report::tables_md(&result.metrics))
        .map_err(|source| ExperimentError::Io { path: tables.display().to_string(), source })?;
    Ok((result, SuiteFiles { metrics, tables, plots }))
}
