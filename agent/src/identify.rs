//! Identification of a cell's Koopman models and the controllers built from them (`swab-agent identify`).
//!
//! Procedure (on the simulated cell by default; the same code drives a real cell through the HAL):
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
//! 5. The baselines for the experiments: PID from a Ziegler–Nichols relay experiment on the same cell, and
//!    the sliding-mode controller with a nominal second-order model fitted to the same data.

use crate::cell::force::{ForceLaw, ForceState, NX};
use crate::cell::safety::Fault;
use crate::drivers::calibration::ForceCalibration;
use crate::hal::ToolGeometry;
use crate::hal::{nanos_to_secs, secs_to_nanos, Arm, Clock, ForceCell, Pose};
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
}

impl Default for IdentifyConfig {
    fn default() -> Self {
        Self {
            tool_type: "sponge-stick-3m".into(),
            forces_n: vec![2.5, 4.5, 6.5, 8.5, 10.5, 12.5],
            wetness: vec![0.25, 0.7],
            excitation_s: 8.0,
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
            // The integral weight is SA-KLQR's tuning knob (`experiments::tracking::tune_saklqr` scales it by
            // s^2 on the same grid as the baselines' gains): it sets how hard the loop leans on its integrator to
            // absorb model error, which is what limits tracking on this cell (the input weight R is not: the
            // tracking RMSE is flat over R = 1e2 .. 1e4). 0.5 puts the grid's span, 8 .. 2e-3, across the useful
            // range; the old default, 2e-3 (now the grid's bottom), left the low-frequency error to the
            // regional models' feedforward and tracked a 0.5 Hz sine at 0.070 N RMSE against 0.032 N at 2.
            q_integral: 0.5,
            // R = 2000 (was 20): at 20 the loop is "cheap control" against a 3 mrad increment and chatters on the
            // FSR noise — at 0.5 Hz the roll increment sat on its +-3 mrad limit in 55 % of cycles, flipping sign
            // every other cycle (a 250 Hz dither of the wrist). At 2000 that is 15 %, and the 0.5 Hz RMSE is lower
            // on every seed tried (1, 2, 3, 7: 0.030-0.034 N against 0.033-0.038 N).
            r_roll_increment: 2000.0,
            q_lifted: 1e-6,
            max_roll_increment_rad: 0.003,
            preview_horizon: 0,
            seed: 7,
        }
    }
}

/// A cell pressed into contact, driven one cycle at a time by an absolute roll (for identification and
/// the relay experiment). The TCP height is where contact was found; the face stays over `xy`.
pub struct ContactFixture {
    pub cell: SimCell,
    geometry: ToolGeometry,
    calib: ForceCalibration,
    xy: [f64; 2],
    tcp_z: f64,
    period: u64,
    pub theta: f64,
}

impl ContactFixture {
    /// Approaches at the pad centre, finds contact, and presses to `force_n` with a slow integral roll loop.
    pub fn press(cfg: &SimConfig, calib: &ForceCalibration, force_n: f64) -> Result<Self, Fault> {
        let cell = SimCell::new(cfg.clone()).map_err(|_| Fault::Controller)?;
        let geometry = *cell.geometry();
        let xy = [cfg.site.pad_origin_m[0] + 0.05, cfg.site.pad_origin_m[1] + 0.05];
        let period = secs_to_nanos(cfg.control_period_s);
        let mut fx = Self { cell, geometry, calib: calib.clone(), xy, tcp_z: 0.0, period, theta: 0.0 };
        // Descend at 1 cm/s from 1 cm above the surface until the FSR reads contact.
        let mut interference = -0.01;
        let mut pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
        fx.move_to(&pose, 0.05)?;
        loop {
            interference += 0.01 * nanos_to_secs(period);
            if interference > 0.03 {
                return Err(Fault::NoContact);
            }
            pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
            if fx.servo_cycle(&pose)? > 0.8 {
                break;
            }
        }
        fx.tcp_z = pose.position.z;
        // Press with an integral law on the roll (slow, well damped at every force level).
        let mut f = fx.read_force()?;
        for _ in 0..4000 {
            fx.theta = (fx.theta + 6e-5 * (force_n - f)).clamp(-0.3, 0.5);
            f = fx.step(fx.theta)?;
        }
        Ok(fx)
    }

    fn read_force(&mut self) -> Result<f64, Fault> {
        let s = self.cell.read_force().map_err(|_| Fault::Controller)?;
        Ok(self.calib.newtons(s.adc))
    }

    fn servo_cycle(&mut self, pose: &Pose) -> Result<f64, Fault> {
        self.cell.servo(pose).map_err(|_| Fault::Controller)?;
        let t = self.cell.now() + self.period;
        self.cell.sleep_until(t);
        self.read_force()
    }

    fn move_to(&mut self, goal: &Pose, speed: f64) -> Result<(), Fault> {
        let mut p = self.cell.read_state().map_err(|_| Fault::Controller)?.tcp;
        let step = speed * nanos_to_secs(self.period);
        loop {
            let d = goal.position - p.position;
            if d.norm() <= step {
                self.servo_cycle(goal)?;
                return Ok(());
            }
            p = Pose::new(p.position + d * (step / d.norm()), goal.orientation);
            self.servo_cycle(&p)?;
        }
    }

    /// Commands roll `theta` (face kept over the site point, TCP height fixed) for one cycle; returns the
    /// calibrated force measured after it.
    pub fn step(&mut self, theta: f64) -> Result<f64, Fault> {
        let p = self.geometry.tcp_pose_for_sponge(self.xy, 0.0, theta);
        let pose = Pose::new(Vector3::new(p.position.x, p.position.y, self.tcp_z), p.orientation);
        self.theta = theta;
        self.servo_cycle(&pose)
    }
}

/// The embedded sensor's calibration table from the characterisation test (force in, counts out),
/// thinned to a monotone table for [`ForceCalibration`].
pub fn embedded_calibration(cfg: &SimConfig) -> Result<(ForceCalibration, Vec<(f64, f64)>), IdentifyError> {
    let rows = characterize(cfg, &CharacterizeOptions::default())?;
    // Bin by force (0.5 N bins), average counts: noise-free enough to be strictly increasing above contact.
    // An unloaded sensor reads 0 counts (no conductance): the table starts there so "no contact" is in range.
    let mut table: Vec<(f64, f64)> = vec![(0.0, 0.0)];
    let mut bin = 0.0;
    while bin < 25.0 {
        let sel: Vec<_> = rows.iter().filter(|r| r.force_n >= bin && r.force_n < bin + 0.5).collect();
        if !sel.is_empty() {
            let adc = sel.iter().map(|r| r.embedded_adc as f64).sum::<f64>() / sel.len() as f64;
            let f = sel.iter().map(|r| r.force_n).sum::<f64>() / sel.len() as f64;
            if table.last().is_none_or(|&(a, _)| adc > a + 0.5) {
                table.push((adc, f));
            }
        }
        bin += 0.5;
    }
    let cal = ForceCalibration::new(&table).map_err(|e| IdentifyError::Calibration(e.to_string()))?;
    Ok((cal, table))
}

/// One operating point's logged run.
#[derive(Debug, Clone)]
pub struct ExcitationRun {
    pub force_n: f64,
    pub wetness: f64,
    /// Measured force and the roll commanded after it, per cycle.
    pub f: Vec<f64>,
    pub theta: Vec<f64>,
}

impl ExcitationRun {
    /// States x_k and inputs u_k = theta_k - theta_{k-1}, as the force law sees them (`cell::force`).
    pub fn states_inputs(&self) -> (Vec<f64>, Vec<f64>) {
        let n = self.f.len();
        let mut st = ForceState::at_rest(self.f[0], self.theta[0]);
        let mut xs = Vec::with_capacity(n * NX);
        let mut us = Vec::with_capacity(n);
        for k in 1..n {
            st.push(self.f[k], self.theta[k - 1]);
            xs.extend_from_slice(st.x());
            us.push(self.theta[k] - self.theta[k - 1]);
        }
        us.pop(); // inputs between consecutive states only
        (xs, us)
    }
}

/// Runs the PRBS excitation at one operating point.
pub fn excite(
    sim: &SimConfig,
    calib: &ForceCalibration,
    force_n: f64,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    let mut sc = sim.clone();
    sc.tool.initial_wetness = wetness;
    sc.seed = seed;
    let run_err = |fault| IdentifyError::Run { force_n, wetness, fault };
    let mut fx = ContactFixture::press(&sc, calib, force_n).map_err(run_err)?;
    let cycles = (cfg.excitation_s / sc.control_period_s) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    let (mut f, mut theta) = (Vec::with_capacity(cycles), Vec::with_capacity(cycles));
    let mut base = fx.theta;
    let mut level = 0.0;
    let mut fk = fx.step(base).map_err(run_err)?;
    for k in 0..cycles {
        if k % cfg.prbs_hold_cycles.max(1) as usize == 0 {
            level = if rng.random_bool(0.5) { cfg.prbs_amplitude_rad } else { -cfg.prbs_amplitude_rad };
        }
        base += 1e-5 * (force_n - fk);
        let th = base + level;
        f.push(fk);
        theta.push(th);
        fk = fx.step(th).map_err(run_err)?;
    }
    Ok(ExcitationRun { force_n, wetness, f, theta })
}

/// Runs one closed-loop sweep (module doc, step 2) at sponge wetness `wetness`: pressed at the middle of the
/// span, the roll follows an integral force loop whose set-point is a multi-sine over
/// `cfg.sweep_range_n` (seeded phases), with the PRBS added to the roll — the excitation spans the operating
/// range in force, roll and rate, as the paper's demonstrations do, instead of perturbing single points.
pub fn excite_sweep(
    sim: &SimConfig,
    calib: &ForceCalibration,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    let [lo, hi] = cfg.sweep_range_n;
    if !(cfg.sweep_period_s.is_finite() && cfg.sweep_period_s > 0.0 && hi > lo) {
        return Err(IdentifyError::Config(format!(
            "sweep_period_s {} must be positive and sweep_range_n {:?} increasing",
            cfg.sweep_period_s, cfg.sweep_range_n
        )));
    }
    let mid = 0.5 * (lo + hi);
    let half = 0.5 * (hi - lo);
    let mut sc = sim.clone();
    sc.tool.initial_wetness = wetness;
    sc.seed = seed;
    let run_err = |fault| IdentifyError::Run { force_n: mid, wetness, fault };
    let mut fx = ContactFixture::press(&sc, calib, mid).map_err(run_err)?;
    let dt = sc.control_period_s;
    let cycles = (cfg.excitation_s / dt) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    // Multi-sine amplitudes falling with frequency, normalised to 20 % of the half-span; the triangle takes
    // the other 80 %, so the set-point stays inside the span.
    let weights: Vec<f64> = (0..cfg.sweep_hz.len()).map(|i| 1.0 / (1.0 + i as f64)).collect();
    let wsum: f64 = weights.iter().sum::<f64>().max(1e-12);
    let phases: Vec<f64> =
        cfg.sweep_hz.iter().map(|_| rng.random_range(0.0..std::f64::consts::TAU)).collect();
    let tri_phase: f64 = rng.random_range(0.0..1.0);
    let wave = |t: f64| -> f64 {
        let ph = (t / cfg.sweep_period_s + tri_phase).rem_euclid(1.0);
        let tri = if ph < 0.5 { -1.0 + 4.0 * ph } else { 3.0 - 4.0 * ph };
        let sines = cfg
            .sweep_hz
            .iter()
            .zip(&weights)
            .zip(&phases)
            .map(|((hz, w), ph)| w * (std::f64::consts::TAU * hz * t + ph).sin())
            .sum::<f64>()
            / wsum;
        0.8 * tri + 0.2 * sines
    };
    let offset = wave(0.0);
    let (mut f, mut theta) = (Vec::with_capacity(cycles), Vec::with_capacity(cycles));
    let mut base = fx.theta;
    let mut level = 0.0;
    let mut fk = fx.step(base).map_err(run_err)?;
    for k in 0..cycles {
        let t = k as f64 * dt;
        // Fade in over 1 s from the pressed force (no set-point jump at the start).
        let fade = (t / 1.0).min(1.0);
        let sp = mid + half * (wave(t) - offset * (1.0 - fade));
        if k % cfg.prbs_hold_cycles.max(1) as usize == 0 {
            let a = cfg.sweep_prbs_amplitude_rad;
            level = if rng.random_bool(0.5) { a } else { -a };
        }
        base += cfg.sweep_loop_gain * (sp - fk);
        let th = base + level;
        f.push(fk);
        theta.push(th);
        fk = fx.step(th).map_err(run_err)?;
    }
    Ok(ExcitationRun { force_n: mid, wetness, f, theta })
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
    pub smc: SmcConfig,
}

/// The cell lifting's RBF block: `k` k-means++ centres on standardised delay states, widths from the
/// median centre distance (seeded, reproducible).
pub fn cell_rbf(
    scaled: &[f64],
    k: usize,
    seed: u64,
) -> Result<ObservableSpec, swab_common::koopman::KoopmanError> {
    ObservableSpec::rbf_from_data(
        scaled,
        NX,
        k,
        Placement::KMeansPlusPlus { iters: 30 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        seed,
    )
}

/// The lifting shared by all regions, from all runs' states.
pub fn cell_lifting(all_x: &[f64], cfg: &IdentifyConfig) -> Result<LiftingSpec, IdentifyError> {
    let scaler = Scaler::fit(all_x, NX)?;
    let rbf = cell_rbf(&scaler.apply(all_x), cfg.rbf_centres, cfg.seed)?;
    Ok(LiftingSpec::combined_control(NX, Some(scaler), rbf))
}

/// Full identification on the simulated cell.
pub fn identify(sim: &SimConfig, cfg: &IdentifyConfig) -> Result<Identified, IdentifyError> {
    // Refused before the runs, not after them (the model set's own check would say the same at the end).
    if let Some(problem) = swab_common::models::preview_horizon_problem(cfg.preview_horizon) {
        return Err(IdentifyError::Config(problem));
    }
    let (calibration, table) = embedded_calibration(sim)?;
    let total = (cfg.wetness.len() * (cfg.forces_n.len() + cfg.sweep_runs)) as u64 + 2;
    let progress = swab_host::Progress::new(total, "identify");
    let mut runs = Vec::new();
    let mut seed = cfg.seed;
    for &w in &cfg.wetness {
        for &f in &cfg.forces_n {
            seed = seed.wrapping_add(1);
            progress.set_message(format!("PRBS at {f} N, wetness {w}"));
            runs.push(excite(sim, &calibration, f, w, cfg, seed)?);
            progress.inc(1);
        }
    }
    let mut sweeps = Vec::new();
    for &w in &cfg.wetness {
        for _ in 0..cfg.sweep_runs {
            seed = seed.wrapping_add(1);
            progress.set_message(format!("sweep, wetness {w}"));
            sweeps.push(excite_sweep(sim, &calibration, w, cfg, seed)?);
            progress.inc(1);
        }
    }
    progress.set_message("EDMD and LQR per region");
    let models = design_models(sim, cfg, &runs, table)?;
    progress.inc(1);
    progress.set_message("baselines (relay, SMC model)");
    let pid = tune_pid(sim, &calibration)?;
    let smc = tune_smc(sim.control_period_s, &runs);
    progress.inc(1);
    progress.finish(format!("{} regions", models.regions.len()));
    Ok(Identified { models, runs, sweeps, calibration, pid, smc })
}

/// Steps 3-4 of the module doc on logged runs: the shared lifting, EDMD and the tracking LQR per region
/// (weights from `cfg`), packaged and validated. `table` is the FSR calibration shipped with the models.
pub fn design_models(
    sim: &SimConfig,
    cfg: &IdentifyConfig,
    runs: &[ExcitationRun],
    table: Vec<(f64, f64)>,
) -> Result<CellModelSet, IdentifyError> {
    let data: Vec<(Vec<f64>, Vec<f64>)> = runs.iter().map(|r| r.states_inputs()).collect();
    let all_x: Vec<f64> = data.iter().flat_map(|(x, _)| x.iter().copied()).collect();
    let spec = cell_lifting(&all_x, cfg)?;
    let lifting = swab_common::koopman::Lifting::new(spec.clone())?;
    let n = lifting.dim();
    let mut regions = Vec::new();
    for (run, (x, u)) in runs.iter().zip(&data) {
        let t = u.len() + 1;
        let split = t * 3 / 4;
        let mut acc = EdmdAccumulator::new(EdmdConfig {
            lifting: spec.clone(),
            input_dim: 1,
            affine: true,
            input_scale: None,
            output: OutputKind::State,
        })?;
        acc.push_trajectory(&x[..split * NX], &u[..split - 1], None)?;
        let model = acc.fit(&FitOptions { tikhonov: 1e-8, ..FitOptions::default() })?;
        let ev = evaluate(&model, &x[split * NX..], &u[split..], None, 10)?;
        // C: the force is the first identity observable.
        let c = Mat::from_fn(1, n, |_, j| if j == 0 { 1.0 } else { 0.0 });
        let mean_x: Vec<f64> =
            (0..NX).map(|j| x.chunks_exact(NX).map(|r| r[j]).sum::<f64>() / (t as f64)).collect();
        let mut z0 = vec![0.0; n];
        lifting.lift_into(&mean_x, &mut z0);
        let q = Mat::from_fn(n, n, |i, j| {
            cfg.q_force * c[(0, i)] * c[(0, j)] + if i == j { cfg.q_lifted } else { 0.0 }
        });
        let weights = TrackingWeights {
            q,
            q_integral: Mat::from_fn(1, 1, |_, _| cfg.q_integral),
            r: Mat::from_fn(1, 1, |_, _| cfg.r_roll_increment),
        };
        let gains = design_tracking_lqr(
            model.a(),
            model.b(),
            c.as_ref(),
            &z0,
            &[0.0],
            &weights,
            &DareOptions::default(),
        )?;
        let theta_mean = run.theta.iter().sum::<f64>() / run.theta.len() as f64;
        regions.push(RegionModel {
            centre: vec![run.force_n, theta_mean],
            a: DMat::from_faer(model.a()),
            b: DMat::from_faer(model.b()),
            c: DMat::from_faer(c.as_ref()),
            z0,
            u0: vec![0.0],
            q: DMat::from_faer(weights.q.as_ref()),
            q_integral: DMat::from_faer(weights.q_integral.as_ref()),
            r: DMat::from_faer(weights.r.as_ref()),
            k: DMat::from_faer(gains.k.as_ref()),
            k_r: DMat::from_faer(gains.k_r.as_ref()),
            k_i: DMat::from_faer(gains.k_i.as_ref()),
            validation_rmse_n: ev.one_step.rmse[0],
            validation_r2: ev.one_step.r2[0],
        });
    }
    let du = cfg.max_roll_increment_rad;
    let models = CellModelSet {
        tool_type: cfg.tool_type.clone(),
        version: 1,
        lifting: spec,
        regions,
        settings: SaKlqrSettings {
            scheduling_scale: vec![3.0, 0.05],
            u_min: vec![-du],
            u_max: vec![du],
            du_max: vec![f64::INFINITY],
            beta_min: 0.02,
            beta_max: 0.3,
            switch_ramp_steps: 50,
            preview_horizon: cfg.preview_horizon,
        },
        control_period_s: sim.control_period_s,
        fsr_calibration: table,
        provenance: format!("swab-agent identify on the simulated cell, seed {}", cfg.seed),
    };
    models.validate()?;
    Ok(models)
}

pub use crate::cell::force::saklqr_law;

/// PID by Ziegler–Nichols from a relay experiment at 10 N on the cell (Astrom & Hagglund 1984), output in
/// roll (rad) about the pressed roll.
pub fn tune_pid(sim: &SimConfig, calib: &ForceCalibration) -> Result<PidConfig, IdentifyError> {
    let mut fx = ContactFixture::press(sim, calib, 10.0).map_err(|fault| IdentifyError::Run {
        force_n: 10.0,
        wetness: sim.tool.initial_wetness,
        fault,
    })?;
    let theta0 = fx.theta;
    let dt = sim.control_period_s;
    // The relay oscillates about the force the fixture actually holds (averaged over 50 cycles).
    let mut held = 0.0;
    for _ in 0..50 {
        held += fx.step(theta0).unwrap_or(f64::NAN) / 50.0;
    }
    let ug = relay_ultimate_gain(|u| fx.step(theta0 + u).unwrap_or(f64::NAN), held, 0.0, 0.03, dt, 20_000)?;
    let gains = ziegler_nichols(ug, ZnRule::Pid);
    Ok(PidConfig {
        gains,
        dt,
        derivative_filter_tau: (gains.kd / gains.kp.max(1e-12)) / 10.0,
        u_min: -0.3,
        u_max: 0.5,
        tracking_time: (gains.kp / gains.ki.max(1e-12)).max(dt) / 2.0,
    })
}

/// SMC with a nominal model y'' = -a0 y - a1 y' + b0 u(t - d) fitted to the excitation runs' (force, roll)
/// data around each run's mean (the paper's f0(x, x') and b0), and gains designed from that model.
///
/// Fit: the state-variable-filter method (Young 1981; Garnier & Wang 2008, ch. 4): force and roll both pass
/// through the same second-order low-pass L(s) = w_f^2 / (s^2 + 2 w_f s + w_f^2), whose states give the
/// filtered y, y', y'' without differentiating noisy samples; since L commutes with the linear model the
/// regression y_f'' = -a0 y_f - a1 y_f' + b0 u_f(t - d) is unbiased by the filter. The input delay d (servo
/// latency) is chosen among 0..=4 cycles by the smallest residual. The previous version regressed raw second
/// differences, which amplify the FSR noise by 1/dt^2 and gave a model 3x too fast.
///
/// Design (written down so the baseline's starting point is as principled as PID's Ziegler–Nichols): with the
/// model inverted by the (r'' - f0) / b0 term, the error inside the boundary layer obeys
/// e'' + b0 (K2 + Ks l1) e' + b0 (K1 + Ks) e + b0 Ks l2 int(e) = 0; we place it at the model's natural
/// frequency w_c = sqrt(a0), critically damped (K1 = Ks = w_c^2 / (2 b0), K2 = w_c / b0, l1 = 2 / w_c), with a
/// slow integral corner (l2 = w_c / 20) and a boundary layer phi = 0.5 N (the alignment tolerance) whose
/// switching gain epsilon = Ks phi doubles the s-gain inside it. The experiments then fine-tune one scale on
/// K1, K2, Ks and epsilon, as they do for PID.
pub fn tune_smc(dt: f64, runs: &[ExcitationRun]) -> SmcConfig {
    let fallback = (5_000.0, 140.0, 2.0e5);
    let (a0, a1, b0) = fit_second_order(dt, runs).unwrap_or(fallback);
    let wc = a0.sqrt();
    let (k1, k_s, k2) = (wc * wc / (2.0 * b0), wc * wc / (2.0 * b0), wc / b0);
    let phi = 0.5;
    SmcConfig {
        a0,
        a1,
        b0,
        k1,
        k2,
        k_s,
        epsilon: k_s * phi,
        phi,
        lambda1: 2.0 / wc,
        lambda2: wc / 20.0,
        dt,
        derivative_filter_tau: 0.5 / wc,
        u_min: -0.3,
        u_max: 0.5,
    }
}

/// The state-variable-filter fit of [`tune_smc`]: (a0, a1, b0), or None when the data do not determine a
/// stable, positive-gain second-order model.
fn fit_second_order(dt: f64, runs: &[ExcitationRun]) -> Option<(f64, f64, f64)> {
    let wf = 2.0 * std::f64::consts::PI * 15.0;
    // Filter states (value, derivative) advanced by semi-implicit Euler; returns (x_f, x_f', x_f'') per sample.
    let svf = |x: &[f64]| -> Vec<[f64; 3]> {
        let (mut p, mut q) = (0.0, 0.0);
        x.iter()
            .map(|&v| {
                let qd = wf * wf * (v - p) - 2.0 * wf * q;
                let out = [p, q, qd];
                q += dt * qd;
                p += dt * q;
                out
            })
            .collect()
    };
    // Per run: the filtered (value, derivative, second derivative) of the force and of the roll.
    type Filtered = Vec<[f64; 3]>;
    let filtered: Vec<(Filtered, Filtered)> = runs
        .iter()
        .map(|r| {
            let fm = r.f.iter().sum::<f64>() / r.f.len() as f64;
            let tm = r.theta.iter().sum::<f64>() / r.theta.len() as f64;
            let y: Vec<f64> = r.f.iter().map(|v| v - fm).collect();
            let u: Vec<f64> = r.theta.iter().map(|v| v - tm).collect();
            (svf(&y), svf(&u))
        })
        .collect();
    // Skip the filter's start-up transient (5 time constants).
    let skip = (5.0 / wf / dt) as usize + 4;
    let mut best: Option<(f64, [f64; 3])> = None;
    for d in 0..=4usize {
        let mut g = [[0.0f64; 3]; 3];
        let mut h = [0.0f64; 3];
        let mut yy = 0.0;
        for (yf, uf) in &filtered {
            for k in skip.max(d)..yf.len() {
                let phi = [yf[k][0], yf[k][1], uf[k - d][0]];
                let target = yf[k][2];
                yy += target * target;
                for i in 0..3 {
                    h[i] += phi[i] * target;
                    for j in 0..3 {
                        g[i][j] += phi[i] * phi[j];
                    }
                }
            }
        }
        let Some(sol) = solve3(g, h) else { continue };
        // Residual sum of squares of the least-squares fit: y'y - h' sol.
        let rss = yy - (0..3).map(|i| h[i] * sol[i]).sum::<f64>();
        if best.is_none_or(|(b, _)| rss < b) {
            best = Some((rss, sol));
        }
    }
    let (_, sol) = best?;
    let (a0, a1, b0) = (-sol[0], -sol[1], sol[2]);
    (a0 > 0.0 && a1 > 0.0 && b0 > 0.0 && a0.is_finite() && a1.is_finite() && b0.is_finite())
        .then_some((a0, a1, b0))
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    use faer::linalg::solvers::Solve;
    let m = Mat::from_fn(3, 3, |i, j| a[i][j]);
    let rhs = Mat::from_fn(3, 1, |i, _| b[i]);
    let x = m.partial_piv_lu().solve(&rhs);
    let out = [x[(0, 0)], x[(1, 0)], x[(2, 0)]];
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// PID and SMC force laws from tuned configurations.
pub fn baseline_laws(pid: &PidConfig, smc: &SmcConfig) -> Result<(ForceLaw, ForceLaw), IdentifyError> {
    Ok((
        ForceLaw::Pid { pid: Pid::new(*pid)?, theta0: 0.0 },
        ForceLaw::Smc { smc: Smc::new(*smc)?, cfg: *smc, theta0: 0.0 },
    ))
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
