//! Jerk-limited motion along a path segment's arc length.
//!
//! A speed change v0 -> v1 is the symmetric jerk-limited S-curve (Biagiotti & Melchiorri,
//! "Trajectory Planning for Automatic Machines and Robots", 2008, sec. 3.4): jerk +-j_max, acceleration
//! capped at a_max, so its distance is exactly (v0 + v1) / 2 times its duration. A line segment is
//! change(v_in -> v_peak), cruise at v_peak, change(v_peak -> v_out), with v_peak the largest speed
//! <= v_max that fits the segment's length.

use serde::{Deserialize, Serialize};

/// One jerk-limited speed change.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SpeedChange {
    pub v0: f64,
    pub v1: f64,
    /// Signed peak acceleration.
    pub a_peak: f64,
    /// Duration of each jerk phase.
    pub t_jerk: f64,
    /// Duration of the constant-acceleration phase.
    pub t_const: f64,
    pub jerk: f64,
}

impl SpeedChange {
    pub fn new(v0: f64, v1: f64, a_max: f64, j_max: f64) -> Self {
        let dv = v1 - v0;
        if dv == 0.0 {
            return Self { v0, v1, a_peak: 0.0, t_jerk: 0.0, t_const: 0.0, jerk: j_max };
        }
        let a = a_max.min((dv.abs() * j_max).sqrt());
        let t_jerk = a / j_max;
        let t_const = (dv.abs() / a - t_jerk).max(0.0);
        Self { v0, v1, a_peak: a * dv.signum(), t_jerk, t_const, jerk: j_max }
    }

    pub fn duration(&self) -> f64 {
        2.0 * self.t_jerk + self.t_const
    }

    /// Distance covered: (v0 + v1) / 2 x duration, by the profile's symmetry.
    pub fn distance(&self) -> f64 {
        0.5 * (self.v0 + self.v1) * self.duration()
    }

    /// (distance, speed) at time `t` in [0, duration].
    pub fn eval(&self, t: f64) -> (f64, f64) {
        let t = t.clamp(0.0, self.duration());
        let (a, tj, tc) = (self.a_peak, self.t_jerk, self.t_const);
        let j = self.jerk * a.signum();
        if t <= tj {
            return (self.v0 * t + j * t * t * t / 6.0, self.v0 + j * t * t / 2.0);
        }
        let (s1, v1) = (self.v0 * tj + j * tj * tj * tj / 6.0, self.v0 + j * tj * tj / 2.0);
        if t <= tj + tc {
            let u = t - tj;
            return (s1 + v1 * u + a * u * u / 2.0, v1 + a * u);
        }
        let (s2, v2) = (s1 + v1 * tc + a * tc * tc / 2.0, v1 + a * tc);
        let u = t - tj - tc;
        (s2 + v2 * u + a * u * u / 2.0 - j * u * u * u / 6.0, v2 + a * u - j * u * u / 2.0)
    }
}

/// Speed along one segment: change up, cruise, change down.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentProfile {
    pub up: SpeedChange,
    pub v_peak: f64,
    pub t_cruise: f64,
    pub down: SpeedChange,
    pub length: f64,
}

impl SegmentProfile {
    /// Constant speed `v > 0` over `length`.
    pub fn constant(length: f64, v: f64) -> Self {
        let hold = SpeedChange::new(v, v, 1.0, 1.0);
        Self { up: hold, v_peak: v, t_cruise: length / v, down: hold, length }
    }

    /// The fastest profile over `length` from `v_in` to `v_out` under (v_max, a_max, j_max), or
    /// `None` when even the direct change v_in -> v_out does not fit.
    pub fn fit(length: f64, v_in: f64, v_out: f64, v_max: f64, a_max: f64, j_max: f64) -> Option<Self> {
        let need = |vp: f64| {
            SpeedChange::new(v_in, vp, a_max, j_max).distance()
                + SpeedChange::new(vp, v_out, a_max, j_max).distance()
        };
        let floor = v_in.max(v_out);
        if need(floor) > length * (1.0 + 1e-12) + 1e-15 {
            return None;
        }
        let v_peak = if need(v_max) <= length {
            v_max
        } else {
            // The distance grows monotonically with the peak speed: bisect.
            let (mut lo, mut hi) = (floor, v_max);
            for _ in 0..100 {
                let mid = 0.5 * (lo + hi);
                if need(mid) <= length {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            lo
        };
        let up = SpeedChange::new(v_in, v_peak, a_max, j_max);
        let down = SpeedChange::new(v_peak, v_out, a_max, j_max);
        let rest = (length - up.distance() - down.distance()).max(0.0);
        let t_cruise = if v_peak > 0.0 { rest / v_peak } else { 0.0 };
        Some(Self { up, v_peak, t_cruise, down, length })
    }

    pub fn duration(&self) -> f64 {
        self.up.duration() + self.t_cruise + self.down.duration()
    }

    /// (distance along the segment, speed) at local time `t`.
    pub fn eval(&self, t: f64) -> (f64, f64) {
        let t_up = self.up.duration();
        if t <= t_up {
            return self.up.eval(t);
        }
        let s_up = self.up.distance();
        if t <= t_up + self.t_cruise {
            return (s_up + self.v_peak * (t - t_up), self.v_peak);
        }
        let (s, v) = self.down.eval(t - t_up - self.t_cruise);
        ((s_up + self.v_peak * self.t_cruise + s).min(self.length), v)
    }
}
