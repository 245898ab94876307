//! The PID baseline and its Ziegler–Nichols tuning from an ultimate-gain (relay) experiment.
//!
//! Law (parallel form, sampled at dt, the paper's u_PID):
//!   u = Kp e + I + D,   e = r - y,
//!   D_k = tau/(tau + dt) D_{k-1} - Kd/(tau + dt) (y_k - y_{k-1})   (backward-Euler first-order filter on the
//!         derivative of the measurement, not of the error: no derivative kick on reference steps),
//!   I_{k+1} = I_k + Ki dt e_k + dt/T_t (u_sat - u_raw)   (back-calculation anti-windup, Åström & Hägglund 1995).

use super::{ControlError, Fault};

/// PID gains in parallel form (Ki = Kp / Ti, Kd = Kp Td).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

/// PID configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidConfig {
    pub gains: PidGains,
    /// Sample period (s).
    pub dt: f64,
    /// Derivative filter time constant (s); a common choice is Td / 10.
    pub derivative_filter_tau: f64,
    pub u_min: f64,
    pub u_max: f64,
    /// Back-calculation tracking time T_t (s); sqrt(Ti Td) or Ti / 2 are the usual choices.
    pub tracking_time: f64,
}

/// Scalar observation for the baselines: reference and measured force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalarObs {
    pub r: f64,
    pub y: f64,
}

/// Scalar command written by the baselines.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScalarCmd {
    pub u: f64,
    pub saturated: bool,
}

/// A PID controller with state preallocated (it has no heap state at all).
#[derive(Debug, Clone)]
pub struct Pid {
    cfg: PidConfig,
    integral: f64,
    derivative: f64,
    y_prev: Option<f64>,
}

impl Pid {
    /// Validates the configuration (finite, dt > 0, tau >= 0, T_t > 0, u_min < u_max).
    pub fn new(cfg: PidConfig) -> Result<Self, ControlError> {
        let g = cfg.gains;
        for (name, v) in [("kp", g.kp), ("ki", g.ki), ("kd", g.kd)] {
            if !v.is_finite() {
                return Err(ControlError::InvalidParameter { name, value: v, reason: "gain must be finite" });
            }
        }
        let checks = [
            ("dt", cfg.dt, cfg.dt > 0.0 && cfg.dt.is_finite(), "sample period must be positive"),
            (
                "derivative_filter_tau",
                cfg.derivative_filter_tau,
                cfg.derivative_filter_tau >= 0.0,
                "must be >= 0",
            ),
            ("tracking_time", cfg.tracking_time, cfg.tracking_time > 0.0, "must be positive"),
            ("u_min", cfg.u_min, cfg.u_min < cfg.u_max, "need u_min < u_max"),
        ];
        for (name, value, ok, reason) in checks {
            if !ok || value.is_nan() {
                return Err(ControlError::InvalidParameter { name, value, reason });
            }
        }
        Ok(Self { cfg, integral: 0.0, derivative: 0.0, y_prev: None })
    }

    /// Clears integrator and derivative state.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.derivative = 0.0;
        self.y_prev = None;
    }

    /// One step; non-finite observations are a [`Fault`] and leave the state untouched.
    pub fn step(&mut self, obs: &ScalarObs, cmd: &mut ScalarCmd) -> Result<(), Fault> {
        self.step_within(obs, f64::NEG_INFINITY, f64::INFINITY, cmd)
    }

    /// One step whose output is clamped to `[lo, hi]` as well as to `[u_min, u_max]`, with the
    /// back-calculation seeing that clamp: a caller whose actuator is rate-limited passes the window the
    /// rate limit leaves this cycle, so the integrator does not wind up against the rate clamp either
    /// (Åström & Hägglund 1995, sec. 3.5: anti-windup must see every limit the actuator imposes).
    /// An empty window (`lo > hi`) is clamped to `hi`.
    pub fn step_within(
        &mut self,
        obs: &ScalarObs,
        lo: f64,
        hi: f64,
        cmd: &mut ScalarCmd,
    ) -> Result<(), Fault> {
        for (field, value) in [("r", obs.r), ("y", obs.y), ("lo", lo), ("hi", hi)] {
            if value.is_nan() || (field != "lo" && field != "hi" && !value.is_finite()) {
                return Err(Fault::NonFinite { field, index: 0, value });
            }
        }
        let c = &self.cfg;
        let e = obs.r - obs.y;
        let dy = obs.y - self.y_prev.unwrap_or(obs.y);
        self.derivative =
            (c.derivative_filter_tau * self.derivative - c.gains.kd * dy) / (c.derivative_filter_tau + c.dt);
        let raw = c.gains.kp * e + self.integral + self.derivative;
        let u = raw.max(c.u_min.max(lo)).min(c.u_max.min(hi));
        self.integral += c.gains.ki * c.dt * e + c.dt / c.tracking_time * (u - raw);
        self.y_prev = Some(obs.y);
        cmd.u = u;
        cmd.saturated = u != raw;
        Ok(())
    }
}

/// Ultimate gain and period from an experiment, with the oscillation's half peak-to-peak amplitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UltimateGain {
    pub ku: f64,
    pub tu: f64,
    pub amplitude: f64,
}

/// The rows of Ziegler & Nichols' (1942) ultimate-sensitivity table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ZnRule {
    P,
    Pi,
    Pid,
}

/// Ziegler–Nichols (1942) classic table: P: Kp = 0.5 Ku; PI: Kp = 0.45 Ku, Ti = Tu / 1.2;
/// PID: Kp = 0.6 Ku, Ti = Tu / 2, Td = Tu / 8. Returned in parallel form.
pub fn ziegler_nichols(ug: UltimateGain, rule: ZnRule) -> PidGains {
    match rule {
        ZnRule::P => PidGains { kp: 0.5 * ug.ku, ki: 0.0, kd: 0.0 },
        ZnRule::Pi => {
            let kp = 0.45 * ug.ku;
            PidGains { kp, ki: kp / (ug.tu / 1.2), kd: 0.0 }
        }
        ZnRule::Pid => {
            let kp = 0.6 * ug.ku;
            PidGains { kp, ki: kp / (ug.tu / 2.0), kd: kp * ug.tu / 8.0 }
        }
    }
}

/// Relay feedback experiment (Åström & Hägglund 1984): u = u0 + h sign(setpoint - y) drives the loop into a
/// limit cycle at the phase-crossover frequency; Tu is its period and, by the describing function of the
/// relay, Ku = 4 h / (pi a) with a the output's half peak-to-peak amplitude.
///
/// `plant` maps the input held over one sample of length `dt` to the next output. The experiment runs at
/// most `max_steps` samples and needs 8 upward crossings; the period is the mean of the last 4 cycles, which
/// must agree within 2 % or one sample, whichever is larger (sustained oscillation), else
/// [`ControlError::NoSustainedOscillation`].
pub fn relay_ultimate_gain(
    mut plant: impl FnMut(f64) -> f64,
    setpoint: f64,
    u0: f64,
    h: f64,
    dt: f64,
    max_steps: usize,
) -> Result<UltimateGain, ControlError> {
    for (name, v, ok) in
        [("h", h, h > 0.0), ("dt", dt, dt > 0.0), ("setpoint", setpoint, true), ("u0", u0, true)]
    {
        if !ok || !v.is_finite() {
            return Err(ControlError::InvalidParameter {
                name,
                value: v,
                reason: "must be finite (and positive)",
            });
        }
    }
    const CYCLES: usize = 8;
    let mut crossings: Vec<f64> = Vec::with_capacity(CYCLES + 1);
    let mut peaks: Vec<(f64, f64)> = Vec::with_capacity(CYCLES + 1); // (max, min) of y per cycle
    let (mut ymax, mut ymin) = (f64::NEG_INFINITY, f64::INFINITY);
    let mut e_prev = f64::NAN;
    let mut u = u0 + h;
    for k in 0..max_steps {
        let y = plant(u);
        if !y.is_finite() {
            return Err(ControlError::NoSustainedOscillation {
                reason: "the plant returned a non-finite output",
            });
        }
        let e = setpoint - y;
        ymax = ymax.max(y);
        ymin = ymin.min(y);
        if e_prev < 0.0 && e >= 0.0 {
            // Upward crossing of the error between samples k-1 and k, located by linear interpolation.
            let t = (k as f64 - 1.0 + (-e_prev) / (e - e_prev)) * dt;
            crossings.push(t);
            peaks.push((ymax, ymin));
            ymax = f64::NEG_INFINITY;
            ymin = f64::INFINITY;
            if crossings.len() > CYCLES {
                break;
            }
        }
        e_prev = e;
        u = if e > 0.0 { u0 + h } else { u0 - h };
    }
    if crossings.len() <= CYCLES {
        return Err(ControlError::NoSustainedOscillation { reason: "fewer than 8 cycles within max_steps" });
    }
    let periods: Vec<f64> = crossings.windows(2).map(|w| w[1] - w[0]).collect();
    let last = &periods[periods.len() - 4..];
    let tu = last.iter().sum::<f64>() / 4.0;
    // 2 % of the period, but never below one sample: a fast limit cycle (the cell's is ~6 samples) on a noisy
    // sensor moves each interpolated crossing by a fraction of a sample, which alone exceeds 2 % of it.
    if last.iter().any(|t| (t - tu).abs() > (0.02 * tu).max(dt)) {
        return Err(ControlError::NoSustainedOscillation {
            reason: "cycle periods still vary by more than 2 % (or one sample)",
        });
    }
    let amps: Vec<f64> = peaks[peaks.len() - 4..].iter().map(|(hi, lo)| 0.5 * (hi - lo)).collect();
    let amplitude = amps.iter().sum::<f64>() / 4.0;
    if !(amplitude > 0.0) {
        return Err(ControlError::NoSustainedOscillation { reason: "the output does not oscillate" });
    }
    Ok(UltimateGain { ku: 4.0 * h / (std::f64::consts::PI * amplitude), tu, amplitude })
}
