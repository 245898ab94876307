//! The paper's sliding-mode baseline (eq. u_SMC) with a boundary layer against chattering:
//!
//!   u = (r'' - f0(y, y')) / b0 + K1 e + K2 e' + epsilon sat(s / phi) + Ks s,
//!   s = e + lambda1 e' + lambda2 int(e),    e = r - y,
//!
//! on the nominal second-order force model y'' = f0(y, y') + b0 u with f0 = -a0 y - a1 y'. The paper's
//! sign(s) is replaced by sat(s / phi) (Slotine & Li 1991, sec. 7.2): inside the layer |s| < phi the switching
//! term is linear, which removes the chattering at the price of an O(phi) error bound; phi = 0 restores sign.
//! y' is estimated by a first-order filtered difference (time constant tau) and e' = r' - y'. The integral of
//! e is frozen while the output saturates in the direction the error pushes (conditional anti-windup).

use super::pid::ScalarCmd;
use super::{ControlError, Fault};

/// Sliding-mode configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmcConfig {
    /// Nominal model y'' = -a0 y - a1 y' + b0 u.
    pub a0: f64,
    pub a1: f64,
    pub b0: f64,
    pub k1: f64,
    pub k2: f64,
    pub k_s: f64,
    pub epsilon: f64,
    /// Boundary-layer width phi (>= 0; 0 is the discontinuous sign law).
    pub phi: f64,
    pub lambda1: f64,
    pub lambda2: f64,
    pub dt: f64,
    /// Time constant of the derivative filter (s).
    pub derivative_filter_tau: f64,
    pub u_min: f64,
    pub u_max: f64,
}

/// What the SMC observes: the reference with its first two derivatives, and the measured force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmcObs {
    pub r: f64,
    pub r_dot: f64,
    pub r_ddot: f64,
    pub y: f64,
}

/// The sliding-mode controller.
#[derive(Debug, Clone)]
pub struct Smc {
    cfg: SmcConfig,
    integral: f64,
    y_dot: f64,
    y_prev: Option<f64>,
    s: f64,
}

impl Smc {
    /// Validates the configuration: finite values, b0 != 0, non-negative gains, dt > 0, u_min < u_max.
    pub fn new(cfg: SmcConfig) -> Result<Self, ControlError> {
        let c = cfg;
        let all = [
            ("a0", c.a0),
            ("a1", c.a1),
            ("b0", c.b0),
            ("k1", c.k1),
            ("k2", c.k2),
            ("k_s", c.k_s),
            ("epsilon", c.epsilon),
            ("phi", c.phi),
            ("lambda1", c.lambda1),
            ("lambda2", c.lambda2),
            ("dt", c.dt),
            ("derivative_filter_tau", c.derivative_filter_tau),
            ("u_min", c.u_min),
            ("u_max", c.u_max),
        ];
        for (name, value) in all {
            if !value.is_finite() {
                return Err(ControlError::InvalidParameter { name, value, reason: "must be finite" });
            }
        }
        let nonneg = [
            ("k1", c.k1),
            ("k2", c.k2),
            ("k_s", c.k_s),
            ("epsilon", c.epsilon),
            ("phi", c.phi),
            ("lambda1", c.lambda1),
            ("lambda2", c.lambda2),
            ("derivative_filter_tau", c.derivative_filter_tau),
        ];
        for (name, value) in nonneg {
            if value < 0.0 {
                return Err(ControlError::InvalidParameter { name, value, reason: "must be non-negative" });
            }
        }
        if c.b0 == 0.0 {
            return Err(ControlError::InvalidParameter {
                name: "b0",
                value: c.b0,
                reason: "input gain must be non-zero",
            });
        }
        if !(c.dt > 0.0) {
            return Err(ControlError::InvalidParameter {
                name: "dt",
                value: c.dt,
                reason: "must be positive",
            });
        }
        if !(c.u_min < c.u_max) {
            return Err(ControlError::InvalidParameter {
                name: "u_min",
                value: c.u_min,
                reason: "need u_min < u_max",
            });
        }
        Ok(Self { cfg, integral: 0.0, y_dot: 0.0, y_prev: None, s: 0.0 })
    }

    /// The sliding variable s of the last step.
    pub fn sliding_variable(&self) -> f64 {
        self.s
    }

    /// One step; non-finite observations are a [`Fault`] and leave the state untouched.
    pub fn step(&mut self, obs: &SmcObs, cmd: &mut ScalarCmd) -> Result<(), Fault> {
        for (field, value) in [("r", obs.r), ("r_dot", obs.r_dot), ("r_ddot", obs.r_ddot), ("y", obs.y)] {
            if !value.is_finite() {
                return Err(Fault::NonFinite { field, index: 0, value });
            }
        }
        let c = &self.cfg;
        let dy = obs.y - self.y_prev.unwrap_or(obs.y);
        // Backward-Euler filtered derivative: tau y'_k + dt y'_k = tau y'_{k-1} + dy.
        self.y_dot = (c.derivative_filter_tau * self.y_dot + dy) / (c.derivative_filter_tau + c.dt);
        let e = obs.r - obs.y;
        let e_dot = obs.r_dot - self.y_dot;
        let s = e + c.lambda1 * e_dot + c.lambda2 * self.integral;
        let switching =
            if c.phi > 0.0 { (s / c.phi).clamp(-1.0, 1.0) } else { s.signum() * (s != 0.0) as u8 as f64 };
        let f0 = -c.a0 * obs.y - c.a1 * self.y_dot;
        let raw = (obs.r_ddot - f0) / c.b0 + c.k1 * e + c.k2 * e_dot + c.epsilon * switching + c.k_s * s;
        let u = raw.clamp(c.u_min, c.u_max);
        let pushes_further = (raw - u) * e * c.b0.signum() > 0.0;
        if !pushes_further {
            self.integral += e * c.dt;
        }
        self.y_prev = Some(obs.y);
        self.s = s;
        cmd.u = u;
        cmd.saturated = u != raw;
        Ok(())
    }
}
