//! Identification of a cell's Koopman models and the controllers built from them (`swab-agent identify`).
//!
//! Procedure (on the simulated cell by default; the same code drives a real cell through the HAL, [`Bench`]):
//! 1. FSR calibration from a characterisation of the *embedded* sensor (known forces, measured counts), so
//!    the sponge's under- and over-registration is calibrated out.
//! 2. For each operating point (force level x sponge wetness): approach, press to the force with a slow
//!    integral roll loop, then excite the roll with a seeded PRBS on top of that loop (closed-loop
//!    identification keeps the point) and log (F, theta). These single-point runs train the regional models.
//!    Then, per wetness, closed-loop *sweeps* ([`excite_sweep`]): the force set-point sweeps the operating
//!    range (1..13.5 N) as a triangle plus a multi-sine, an integral roll loop follows it, and the PRBS rides
//!    on top — excitation over the whole range, as the paper's demonstrations are. The sweeps are the
//!    observables study's data. Regional models fitted on windows of the sweeps were tried and rejected:
//!    the windows' data lie near the quasi-static curve F(theta), the 35-dimensional lifting's spurious
//!    modes came out unstable (spectral radius up to 1.05), two regions' integral gains changed sign and
//!    SA-KLQR drove alignment into the roll limit.
//! 3. One lifting for all regions (SA-KLQR blends gains over the same z): identity, degree-2 polynomial and
//!    k-means++ RBFs on the delay state x (`cell::force`), with a standardising scaler.
//! 4. Per region: EDMD with control (Korda & Mezic 2018) on the first 75 % of its run, validation on the
//!    rest, tracking LQR with integral action at the region's operating point.
//! 5. The baselines for the experiments: PID by Ziegler–Nichols from a relay experiment on the same cell (or,
//!    where the relay gives no consistent cycle, from the phase crossover of the fitted nominal model), `pid-ff`
//!    (that PID around a feedforward of the operating points), and the sliding-mode controller with a nominal
//!    second-order model fitted to the same data.
//!
//! # Layout
//! - this file: settings, errors, [`identify`] (the whole procedure) and what it produced;
//! - [`excitation`]: the FSR calibration and the excitation runs on a pressed cell (steps 1-2);
//! - [`design`]: the shared lifting, per-region EDMD and the tracking LQR (steps 3-4);
//! - [`baselines`]: the PID, `pid-ff` and SMC baselines' starting points (step 5);
//! - `bench`: where the runs happen ([`Bench`]: [`SimBench`], or [`DriverBench`], a real cell through the
//!   drivers and the safety envelope of `run`, with an abort that retracts);
//! - `command`: [`Commission`], `swab-agent identify` from the agent's settings;
//! - `summary`: the plan shown before the arm moves and the judgement after ([`plan`], [`summary`]).
//!
//! The SA-KLQR law built from a model set is the cell loop's ([`crate::cell::force::saklqr_law`]).

mod baselines;
mod bench;
mod command;
mod design;
mod excitation;
mod summary;

pub use crate::cell::force::saklqr_law;
pub use baselines::{
    baseline_laws, model_ultimate_gain, pid_ff_law, tune_pid, tune_pid_ff, tune_pid_on, tune_smc,
    PidFfConfig, UltimateSource, PID_FF_LEAD0_S,
};
pub use bench::{Bench, DriverBench, Guard, RunPoint, SimBench};
pub use command::Commission;
pub use design::{cell_lifting, cell_rbf, design_models, design_models_for};
pub use excitation::{
    embedded_calibration, excite, excite_on, excite_sweep, excite_sweep_on, ContactFixture, ExcitationRun,
};
pub use summary::{plan, summary, Plan};

use crate::cell::force::{ForceLaw, ForceState, NX};
use crate::cell::safety::Fault;
use crate::drivers::calibration::ForceCalibration;
use crate::hal::ToolGeometry;
use crate::hal::{nanos_to_secs, secs_to_nanos, Arm, Clock, ForceCell, Nanos, Pose};
use crate::sim::characterize::{characterize, CharacterizeOptions};
use crate::sim::{SimCell, SimConfig};
use faer::Mat;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use swab_common::control::{
    design_tracking_lqr, relay_ultimate_gain, ziegler_nichols, DareOptions, Pid, PidConfig, Smc, SmcConfig,
    TrackingWeights, ZnRule,
};
use swab_common::koopman::centres::{Placement, WidthRule};
use swab_common::koopman::edmd::{EdmdAccumulator, EdmdConfig, FitOptions, OutputKind};
use swab_common::koopman::metrics::evaluate;
use swab_common::koopman::observables::{LiftingSpec, ObservableSpec, Scaler};
use swab_common::linalg::DMat;
use swab_common::models::{CellModelSet, RegionModel, SaKlqrSettings};

/// Errors of identification.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyError {
    #[error("simulated cell: {0}")]
    Sim(#[from] crate::sim::SimError),
    #[error("koopman: {0}")]
    Koopman(#[from] swab_common::koopman::KoopmanError),
    #[error("control: {0}")]
    Control(#[from] swab_common::control::ControlError),
    #[error("model set: {0}")]
    ModelSet(#[from] swab_common::models::ModelSetError),
    #[error("calibration: {0}")]
    Calibration(String),
    #[error("identification settings: {0}")]
    Config(String),
    #[error("operating point {force_n} N, wetness {wetness}: {fault}")]
    Run { force_n: f64, wetness: f64, fault: Fault },
    #[error("the cell's hardware: {0}")]
    Hardware(String),
}

/// Identification settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct IdentifyConfig {
    pub tool_type: String,
    /// Force levels of the operating points, N.
    pub forces_n: Vec<f64>,
    /// Sponge wetness of the operating points (the sim's initial wetness), 0..1.
    pub wetness: Vec<f64>,
    /// Excitation time per run, s.
    pub excitation_s: f64,
    /// Time the integral roll loop presses before each run, s (the force settles at the operating point).
    pub press_s: f64,
    /// Longest relay experiment, control cycles (the PID's ultimate point; the fitted model past it).
    pub relay_max_cycles: usize,
    /// Closed-loop sweep runs per wetness (module doc, step 2): the force set-point sweeps `sweep_range_n`
    /// as a triangle of period `sweep_period_s` (80 % of the span: uniform coverage of the force levels)
    /// plus a multi-sine of `sweep_hz` (the other 20 %), with the PRBS on the roll on top.
    pub sweep_runs: usize,
    pub sweep_range_n: [f64; 2],
    pub sweep_period_s: f64,
    pub sweep_hz: Vec<f64>,
    /// Integral gain of the sweep's roll loop, rad per N per cycle.
    pub sweep_loop_gain: f64,
    /// PRBS amplitude of the roll at the single operating points, rad, and its hold time in cycles.
    pub prbs_amplitude_rad: f64,
    /// PRBS amplitude on top of the sweeps, rad.
    pub sweep_prbs_amplitude_rad: f64,
    pub prbs_hold_cycles: u32,
    /// RBF observables in the lifting.
    pub rbf_centres: usize,
    /// LQR weights: force error, force-error integral, roll increment, and a small weight on all of z.
    pub q_force: f64,
    pub q_integral: f64,
    pub r_roll_increment: f64,
    pub q_lifted: f64,
    /// Largest roll increment per cycle, rad.
    pub max_roll_increment_rad: f64,
    /// Constrained reference preview horizon, control periods (0: the paper's static law);
    /// `swab_common::control::preview`.
    pub preview_horizon: usize,
    pub seed: u64,
    /// Where the sponge presses on a real cell: x, y of the pad's centre in the base frame, metres (the
    /// simulated cell's pad centre when unset).
    pub press_xy_m: Option<[f64; 2]>,
}

impl Default for IdentifyConfig {
    fn default() -> Self {
        Self {
            tool_type: "sponge-stick-3m".into(),
            forces_n: vec![2.5, 4.5, 6.5, 8.5, 10.5, 12.5],
            wetness: vec![0.25, 0.7],
            excitation_s: 8.0,
            // 4000 cycles at the paper's 500 Hz: every force level settles within it.
            press_s: 8.0,
            relay_max_cycles: 20_000,
            sweep_runs: 3,
            // 1..13.5 N: first contact (~0.8 N), the tracking references' span (2..12 N) and the zigzag's 10 N,
            // with margin; 13.5 N bends the handle ~3.4 cm, below the 4 cm where it can distort.
            sweep_range_n: [1.0, 13.5],
            sweep_period_s: 4.0,
            // Up to 1.9 Hz, just past the sweep loop's bandwidth (the roll then moves at the references' rates).
            sweep_hz: vec![0.37, 0.9, 1.9],
            // Crossover ~1.3 Hz at the cell's ~40 N/rad (phase margin ~75 deg with the 12 Hz arm and latency).
            sweep_loop_gain: 6e-4,
            // +-6 mrad at the single points: larger amplitudes (15 mrad was tried) raise the held-out R^2 but
            // make the polynomial and RBF terms extrapolate badly at first contact (roll 0, far below every
            // region's operating roll), where SA-KLQR then starts with a saturated wrong-way command.
            prbs_amplitude_rad: 0.006,
            sweep_prbs_amplitude_rad: 0.008,
            prbs_hold_cycles: 6,
            rbf_centres: 8,
            q_force: 1.0,
            // The starting values of SA-KLQR's three tuned knobs (Q_I, R, the increment bound); the experiments
            // tune all three with the baselines' budget (`experiments::tracking::tune_all`). R = 2000 keeps the
            // roll increment off its bound on the FSR noise at rest (at R = 20 it dithers at 250 Hz).
            q_integral: 0.5,
            r_roll_increment: 2000.0,
            q_lifted: 1e-6,
            max_roll_increment_rad: 0.003,
            preview_horizon: 0,
            seed: 7,
            press_xy_m: None,
        }
    }
}

/// Everything identification produced.
pub struct Identified {
    pub models: CellModelSet,
    /// The single-point PRBS runs: the regional models and the SMC's nominal model are fitted on these.
    pub runs: Vec<ExcitationRun>,
    /// The closed-loop sweeps over the operating range ([`excite_sweep`]): the observables study's data.
    pub sweeps: Vec<ExcitationRun>,
    pub calibration: ForceCalibration,
    pub pid: PidConfig,
    /// Where the PID's ultimate point came from (the relay, or the fitted model where the relay failed).
    pub pid_source: UltimateSource,
    pub pid_ff: PidFfConfig,
    pub smc: SmcConfig,
}

/// Full identification on the simulated cell: the embedded FSR characterised on the sim, then [`identify_on`].
pub fn identify(sim: &SimConfig, cfg: &IdentifyConfig) -> Result<Identified, IdentifyError> {
    // Refused before the runs, not after them (the model set's own check would say the same at the end).
    check_config(cfg)?;
    let calibration = embedded_calibration(sim)?;
    identify_on(&mut SimBench { sim: sim.clone() }, cfg, calibration)
}

/// The settings' problems that would waste the runs, found before any of them.
pub fn check_config(cfg: &IdentifyConfig) -> Result<(), IdentifyError> {
    if let Some(problem) = swab_common::models::preview_horizon_problem(cfg.preview_horizon) {
        return Err(IdentifyError::Config(problem));
    }
    if cfg.forces_n.is_empty() || cfg.wetness.is_empty() {
        return Err(IdentifyError::Config("forces_n and wetness need at least one value each".into()));
    }
    for (name, v, lo, hi) in [
        ("excitation_s", cfg.excitation_s, 0.5, 600.0),
        ("press_s", cfg.press_s, 0.5, 60.0),
        ("prbs_amplitude_rad", cfg.prbs_amplitude_rad, 0.0, 0.05),
    ] {
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            return Err(IdentifyError::Config(format!("{name} = {v} is outside {lo}..={hi}")));
        }
    }
    if let Some(f) = cfg.forces_n.iter().find(|f| !(f.is_finite() && (0.5..=20.0).contains(*f))) {
        return Err(IdentifyError::Config(format!("forces_n: {f} N is outside 0.5..=20 N")));
    }
    Ok(())
}

/// Identification on `bench` (steps 2-5 of the module doc) with the FSR `calibration` (table and curve):
/// the single-point PRBS runs, the sweeps, EDMD and LQR per region, validation, the baselines.
pub fn identify_on<B: Bench>(
    bench: &mut B,
    cfg: &IdentifyConfig,
    (calibration, table): (ForceCalibration, Vec<(f64, f64)>),
) -> Result<Identified, IdentifyError> {
    check_config(cfg)?;
    let total = (cfg.wetness.len() * (cfg.forces_n.len() + cfg.sweep_runs)) as u64 + 2;
    let progress = swab_host::Progress::new(total, "identify");
    let mut runs = Vec::new();
    let mut seed = cfg.seed;
    for &w in &cfg.wetness {
        for &f in &cfg.forces_n {
            seed = seed.wrapping_add(1);
            progress.set_message(format!("PRBS at {f} N, wetness {w}"));
            runs.push(excite_on(bench, &calibration, f, w, cfg, seed)?);
            progress.inc(1);
        }
    }
    let mut sweeps = Vec::new();
    for &w in &cfg.wetness {
        for _ in 0..cfg.sweep_runs {
            seed = seed.wrapping_add(1);
            progress.set_message(format!("sweep, wetness {w}"));
            sweeps.push(excite_sweep_on(bench, &calibration, w, cfg, seed)?);
            progress.inc(1);
        }
    }
    progress.set_message("EDMD and LQR per region");
    let provenance = format!("swab-agent identify on {}, seed {}", bench.describe(), cfg.seed);
    let models = design_models_for(bench.control_period_s(), &provenance, cfg, &runs, table)?;
    progress.inc(1);
    progress.set_message("baselines (relay, SMC model)");
    let (pid, pid_source) = tune_pid_on(bench, &calibration, &runs, cfg)?;
    let pid_ff = tune_pid_ff(&pid, &runs, cfg.max_roll_increment_rad)?;
    let smc = tune_smc(bench.control_period_s(), &runs);
    progress.inc(1);
    progress.finish(format!("{} regions", models.regions.len()));
    Ok(Identified { models, runs, sweeps, calibration, pid, pid_source, pid_ff, smc })
}

#[cfg(test)]
mod tests {
    use super::*;

    // An oversized preview horizon is refused by name before any run is spent on it: the up-front check's
    // Config error, not the model set's check after identification (which would be IdentifyError::ModelSet).
    #[test]
    fn an_oversized_preview_horizon_is_refused_up_front() {
        let cfg = IdentifyConfig {
            preview_horizon: swab_common::control::MAX_PREVIEW_HORIZON + 1,
            ..IdentifyConfig::default()
        };
        let err = identify(&SimConfig::default(), &cfg).err().expect("refused");
        assert!(matches!(&err, IdentifyError::Config(m) if m.contains("preview_horizon")), "{err}");
    }
}
