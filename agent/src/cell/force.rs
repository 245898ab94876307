//! Force laws the cell loop can run: SA-KLQR (the paper's Algorithm 1) and the PID and sliding-mode
//! baselines, behind one interface so experiments compare them on identical runs.
//!
//! Every law turns the measured FSR force into the next *commanded roll* theta (radians from the nominal
//! orientation). SA-KLQR's input is the roll increment u_k = theta_{k+1} - theta_k (the arm's servo interface
//! takes the roll as a quaternion increment, eq. q); the baselines are written in their textbook position
//! form, theta = theta_0 + u_PID, so each is tuned as its literature tunes it.
//!
//! The Koopman state of the cell (shared with identification, `crate::identify`) is the delay vector
//! x_k = [F_k, F_{k-1}, F_{k-2}, theta_k, theta_{k-1}, theta_{k-2}]: the paper's x = (theta, p) plus the
//! measured force, with delays standing in for the unmeasured handle and servo dynamics. The TCP position
//! is left out: on a flat site the force does not depend on where along the plan the sponge is, and the
//! wetness drift it would proxy is captured by scheduling on (F, theta) — a wetter sponge needs more roll
//! for the same force, so it falls in a different region.

use super::safety::Fault;
use swab_common::control::{self, Cmd, Obs, Pid, SaKlqr, ScalarCmd, ScalarObs, Smc, SmcConfig, SmcObs};
use swab_common::koopman::Lifting;
use swab_common::models::{CellModelSet, ModelSetError};

/// Dimension of the cell's Koopman state.
pub const NX: usize = 6;
/// Scheduling coordinates of SA-KLQR: (F, theta).
pub const NS: usize = 2;

/// The delay vector x_k (see the module doc), updated in place each cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ForceState {
    x: [f64; NX],
}

impl ForceState {
    /// A state at rest at force `f` and roll `theta`.
    pub fn at_rest(f: f64, theta: f64) -> Self {
        Self { x: [f, f, f, theta, theta, theta] }
    }
    /// Shifts in a new measurement and the roll commanded for it.
    pub fn push(&mut self, f: f64, theta: f64) {
        self.x = [f, self.x[0], self.x[1], theta, self.x[3], self.x[4]];
    }
    pub fn x(&self) -> &[f64; NX] {
        &self.x
    }
    pub fn force(&self) -> f64 {
        self.x[0]
    }
    pub fn theta(&self) -> f64 {
        self.x[3]
    }
}

/// What a force law sees each cycle.
#[derive(Debug, Clone, Copy)]
pub struct ForceInput<'a> {
    /// Force reference and its first two time derivatives (N, N/s, N/s^2).
    pub r: f64,
    pub r_dot: f64,
    pub r_ddot: f64,
    /// The reference over the coming cycles, r_{k+1}, r_{k+2}, ... (N), as far as the caller knows it (up to
    /// [`ForceLaw::preview_horizon`] values; shorter or empty means held at its last value). Used by SA-KLQR's
    /// constrained preview, ignored by the baselines.
    pub r_future: &'a [f64],
    /// Measured (calibrated) force, N.
    pub f: f64,
    /// The roll commanded last cycle, rad.
    pub theta: f64,
    /// The tool's commanded orientation, for the SA-KLQR quaternion increment.
    pub orientation: nalgebra::UnitQuaternion<f64>,
}

/// What a force law decided.
#[derive(Debug, Clone, Copy, Default)]
pub struct ForceOutput {
    /// The next commanded roll, rad.
    pub theta: f64,
    pub saturated: bool,
    /// SA-KLQR region and blending factor (0 and 1 for the baselines).
    pub region: usize,
    pub beta: f64,
    /// The model's one-step force prediction for the next cycle, when the law has a model.
    pub predicted_f: Option<f64>,
}

/// SA-KLQR with the lifting it needs, preallocated.
pub struct SaKlqrLaw {
    ctrl: SaKlqr,
    lifting: Lifting,
    cmd: Cmd,
    state: ForceState,
    z: Vec<f64>,
    schedule: [f64; NS],
    /// One-step predictor of the selected region: (A row of F, B row of F) in the lifted coordinates.
    predict_rows: Vec<(Vec<f64>, Vec<f64>)>,
    /// Control period, s (turns the model's preview in periods into seconds).
    dt: f64,
    /// The identified box of the lifting's input (see [`LIFTING_BOX_STD`]) and the clamped state.
    x_lo: Vec<f64>,
    x_hi: Vec<f64>,
    x_clamped: Vec<f64>,
}

pub use swab_common::koopman::{lift_in_box, LIFTING_BOX_STD};

impl SaKlqrLaw {
    /// `predict_rows[i]` holds region i's row of (A, B) that predicts z_0 = F (the identity observable);
    /// `dt` is the control period (s) the models were identified at.
    pub fn new(ctrl: SaKlqr, lifting: Lifting, predict_rows: Vec<(Vec<f64>, Vec<f64>)>, dt: f64) -> Self {
        let cmd = ctrl.new_cmd();
        let z = vec![0.0; lifting.dim()];
        let nx = lifting.state_dim();
        let (x_lo, x_hi) = match &lifting.spec().scaler {
            Some(sc) => (
                sc.mean.iter().zip(&sc.std).map(|(m, s)| m - LIFTING_BOX_STD * s).collect(),
                sc.mean.iter().zip(&sc.std).map(|(m, s)| m + LIFTING_BOX_STD * s).collect(),
            ),
            None => (vec![f64::NEG_INFINITY; nx], vec![f64::INFINITY; nx]),
        };
        Self {
            ctrl,
            lifting,
            cmd,
            state: ForceState::default(),
            z,
            schedule: [0.0; NS],
            predict_rows,
            dt,
            x_lo,
            x_hi,
            x_clamped: vec![0.0; nx],
        }
    }
    pub fn controller(&self) -> &SaKlqr {
        &self.ctrl
    }
}

/// The SA-KLQR force law from a model set (identified on the cell, or a bundle from the coordinator): the
/// set is validated and its controller, lifting and predictors built.
pub fn saklqr_law(models: &CellModelSet) -> Result<ForceLaw, ModelSetError> {
    let (ctrl, lifting, rows) = models.build()?;
    Ok(ForceLaw::SaKlqr(Box::new(SaKlqrLaw::new(ctrl, lifting, rows, models.control_period_s))))
}

/// The classical law a control engineer would deploy on this cell (`pid-ff`): PID feedback around a static
/// feedforward of the identified operating points, on a reference led by the loop's delay, with an
/// anti-windup that sees the roll-rate limit.
///
///   theta_k = theta_0 + (g(r_k + T_lead r'_k) - g(F_0)) + u_PID,k,
///
/// with g the roll-for-force curve through the identified operating points (piecewise linear, extended by its
/// end slopes), (F_0, theta_0) the force and roll at the bumpless start, and u_PID clamped each cycle to the
/// window the rate limit `du_max` leaves around the previous command ([`Pid::step_within`]), so the law never
/// asks for a roll step the safety envelope would cut and its integrator does not wind up while it slews.
#[derive(Debug, Clone)]
pub struct PidFf {
    pub pid: Pid,
    /// (force N, roll rad) of the identified operating points, strictly increasing in force (>= 2 points).
    pub feedforward: Vec<(f64, f64)>,
    /// Reference lead T_lead, s.
    pub lead_s: f64,
    /// Largest roll step per cycle, rad.
    pub du_max: f64,
    theta0: f64,
    g0: f64,
}

impl PidFf {
    /// Refuses a feedforward table that is not at least two finite points strictly increasing in force, a
    /// negative or non-finite lead, or a non-positive rate bound.
    pub fn new(pid: Pid, feedforward: Vec<(f64, f64)>, lead_s: f64, du_max: f64) -> Result<Self, String> {
        if feedforward.len() < 2
            || feedforward.iter().any(|(f, t)| !(f.is_finite() && t.is_finite()))
            || feedforward.windows(2).any(|w| w[1].0 <= w[0].0)
        {
            return Err(format!(
                "pid-ff feedforward needs >= 2 finite (force, roll) points strictly increasing in force, got {feedforward:?}"
            ));
        }
        if !(lead_s.is_finite() && lead_s >= 0.0) {
            return Err(format!("pid-ff reference lead {lead_s} s must be finite and >= 0"));
        }
        if !(du_max.is_finite() && du_max > 0.0) {
            return Err(format!("pid-ff roll-rate bound {du_max} rad per cycle must be positive"));
        }
        Ok(Self { pid, feedforward, lead_s, du_max, theta0: 0.0, g0: 0.0 })
    }

    /// g(f): the roll the operating points put at force `f`, linear between them and beyond the ends.
    pub fn roll_for(&self, f: f64) -> f64 {
        let t = &self.feedforward;
        let i = t.partition_point(|(x, _)| *x < f).clamp(1, t.len() - 1);
        let ((f0, r0), (f1, r1)) = (t[i - 1], t[i]);
        r0 + (r1 - r0) * (f - f0) / (f1 - f0)
    }
}

/// The force laws of the experiments.
pub enum ForceLaw {
    SaKlqr(Box<SaKlqrLaw>),
    Pid { pid: Pid, theta0: f64 },
    PidFf(Box<PidFf>),
    Smc { smc: Smc, cfg: SmcConfig, theta0: f64 },
}

impl ForceLaw {
    pub fn name(&self) -> &'static str {
        match self {
            ForceLaw::SaKlqr(_) => "sa-klqr",
            ForceLaw::Pid { .. } => "pid",
            ForceLaw::PidFf(_) => "pid-ff",
            ForceLaw::Smc { .. } => "smc",
        }
    }

    /// Bumpless start from the current force and roll.
    pub fn reset(&mut self, f: f64, theta: f64) {
        match self {
            ForceLaw::SaKlqr(l) => {
                l.state = ForceState::at_rest(f, theta);
                let _ = l.ctrl.reset(&[0.0]);
            }
            ForceLaw::Pid { pid, theta0 } => {
                pid.reset();
                *theta0 = theta;
            }
            ForceLaw::PidFf(l) => {
                l.pid.reset();
                l.theta0 = theta;
                l.g0 = l.roll_for(f);
            }
            ForceLaw::Smc { smc, cfg, theta0 } => {
                // A fresh controller from the validated configuration: clears the integral and filters.
                if let Ok(fresh) = Smc::new(*cfg) {
                    *smc = fresh;
                }
                *theta0 = theta;
            }
        }
    }

    /// How many future reference values the law can use ([`ForceInput::r_future`]); 0 for the baselines and
    /// for SA-KLQR without a preview.
    pub fn preview_horizon(&self) -> usize {
        match self {
            ForceLaw::SaKlqr(l) => l.ctrl.preview_horizon(),
            _ => 0,
        }
    }

    /// One cycle. Never allocates. A non-finite input is a fault, and no command is produced.
    pub fn step(&mut self, inp: &ForceInput<'_>) -> Result<ForceOutput, Fault> {
        if !(inp.r.is_finite() && inp.f.is_finite() && inp.theta.is_finite()) {
            return Err(Fault::Controller);
        }
        match self {
            ForceLaw::SaKlqr(l) => {
                l.state.push(inp.f, inp.theta);
                lift_in_box(&l.lifting, l.state.x(), (&l.x_lo, &l.x_hi), &mut l.x_clamped, &mut l.z);
                l.schedule = [inp.f, inp.theta];
                let y = [inp.f];
                // With the constrained preview the law sees the future reference itself; without it, the
                // derivative preview from the model's closed loop (swab_common::control::lqr, "Reference
                // preview"): r + a1 r' + a2 r'' cancels the nominal loop's low-frequency lag to second order.
                let r = if l.ctrl.preview_horizon() > 0 {
                    [inp.r]
                } else {
                    let (a1, a2) = l.ctrl.preview(0);
                    [inp.r + a1 * l.dt * inp.r_dot + a2 * l.dt * l.dt * inp.r_ddot]
                };
                let obs = Obs { z: &l.z, y: &y, r: &r, schedule: &l.schedule, orientation: inp.orientation };
                l.ctrl
                    .step_with_preview(&obs, inp.r_future, &mut l.cmd)
                    .map_err(|_: control::Fault| Fault::Controller)?;
                let u = l.cmd.u[0];
                let (a_row, b_row) = &l.predict_rows[l.cmd.region];
                let predicted = a_row.iter().zip(&l.z).map(|(a, z)| a * z).sum::<f64>() + b_row[0] * u;
                Ok(ForceOutput {
                    theta: inp.theta + u,
                    saturated: l.cmd.saturated,
                    region: l.cmd.region,
                    beta: l.cmd.beta,
                    predicted_f: Some(predicted),
                })
            }
            ForceLaw::Pid { pid, theta0 } => {
                let mut c = ScalarCmd::default();
                pid.step(&ScalarObs { r: inp.r, y: inp.f }, &mut c).map_err(|_| Fault::Controller)?;
                Ok(ForceOutput {
                    theta: *theta0 + c.u,
                    saturated: c.saturated,
                    region: 0,
                    beta: 1.0,
                    predicted_f: None,
                })
            }
            ForceLaw::PidFf(l) => {
                let ff = l.theta0 + l.roll_for(inp.r + l.lead_s * inp.r_dot) - l.g0;
                // The rate window around the previous command, as a window on the PID's own output.
                let (lo, hi) = (inp.theta - l.du_max - ff, inp.theta + l.du_max - ff);
                let mut c = ScalarCmd::default();
                l.pid
                    .step_within(&ScalarObs { r: inp.r, y: inp.f }, lo, hi, &mut c)
                    .map_err(|_| Fault::Controller)?;
                Ok(ForceOutput {
                    theta: ff + c.u,
                    saturated: c.saturated,
                    region: 0,
                    beta: 1.0,
                    predicted_f: None,
                })
            }
            ForceLaw::Smc { smc, theta0, .. } => {
                let mut c = ScalarCmd::default();
                let obs = SmcObs { r: inp.r, r_dot: inp.r_dot, r_ddot: inp.r_ddot, y: inp.f };
                smc.step(&obs, &mut c).map_err(|_| Fault::Controller)?;
                Ok(ForceOutput {
                    theta: *theta0 + c.u,
                    saturated: c.saturated,
                    region: 0,
                    beta: 1.0,
                    predicted_f: None,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pid_ff(kp: f64) -> ForceLaw {
        let pid = Pid::new(control::PidConfig {
            gains: control::PidGains { kp, ki: 0.0, kd: 0.0 },
            dt: 0.002,
            derivative_filter_tau: 0.0,
            u_min: -1.0,
            u_max: 1.0,
            tracking_time: 1.0,
        })
        .unwrap();
        let table = vec![(2.0, 0.10), (6.0, 0.20), (10.0, 0.25)];
        ForceLaw::PidFf(Box::new(PidFf::new(pid, table, 0.01, 0.003).unwrap()))
    }

    fn input(r: f64, r_dot: f64, f: f64, theta: f64) -> ForceInput<'static> {
        ForceInput { r, r_dot, r_ddot: 0.0, r_future: &[], f, theta, orientation: Default::default() }
    }

    // The feedforward interpolates the operating points (and extends the end slopes), is relative to the
    // bumpless start, leads the reference by T_lead r', and the command never moves faster than du_max.
    #[test]
    fn pid_ff_feeds_forward_the_operating_points_within_the_rate_bound() {
        let ForceLaw::PidFf(l) = pid_ff(0.0) else { unreachable!() };
        assert!((l.roll_for(4.0) - 0.15).abs() < 1e-12);
        assert!((l.roll_for(14.0) - 0.30).abs() < 1e-12, "extended by the last slope");
        assert!((l.roll_for(0.0) - 0.05).abs() < 1e-12, "extended by the first slope");
        let mut law = pid_ff(0.0);
        law.reset(2.0, 0.5);
        // r = 2.0 with r' = 100 N/s leads to 3 N: g(3) - g(2) = 0.025 rad, more than the 3 mrad bound.
        let out = law.step(&input(2.0, 100.0, 2.0, 0.5)).unwrap();
        assert!((out.theta - 0.503).abs() < 1e-12, "rate-bounded: {}", out.theta);
        assert!(out.saturated);
        // With r' = 0 the feedforward falls back to the start's roll: from 0.525 the command comes down at the
        // bound, not in one step.
        let out = law.step(&input(2.0, 0.0, 2.0, 0.525)).unwrap();
        assert!((out.theta - 0.522).abs() < 1e-12, "{}", out.theta);
        let mut law = pid_ff(0.01);
        law.reset(6.0, 0.2);
        // Proportional feedback on top: 1 N short at the start's force is +0.01 rad.
        let out = law.step(&input(6.0, 0.0, 5.0, 0.2)).unwrap();
        assert!((out.theta - 0.203).abs() < 1e-12, "bounded at +3 mrad: {}", out.theta);
        // Inside the bound: 0.2 N short is +2 mrad, less what the back-calculation took off the integral
        // while the first step was clamped (dt / T_t (u - raw) = 0.002 x (0.003 - 0.01)).
        let out = law.step(&input(6.0, 0.0, 5.8, 0.2)).unwrap();
        let expected = 0.2 + 0.01 * (6.0 - 5.8) + 0.002 * (0.003 - 0.01);
        assert!((out.theta - expected).abs() < 1e-12, "inside the bound: {}", out.theta);
        assert!(PidFf::new(
            Pid::new(control::PidConfig {
                gains: control::PidGains { kp: 1.0, ki: 0.0, kd: 0.0 },
                dt: 0.002,
                derivative_filter_tau: 0.0,
                u_min: -1.0,
                u_max: 1.0,
                tracking_time: 1.0,
            })
            .unwrap(),
            vec![(2.0, 0.1), (2.0, 0.2)],
            0.0,
            0.003
        )
        .is_err());
    }
}
