//! The UR5e-like TCP servo: second-order tracking of the servo target with finite bandwidth, a latency of
//! whole control cycles, protective-stop deceleration, and a placeholder joint mapping.

use nalgebra::{UnitQuaternion, Vector3};

use super::config::ArmConfig;
use crate::hal::Pose;

/// Pending servo targets kept (older ones are superseded anyway).
const PENDING: usize = 16;
/// Time constant of the deceleration after a protective stop, seconds (UR stop category 2: ~0.1 s to rest).
const STOP_TAU_S: f64 = 0.02;

/// UR5e link lengths used by the placeholder joint mapping, metres (UR DH parameters).
const D1: f64 = 0.1625;
const A2: f64 = 0.425;
const A3: f64 = 0.3922;
const D6: f64 = 0.0996;

#[derive(Debug, Clone)]
pub struct ArmModel {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub orientation: UnitQuaternion<f64>,
    pub angular_velocity: Vector3<f64>,
    pub reference: Pose,
    pub stopped: bool,
    omega_p: f64,
    omega_r: f64,
    zeta: f64,
    /// FIFO of (due tick, target) in issue order; `len` valid from `head`.
    pending: [(u64, Pose); PENDING],
    head: usize,
    len: usize,
}

impl ArmModel {
    pub fn new(c: &ArmConfig, start: Pose) -> Self {
        let tau = 2.0 * std::f64::consts::PI;
        Self {
            position: start.position,
            velocity: Vector3::zeros(),
            orientation: start.orientation,
            angular_velocity: Vector3::zeros(),
            reference: start,
            stopped: false,
            omega_p: tau * c.position_bandwidth_hz,
            omega_r: tau * c.orientation_bandwidth_hz,
            zeta: c.damping_ratio,
            pending: [(0, start); PENDING],
            head: 0,
            len: 0,
        }
    }

    pub fn pose(&self) -> Pose {
        Pose::new(self.position, self.orientation)
    }

    /// Queues a target that becomes the reference at tick `due`; the oldest is dropped when full.
    pub fn push_target(&mut self, due: u64, target: Pose) {
        if self.len == PENDING {
            self.head = (self.head + 1) % PENDING;
            self.len -= 1;
        }
        self.pending[(self.head + self.len) % PENDING] = (due, target);
        self.len += 1;
    }

    /// At control tick `tick`: the newest due target becomes the reference, and every older one is dropped
    /// (a target is never queued behind an older one, even when jitter reorders due times).
    pub fn take_due(&mut self, tick: u64) {
        for back in (0..self.len).rev() {
            let (due, pose) = self.pending[(self.head + back) % PENDING];
            if due <= tick {
                if !self.stopped {
                    self.reference = pose;
                }
                self.head = (self.head + back + 1) % PENDING;
                self.len -= back + 1;
                return;
            }
        }
    }

    /// Latches the stop: the reference freezes and the arm decelerates.
    pub fn stop(&mut self) {
        self.stopped = true;
        self.len = 0;
        self.reference = self.pose();
    }

    /// Advances by `h` seconds (semi-implicit Euler; validated omega h <= 0.3).
    pub fn step(&mut self, h: f64) {
        if self.stopped {
            let decay = (-h / STOP_TAU_S).exp();
            self.velocity *= decay;
            self.angular_velocity *= decay;
        } else {
            let (wp, wr, z) = (self.omega_p, self.omega_r, self.zeta);
            let acc = wp * wp * (self.reference.position - self.position) - 2.0 * z * wp * self.velocity;
            self.velocity += h * acc;
            // Orientation error as a base-frame rotation vector: q_ref q^-1.
            let err = (self.reference.orientation * self.orientation.inverse()).scaled_axis();
            let alpha = wr * wr * err - 2.0 * z * wr * self.angular_velocity;
            self.angular_velocity += h * alpha;
        }
        self.position += h * self.velocity;
        self.orientation = UnitQuaternion::from_scaled_axis(self.angular_velocity * h) * self.orientation;
    }

    /// Joint angles for the current pose. Placeholder mapping, not UR's analytic IK: base from the TCP's
    /// azimuth, shoulder and elbow from an elbow-up planar 2R solution with UR5e link lengths to the
    /// wrist point above the flange, wrist 1 keeping the flange's tilt, wrist 2 and 3 from the tool's
    /// tilt and yaw. Plausible telemetry; no controller uses it.
    pub fn joints(&self) -> [f64; 6] {
        let p = self.position;
        let q1 = p.y.atan2(p.x);
        let r = p.x.hypot(p.y);
        let z = p.z + D6 - D1;
        let cos3 = ((r * r + z * z - A2 * A2 - A3 * A3) / (2.0 * A2 * A3)).clamp(-1.0, 1.0);
        let q3 = cos3.acos();
        let q2 = -(z.atan2(r) + (A3 * q3.sin()).atan2(A2 + A3 * cos3));
        let (roll, pitch, yaw) = self.orientation.euler_angles();
        let q4 = -std::f64::consts::FRAC_PI_2 - q2 - q3 + (roll - std::f64::consts::PI).sin().asin();
        let q5 = -std::f64::consts::FRAC_PI_2 + pitch;
        let q6 = yaw - q1;
        [q1, q2, q3, q4, q5, q6]
    }
}
