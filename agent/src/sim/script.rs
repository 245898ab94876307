//! A scripted zigzag swab for tests and benchmarks: approach and press to a fixed interference at a fixed
//! roll, boustrophedon legs along base y stepping in x over the 10 cm site, lift off. Not a controller and
//! not the planner (that is `swab_common::plan`): an open-loop trajectory that exercises the physics.

use super::cell::SimCell;
use super::tool::ToolGeometry;
use crate::hal::{
    secs_to_nanos, Arm, ArmError, ArmState, Clock, ForceCell, ForceSample, PadFrame, Pose, PressurePad,
};

/// Parameters of the scripted zigzag.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct ZigzagScript {
    /// Pad origin (outer corner of cell (0, 0)), base x, y, metres.
    pub origin: [f64; 2],
    pub legs: usize,
    /// Length of each leg (along y), metres, centred on the site.
    pub leg_length_m: f64,
    /// Distance between legs (along x), metres.
    pub leg_spacing_m: f64,
    /// Stroke speed, m/s.
    pub speed_m_per_s: f64,
    /// Interference of the rigid tool with the surface while swabbing, metres.
    pub interference_m: f64,
    /// Roll while swabbing, radians.
    pub roll_rad: f64,
    /// Face centre (x, y) at the start, metres (default: the site centre, under the default home pose).
    pub start: [f64; 2],
    /// Clearance above the surface at the start and end, metres (default home: 3 cm).
    pub clearance_m: f64,
    /// Duration of the press-down and of the lift-off, seconds.
    pub press_s: f64,
    waypoints: Vec<[f64; 2]>,
    cumulative: Vec<f64>,
}

impl ZigzagScript {
    /// The default full-site zigzag: 9 legs of 75 mm, 7.5 mm apart, at 8 mm/s, 28 mm interference
    /// (about 9 N at defaults), 2 s press and lift: about 95 s in all.
    pub fn full_site(origin: [f64; 2]) -> Self {
        Self::new(origin, 9, 0.075, 0.0075, 0.008, 0.028, 0.0)
    }

    pub fn new(
        origin: [f64; 2],
        legs: usize,
        leg_length_m: f64,
        leg_spacing_m: f64,
        speed_m_per_s: f64,
        interference_m: f64,
        roll_rad: f64,
    ) -> Self {
        let legs = legs.max(1);
        let cx = origin[0] + 0.05 - 0.5 * leg_spacing_m * (legs - 1) as f64;
        let y0 = origin[1] + 0.05 - 0.5 * leg_length_m;
        let mut waypoints = Vec::with_capacity(2 * legs);
        for i in 0..legs {
            let x = cx + i as f64 * leg_spacing_m;
            let (a, b) = if i % 2 == 0 { (y0, y0 + leg_length_m) } else { (y0 + leg_length_m, y0) };
            waypoints.push([x, a]);
            waypoints.push([x, b]);
        }
        let mut cumulative = Vec::with_capacity(waypoints.len());
        let mut s = 0.0;
        for (i, w) in waypoints.iter().enumerate() {
            if i > 0 {
                let p = waypoints[i - 1];
                s += (w[0] - p[0]).hypot(w[1] - p[1]);
            }
            cumulative.push(s);
        }
        Self {
            origin,
            legs,
            leg_length_m,
            leg_spacing_m,
            speed_m_per_s,
            interference_m,
            roll_rad,
            start: [origin[0] + 0.05, origin[1] + 0.05],
            clearance_m: 0.03,
            press_s: 2.0,
            waypoints,
            cumulative,
        }
    }

    /// Total duration, seconds.
    pub fn duration_s(&self) -> f64 {
        2.0 * self.press_s + self.cumulative.last().copied().unwrap_or(0.0) / self.speed_m_per_s
    }

    /// Face centre (x, y) and interference at time `t` seconds.
    pub fn face_at(&self, t: f64) -> ([f64; 2], f64) {
        let path_len = self.cumulative.last().copied().unwrap_or(0.0);
        let stroke_s = path_len / self.speed_m_per_s;
        let smooth = |u: f64| {
            let u = u.clamp(0.0, 1.0);
            u * u * (3.0 - 2.0 * u)
        };
        let depth = |u: f64| -self.clearance_m + (self.interference_m + self.clearance_m) * smooth(u);
        if t < self.press_s {
            // Approach: glide from the start to the first waypoint while pressing down.
            let u = smooth(t / self.press_s);
            let (a, b) = (self.start, self.waypoints[0]);
            return ([a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])], depth(t / self.press_s));
        }
        let ts = t - self.press_s;
        if ts >= stroke_s {
            let last = *self.waypoints.last().unwrap_or(&self.waypoints[0]);
            return (last, depth(1.0 - (ts - stroke_s) / self.press_s));
        }
        let s = ts * self.speed_m_per_s;
        let i = self.cumulative.partition_point(|&c| c <= s).clamp(1, self.waypoints.len() - 1);
        let (a, b) = (self.waypoints[i - 1], self.waypoints[i]);
        let seg = self.cumulative[i] - self.cumulative[i - 1];
        let u = if seg > 0.0 { (s - self.cumulative[i - 1]) / seg } else { 0.0 };
        ([a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])], self.interference_m)
    }

    /// The TCP target at time `t`.
    pub fn target_at(&self, geometry: &ToolGeometry, t: f64) -> Pose {
        let (xy, d) = self.face_at(t);
        geometry.tcp_pose_for_sponge(xy, d, self.roll_rad)
    }
}

/// What one control tick of [`drive`] saw.
#[derive(Debug, Clone, Copy)]
pub struct TickReadings<'a> {
    pub t_s: f64,
    pub arm: &'a Result<ArmState, ArmError>,
    pub force: &'a Result<ForceSample, crate::hal::SensorError>,
    pub pad: &'a Result<PadFrame, crate::hal::SensorError>,
    pub servo: &'a Result<(), ArmError>,
}

/// Runs `script` on `cell` for `duration_s` at the control rate, the way a loop would: sleep to the tick,
/// read arm, FSR and pad, servo the scripted target; `observe` sees each tick's readings and the cell.
pub fn drive(
    cell: &mut SimCell,
    script: &ZigzagScript,
    duration_s: f64,
    mut observe: impl FnMut(&SimCell, &TickReadings<'_>),
) {
    let period = cell.config().control_period_s;
    let geometry = *cell.geometry();
    let ticks = (duration_s / period).round() as u64;
    let start = cell.now();
    for k in 1..=ticks {
        cell.sleep_until(start + secs_to_nanos(k as f64 * period));
        let t_s = k as f64 * period;
        let arm = cell.read_state();
        let force = cell.read_force();
        let pad = cell.read_frame();
        let servo = cell.servo(&script.target_at(&geometry, t_s));
        observe(cell, &TickReadings { t_s, arm: &arm, force: &force, pad: &pad, servo: &servo });
    }
}
