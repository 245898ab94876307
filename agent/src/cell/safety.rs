//! The safety envelope around every command the cell loop sends (design.md, "Real time").
//!
//! Every cycle the loop hands the envelope what it measured ([`Observation`]) before using it, and the
//! command it built ([`Pose`]) before sending it. The envelope refuses stale, non-finite or out-of-range data,
//! limits roll, roll rate and TCP speed, keeps the TCP inside a workspace box, watches actuator saturation and
//! the model's one-step prediction error. The first fault latches: from then on the only command the
//! envelope lets out is a retract at bounded speed built from the last pose that passed the checks, or a
//! protective stop when there is none. Nothing here allocates; it runs in the 500 Hz step.

use crate::hal::{Nanos, Pose, SafetyMode};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Limits of the envelope. Defaults suit the paper's UR5e swab cell (25 N hard force limit).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct SafetyConfig {
    /// Hard limit on the calibrated FSR force, newtons.
    pub max_force_n: f64,
    /// Largest roll away from the task's nominal orientation, radians.
    pub max_roll_rad: f64,
    /// Largest roll rate, radians per second.
    pub max_roll_rate_rad_s: f64,
    /// Largest TCP speed between two consecutive commands, metres per second.
    pub max_tcp_speed_m_s: f64,
    /// Workspace box in the base frame, metres: `[min, max]` per axis.
    pub workspace_min_m: [f64; 3],
    pub workspace_max_m: [f64; 3],
    /// An arm state (RTDE package) older than this many control cycles is stale: the stream runs at the
    /// loop's own 500 Hz, so 3 cycles is two missed packages.
    pub max_arm_staleness_cycles: u32,
    /// An FSR sample older than this many control cycles is stale: the FSR samples at 1 kHz, two samples
    /// per cycle, so 3 cycles is five missed samples. Its own limit, since the FSR's serial link has its
    /// own latency and jitter, unrelated to the arm's Ethernet.
    pub max_fsr_staleness_cycles: u32,
    /// A pad frame older than this many control cycles is stale: the pad scans at 100 Hz, one frame per 5
    /// cycles, so the default allows three frame periods.
    pub max_pad_staleness_cycles: u32,
    /// Actuator saturation tolerated for at most this many consecutive cycles.
    pub max_saturated_cycles: u32,
    /// Model-mismatch monitor: window of one-step prediction errors, cycles.
    pub mismatch_window: usize,
    /// Model-mismatch monitor: mean absolute one-step force prediction error that faults, newtons.
    pub max_mean_prediction_error_n: f64,
    /// Retract speed after a fault, metres per second (upwards, +z).
    pub retract_speed_m_s: f64,
    /// Retract distance after a fault, metres.
    pub retract_distance_m: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            max_force_n: 25.0,
            max_roll_rad: 0.6,
            max_roll_rate_rad_s: 1.5,
            max_tcp_speed_m_s: 0.25,
            workspace_min_m: [-0.8, -0.8, -0.05],
            workspace_max_m: [0.8, 0.8, 0.9],
            max_arm_staleness_cycles: 3,
            max_fsr_staleness_cycles: 3,
            max_pad_staleness_cycles: 15,
            max_saturated_cycles: 250,
            mismatch_window: 250,
            max_mean_prediction_error_n: 4.0,
            retract_speed_m_s: 0.05,
            retract_distance_m: 0.05,
        }
    }
}

/// What is wrong with a [`SafetyConfig`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SafetyConfigError {
    #[error("safety.{field} must be finite and positive, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("safety.workspace: axis {axis} has min {min} >= max {max}")]
    EmptyWorkspace { axis: usize, min: f64, max: f64 },
    #[error("safety.{field} must be at least 1")]
    ZeroCount { field: &'static str },
}

impl SafetyConfig {
    /// The canary guard: this envelope tightened, run on the first swabs of a new bundle on a cell that has
    /// a previous bundle to fall back to (`fleet::executor`). It stops the swab (and retracts) while the
    /// cell's own envelope still has a margin: at 80 % of the force limit, 5/6 of the roll limit (0.5 of
    /// 0.6 rad by default), half the saturation time and 3/4 of the mean prediction error.
    pub fn canary_guard(&self) -> SafetyConfig {
        SafetyConfig {
            max_force_n: self.max_force_n * 0.8,
            max_roll_rad: self.max_roll_rad * 5.0 / 6.0,
            max_saturated_cycles: (self.max_saturated_cycles / 2).max(1),
            max_mean_prediction_error_n: self.max_mean_prediction_error_n * 0.75,
            ..self.clone()
        }
    }

    /// Checks every limit; a cell refuses to start on an invalid envelope.
    pub fn validate(&self) -> Result<(), SafetyConfigError> {
        let positive = [
            ("max_force_n", self.max_force_n),
            ("max_roll_rad", self.max_roll_rad),
            ("max_roll_rate_rad_s", self.max_roll_rate_rad_s),
            ("max_tcp_speed_m_s", self.max_tcp_speed_m_s),
            ("max_mean_prediction_error_n", self.max_mean_prediction_error_n),
            ("retract_speed_m_s", self.retract_speed_m_s),
            ("retract_distance_m", self.retract_distance_m),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(SafetyConfigError::NotPositive { field, value });
            }
        }
        for axis in 0..3 {
            let (min, max) = (self.workspace_min_m[axis], self.workspace_max_m[axis]);
            if !(min.is_finite() && max.is_finite() && min < max) {
                return Err(SafetyConfigError::EmptyWorkspace { axis, min, max });
            }
        }
        for (field, v) in [
            ("max_arm_staleness_cycles", self.max_arm_staleness_cycles as usize),
            ("max_fsr_staleness_cycles", self.max_fsr_staleness_cycles as usize),
            ("max_pad_staleness_cycles", self.max_pad_staleness_cycles as usize),
            ("max_saturated_cycles", self.max_saturated_cycles as usize),
            ("mismatch_window", self.mismatch_window),
        ] {
            if v == 0 {
                return Err(SafetyConfigError::ZeroCount { field });
            }
        }
        Ok(())
    }
}

/// Which sensor a staleness or finiteness fault is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Source {
    Arm,
    ForceCell,
    Pad,
    Command,
}

/// Why the envelope stopped the cell. Small and `Copy`: raised inside the 500 Hz step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, thiserror::Error)]
pub enum Fault {
    #[error("{sensor:?} sample is {age_cycles} cycles old (limit {limit})")]
    Stale { sensor: Source, age_cycles: u32, limit: u32 },
    #[error("{sensor:?} reported a non-finite value")]
    NonFinite { sensor: Source },
    #[error("force {force_n:.2} N exceeds the hard limit {limit_n:.2} N")]
    ForceLimit { force_n: f64, limit_n: f64 },
    #[error("roll {roll_rad:.3} rad exceeds the limit {limit_rad:.3} rad")]
    RollLimit { roll_rad: f64, limit_rad: f64 },
    #[error("commanded position leaves the workspace on axis {axis} ({value:.3} m)")]
    Workspace { axis: usize, value: f64 },
    #[error("actuator saturated for {cycles} consecutive cycles")]
    Saturated { cycles: u32 },
    #[error("model mismatch: mean one-step force prediction error {mean_error_n:.2} N over the window")]
    ModelMismatch { mean_error_n: f64 },
    #[error("robot safety system is in {mode:?}")]
    RobotSafety { mode: SafetyMode },
    #[error("device error from {sensor:?}")]
    Device { sensor: Source },
    #[error("no contact found within the approach range")]
    NoContact,
    #[error("alignment did not reach the target force in time")]
    AlignmentTimeout,
    #[error("controller rejected its input")]
    Controller,
    #[error("aborted by request")]
    Aborted,
}

impl Fault {
    /// Whether a model bundle can have caused this fault: limits the force law reaches (force, roll,
    /// saturation, prediction error, an alignment that never settles, a controller that refuses its
    /// state). Stale or failed sensors, the robot's own safety system, the workspace and an abort are the
    /// cell's, whatever bundle it runs.
    pub fn may_come_from_the_model(&self) -> bool {
        matches!(
            self,
            Fault::ForceLimit { .. }
                | Fault::RollLimit { .. }
                | Fault::Saturated { .. }
                | Fault::ModelMismatch { .. }
                | Fault::AlignmentTimeout
                | Fault::Controller
        )
    }
}

/// What the loop measured this cycle, before it is used.
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    pub now: Nanos,
    pub tcp: Pose,
    pub arm_stamp: Nanos,
    pub safety_mode: SafetyMode,
    /// Calibrated FSR force, newtons.
    pub force_n: f64,
    pub force_stamp: Nanos,
    /// Stamp of the latest pad frame, when the pad is in use.
    pub pad_stamp: Option<Nanos>,
}

/// The envelope's state: the latched fault, the last good pose, monitors.
pub struct SafetyEnvelope {
    cfg: SafetyConfig,
    period: Nanos,
    nominal: UnitQuaternion<f64>,
    last_good: Option<Pose>,
    last_command: Option<Pose>,
    latched: Option<Fault>,
    retract_from: Option<Pose>,
    retract_elapsed_s: f64,
    saturated_cycles: u32,
    mismatch: [f64; MISMATCH_CAP],
    mismatch_len: usize,
    mismatch_head: usize,
    mismatch_sum: f64,
}

/// The mismatch window lives in a fixed array so the step never allocates.
const MISMATCH_CAP: usize = 2048;

impl SafetyEnvelope {
    /// A new envelope for a control period; `nominal` is the task's reference orientation (roll = 0).
    pub fn new(
        cfg: SafetyConfig,
        period: Nanos,
        nominal: UnitQuaternion<f64>,
    ) -> Result<Self, SafetyConfigError> {
        cfg.validate()?;
        if cfg.mismatch_window > MISMATCH_CAP {
            return Err(SafetyConfigError::NotPositive {
                field: "mismatch_window (at most 2048)",
                value: cfg.mismatch_window as f64,
            });
        }
        Ok(Self {
            cfg,
            period: period.max(1),
            nominal,
            last_good: None,
            last_command: None,
            latched: None,
            retract_from: None,
            retract_elapsed_s: 0.0,
            saturated_cycles: 0,
            mismatch: [0.0; MISMATCH_CAP],
            mismatch_len: 0,
            mismatch_head: 0,
            mismatch_sum: 0.0,
        })
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<Fault> {
        self.latched
    }

    /// The pose a latched fault retracts from: the last trusted observation (or, failing that, the last
    /// command); `None` before a fault or when there was neither.
    pub fn retract_from(&self) -> Option<Pose> {
        self.retract_from
    }

    /// Latches a fault raised elsewhere (device error, alignment timeout, abort). The first one wins.
    pub fn latch(&mut self, fault: Fault) {
        if self.latched.is_none() {
            self.latched = Some(fault);
            self.retract_from = self.last_good.or(self.last_command);
            self.retract_elapsed_s = 0.0;
        }
    }

    /// Roll of `q` relative to the nominal orientation, radians (signed, about the relative rotation's axis).
    pub fn roll_of(&self, q: &UnitQuaternion<f64>) -> f64 {
        let rel = self.nominal.inverse() * q;
        rel.angle() * rel.axis().map(|a| a.y.signum()).unwrap_or(1.0)
    }

    fn age_cycles(&self, now: Nanos, stamp: Nanos) -> u32 {
        (now.saturating_sub(stamp) / self.period).min(u32::MAX as u64) as u32
    }

    /// Checks a measurement before anything is built from it. On failure the fault is latched.
    pub fn check_observation(&mut self, obs: &Observation) -> Result<(), Fault> {
        if let Some(f) = self.latched {
            return Err(f);
        }
        let r = self.observation_fault(obs);
        match r {
            Some(f) => {
                self.latch(f);
                Err(f)
            }
            None => {
                self.last_good = Some(obs.tcp);
                Ok(())
            }
        }
    }

    fn observation_fault(&self, obs: &Observation) -> Option<Fault> {
        if !obs.tcp.is_finite() {
            return Some(Fault::NonFinite { sensor: Source::Arm });
        }
        if !obs.safety_mode.allows_motion() {
            return Some(Fault::RobotSafety { mode: obs.safety_mode });
        }
        if !obs.force_n.is_finite() {
            return Some(Fault::NonFinite { sensor: Source::ForceCell });
        }
        let c = &self.cfg;
        let checks = [
            (Source::Arm, Some(obs.arm_stamp), c.max_arm_staleness_cycles),
            (Source::ForceCell, Some(obs.force_stamp), c.max_fsr_staleness_cycles),
            (Source::Pad, obs.pad_stamp, c.max_pad_staleness_cycles),
        ];
        for (sensor, stamp, limit) in checks {
            if let Some(stamp) = stamp {
                let age = self.age_cycles(obs.now, stamp);
                if age > limit {
                    return Some(Fault::Stale { sensor, age_cycles: age, limit });
                }
            }
        }
        if obs.force_n > self.cfg.max_force_n {
            return Some(Fault::ForceLimit { force_n: obs.force_n, limit_n: self.cfg.max_force_n });
        }
        None
    }

    /// Records whether the controller's output was saturated this cycle.
    pub fn note_saturation(&mut self, saturated: bool) -> Result<(), Fault> {
        if let Some(f) = self.latched {
            return Err(f);
        }
        self.saturated_cycles = if saturated { self.saturated_cycles + 1 } else { 0 };
        if self.saturated_cycles > self.cfg.max_saturated_cycles {
            let f = Fault::Saturated { cycles: self.saturated_cycles };
            self.latch(f);
            return Err(f);
        }
        Ok(())
    }

    /// Records the model's one-step force prediction error; faults when its windowed mean is too large.
    pub fn note_prediction_error(&mut self, error_n: f64) -> Result<(), Fault> {
        if let Some(f) = self.latched {
            return Err(f);
        }
        if !error_n.is_finite() {
            let f = Fault::NonFinite { sensor: Source::Command };
            self.latch(f);
            return Err(f);
        }
        let w = self.cfg.mismatch_window;
        let e = error_n.abs();
        if self.mismatch_len == w {
            self.mismatch_sum -= self.mismatch[self.mismatch_head];
        } else {
            self.mismatch_len += 1;
        }
        self.mismatch[self.mismatch_head] = e;
        self.mismatch_sum += e;
        self.mismatch_head = (self.mismatch_head + 1) % w;
        if self.mismatch_len == w {
            let mean = self.mismatch_sum / w as f64;
            if mean > self.cfg.max_mean_prediction_error_n {
                let f = Fault::ModelMismatch { mean_error_n: mean };
                self.latch(f);
                return Err(f);
            }
        }
        Ok(())
    }

    /// Clears the saturation and mismatch monitors (between phases whose models differ).
    pub fn reset_monitors(&mut self) {
        self.saturated_cycles = 0;
        self.mismatch_len = 0;
        self.mismatch_head = 0;
        self.mismatch_sum = 0.0;
    }

    /// Checks and limits a command before it is sent. Roll rate and TCP speed are *limited* (clamped toward
    /// the previous command); leaving the workspace, exceeding the roll limit or a non-finite command faults.
    /// Returns the pose to send.
    pub fn check_command(&mut self, target: &Pose) -> Result<Pose, Fault> {
        if let Some(f) = self.latched {
            return Err(f);
        }
        match self.command_fault(target) {
            Err(f) => {
                self.latch(f);
                Err(f)
            }
            Ok(p) => {
                self.last_command = Some(p);
                Ok(p)
            }
        }
    }

    fn command_fault(&self, target: &Pose) -> Result<Pose, Fault> {
        if !target.is_finite() {
            return Err(Fault::NonFinite { sensor: Source::Command });
        }
        let dt = self.period as f64 * 1e-9;
        let mut out = *target;
        if let Some(prev) = self.last_command {
            // TCP speed limit: clamp the step length.
            let step = out.position - prev.position;
            let max_step = self.cfg.max_tcp_speed_m_s * dt;
            let n = step.norm();
            if n > max_step {
                out.position = prev.position + step * (max_step / n);
            }
            // Roll-rate limit: slerp toward the target by at most max_rate * dt.
            let rel = prev.orientation.inverse() * out.orientation;
            let max_angle = self.cfg.max_roll_rate_rad_s * dt;
            if rel.angle() > max_angle {
                out.orientation = prev.orientation.slerp(&out.orientation, max_angle / rel.angle());
            }
        }
        let roll = self.roll_of(&out.orientation);
        if roll.abs() > self.cfg.max_roll_rad {
            return Err(Fault::RollLimit { roll_rad: roll, limit_rad: self.cfg.max_roll_rad });
        }
        for axis in 0..3 {
            let v = out.position[axis];
            if v < self.cfg.workspace_min_m[axis] || v > self.cfg.workspace_max_m[axis] {
                return Err(Fault::Workspace { axis, value: v });
            }
        }
        Ok(out)
    }

    /// After a fault: the next retract target (straight up at bounded speed, roll eased back toward nominal),
    /// or `None` when the retract is complete or there is no trustworthy pose to build it from — then the
    /// caller must hold still or trigger a protective stop.
    pub fn retract_target(&mut self) -> Option<Pose> {
        self.latched?;
        let from = self.retract_from?;
        let dt = self.period as f64 * 1e-9;
        self.retract_elapsed_s += dt;
        let lift = (self.cfg.retract_speed_m_s * self.retract_elapsed_s).min(self.cfg.retract_distance_m);
        if lift >= self.cfg.retract_distance_m
            && self.retract_elapsed_s * self.cfg.retract_speed_m_s > lift + 1e-9
        {
            return None;
        }
        let t = (lift / self.cfg.retract_distance_m).clamp(0.0, 1.0);
        let orientation = from.orientation.slerp(&self.nominal, t);
        Some(Pose::new(from.position + Vector3::new(0.0, 0.0, lift), orientation))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: Nanos = 2_000_000;

    fn obs(now: Nanos) -> Observation {
        Observation {
            now,
            tcp: Pose::new(Vector3::new(0.3, 0.0, 0.1), UnitQuaternion::identity()),
            arm_stamp: now,
            safety_mode: SafetyMode::Normal,
            force_n: 5.0,
            force_stamp: now,
            pad_stamp: Some(now),
        }
    }

    fn envelope() -> SafetyEnvelope {
        SafetyEnvelope::new(SafetyConfig::default(), PERIOD, UnitQuaternion::identity()).unwrap()
    }

    #[test]
    fn good_observation_passes_and_bad_ones_latch() {
        let mut e = envelope();
        assert!(e.check_observation(&obs(PERIOD * 10)).is_ok());
        let mut o = obs(PERIOD * 11);
        o.force_n = f64::NAN;
        assert_eq!(e.check_observation(&o), Err(Fault::NonFinite { sensor: Source::ForceCell }));
        // Latched: even a good sample is refused now.
        assert!(e.check_observation(&obs(PERIOD * 12)).is_err());
    }

    #[test]
    fn staleness_is_counted_in_cycles() {
        let mut e = envelope();
        let mut o = obs(PERIOD * 100);
        o.force_stamp = PERIOD * 97; // 3 cycles: allowed
        assert!(e.check_observation(&o).is_ok());
        o.force_stamp = PERIOD * 96; // 4 cycles: stale
        assert_eq!(
            e.check_observation(&o),
            Err(Fault::Stale { sensor: Source::ForceCell, age_cycles: 4, limit: 3 })
        );
    }

    #[test]
    fn arm_fsr_and_pad_staleness_have_their_own_limits() {
        let cfg = SafetyConfig {
            max_arm_staleness_cycles: 5,
            max_fsr_staleness_cycles: 2,
            max_pad_staleness_cycles: 9,
            ..SafetyConfig::default()
        };
        let env = || SafetyEnvelope::new(cfg.clone(), PERIOD, UnitQuaternion::identity()).unwrap();
        // Each device at its own limit passes; one cycle more faults naming that device and its limit.
        let mut o = obs(PERIOD * 100);
        o.arm_stamp = PERIOD * 95;
        o.force_stamp = PERIOD * 98;
        o.pad_stamp = Some(PERIOD * 91);
        assert!(env().check_observation(&o).is_ok());
        let mut a = o;
        a.arm_stamp = PERIOD * 94;
        assert_eq!(
            env().check_observation(&a),
            Err(Fault::Stale { sensor: Source::Arm, age_cycles: 6, limit: 5 })
        );
        let mut f = o;
        f.force_stamp = PERIOD * 97;
        assert_eq!(
            env().check_observation(&f),
            Err(Fault::Stale { sensor: Source::ForceCell, age_cycles: 3, limit: 2 })
        );
        let mut p = o;
        p.pad_stamp = Some(PERIOD * 90);
        assert_eq!(
            env().check_observation(&p),
            Err(Fault::Stale { sensor: Source::Pad, age_cycles: 10, limit: 9 })
        );
        // Defaults: 3 cycles for the arm and the FSR alike.
        let d = SafetyConfig::default();
        assert_eq!((d.max_arm_staleness_cycles, d.max_fsr_staleness_cycles), (3, 3));
        let zero = SafetyConfig { max_fsr_staleness_cycles: 0, ..SafetyConfig::default() };
        assert_eq!(zero.validate(), Err(SafetyConfigError::ZeroCount { field: "max_fsr_staleness_cycles" }));
    }

    #[test]
    fn force_limit_and_robot_safety() {
        let mut e = envelope();
        let mut o = obs(PERIOD);
        o.force_n = 25.5;
        assert!(matches!(e.check_observation(&o), Err(Fault::ForceLimit { .. })));
        let mut e = envelope();
        let mut o = obs(PERIOD);
        o.safety_mode = SafetyMode::ProtectiveStop;
        assert_eq!(e.check_observation(&o), Err(Fault::RobotSafety { mode: SafetyMode::ProtectiveStop }));
    }

    #[test]
    fn command_speed_and_roll_rate_are_limited() {
        let mut e = envelope();
        let p0 = Pose::new(Vector3::new(0.3, 0.0, 0.1), UnitQuaternion::identity());
        e.check_command(&p0).unwrap();
        let far = Pose::new(Vector3::new(0.4, 0.0, 0.1), UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0));
        let sent = e.check_command(&far).unwrap();
        let step = (sent.position - p0.position).norm();
        assert!((step - 0.25 * 0.002).abs() < 1e-12, "step {step}");
        let angle = (p0.orientation.inverse() * sent.orientation).angle();
        assert!((angle - 1.5 * 0.002).abs() < 1e-9, "angle {angle}");
    }

    #[test]
    fn roll_limit_and_workspace_fault() {
        let mut e = envelope();
        let p = Pose::new(Vector3::new(0.3, 0.0, 0.1), UnitQuaternion::from_euler_angles(0.0, 0.7, 0.0));
        assert!(matches!(e.check_command(&p), Err(Fault::RollLimit { .. })));
        let mut e = envelope();
        let p = Pose::new(Vector3::new(0.3, 0.0, 1.5), UnitQuaternion::identity());
        assert!(matches!(e.check_command(&p), Err(Fault::Workspace { axis: 2, .. })));
        let mut e = envelope();
        let p = Pose::new(Vector3::new(f64::NAN, 0.0, 0.1), UnitQuaternion::identity());
        assert_eq!(e.check_command(&p), Err(Fault::NonFinite { sensor: Source::Command }));
    }

    #[test]
    fn retract_rises_at_bounded_speed_from_the_last_good_pose_then_ends() {
        let mut e = envelope();
        e.check_observation(&obs(PERIOD)).unwrap();
        e.latch(Fault::Aborted);
        let mut last_z = 0.1;
        let mut n = 0;
        while let Some(p) = e.retract_target() {
            let dz = p.position.z - last_z;
            assert!((0.0..=0.05 * 0.002 + 1e-12).contains(&dz), "dz {dz}");
            last_z = p.position.z;
            n += 1;
            assert!(n < 10_000, "retract never ends");
        }
        assert!((last_z - 0.15).abs() < 1e-9, "retract ended at {last_z}");
        // 0.05 m at 0.05 m/s = 1 s = 500 cycles.
        assert!((499..=501).contains(&n), "{n} cycles");
    }

    #[test]
    fn no_retract_without_a_trusted_pose() {
        let mut e = envelope();
        let mut o = obs(PERIOD);
        o.tcp.position.x = f64::INFINITY;
        assert!(e.check_observation(&o).is_err());
        assert!(e.retract_target().is_none());
    }

    #[test]
    fn saturation_and_mismatch_monitors() {
        let mut e = envelope();
        for _ in 0..250 {
            e.note_saturation(true).unwrap();
        }
        assert_eq!(e.note_saturation(true), Err(Fault::Saturated { cycles: 251 }));
        let mut e = envelope();
        for _ in 0..249 {
            e.note_prediction_error(10.0).unwrap();
        }
        assert!(matches!(e.note_prediction_error(10.0), Err(Fault::ModelMismatch { .. })));
        let mut e = envelope();
        for _ in 0..1000 {
            e.note_prediction_error(1.0).unwrap();
        }
    }

    #[test]
    fn invalid_config_is_refused_with_the_field() {
        let cfg = SafetyConfig { max_force_n: -1.0, ..SafetyConfig::default() };
        assert_eq!(cfg.validate(), Err(SafetyConfigError::NotPositive { field: "max_force_n", value: -1.0 }));
        let cfg = SafetyConfig { workspace_min_m: [0.0, 0.0, 1.0], ..SafetyConfig::default() };
        assert!(matches!(cfg.validate(), Err(SafetyConfigError::EmptyWorkspace { axis: 2, .. })));
    }
}
