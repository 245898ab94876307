//! Zigzag (boustrophedon) sampling plans over a rectangular site, sampled at the control rate.
//!
//! Geometry. The site is a `width x height` rectangle (default 10 cm x 10 cm) whose corner sits at
//! `site_origin` in the cell's work frame; set-points are in the *site* frame (origin at that corner,
//! axes parallel to the cell's x and y), see [`SetPoint::cell_xy`]. The sponge presses a
//! `sponge_width` (across the stroke) x `sponge_length` (along it) patch. Its centre runs straight
//! strokes from `sponge_length / 2` to `L - sponge_length / 2`, so each stroke covers the site's full
//! length, at stroke lines `sponge_width / 2 + k * spacing` across; the requested spacing is shrunk
//! to fit the site evenly, never widened. Turns are quarter arcs of `turn_radius`, joined by a
//! straight leg across: they sit beyond the stroke ends by `turn_radius` so the straight strokes still
//! reach the site edge (the sponge overhangs the site by `turn_radius` there; it must be reachable).
//! The tool keeps its yaw during a pass (it translates through turns); an optional second pass runs
//! perpendicular, starting at the site corner nearest to where the first ended, after a transition
//! leg that moves and turns the sponge by 90 degrees together.
//!
//! Timing. Along each segment the speed follows a jerk-limited profile ([`SegmentProfile`]): at rest at the
//! start and end, at `v_turn = min(max_speed, sqrt(max_accel * turn_radius))` through the arcs (so the
//! centripetal acceleration stays under max_accel), and at rest at sharp corners (turn_radius = 0).
//! Departure: the tangential jerk is limited; the curvature step at an arc's ends is not (clothoids
//! would limit the lateral jerk too; at swabbing speeds v_turn^2 / r is small).
//!
//! Plans serialise as their [`ZigzagSpec`]; deserialising validates and rebuilds them.

mod profile;

pub use profile::{SegmentProfile, SpeedChange};
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};

/// Errors of plan construction and validation; each names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("`{field}` is not finite ({value})")]
    NonFinite { field: &'static str, value: f64 },
    #[error("`{field}` must be > 0 (got {value})")]
    NonPositive { field: &'static str, value: f64 },
    #[error("`{field}` must be >= 0 (got {value})")]
    Negative { field: &'static str, value: f64 },
    #[error("`spacing.overlap` must be in [0, 1) (got {overlap}); a negative overlap leaves gaps")]
    OverlapOutOfRange { overlap: f64 },
    #[error("stroke spacing {spacing} m is wider than the sponge ({sponge_width} m): it would leave gaps")]
    SpacingWiderThanSponge { spacing: f64, sponge_width: f64 },
    #[error("`{field}` = {sponge} m does not fit in the site's {site} m (a stroke needs a length > 0)")]
    SpongeLargerThanSite { field: &'static str, sponge: f64, site: f64 },
    #[error("`turn_radius` = {turn_radius} m exceeds half the stroke spacing ({max} m)")]
    TurnRadiusTooLarge { turn_radius: f64, max: f64 },
    #[error("the site (with turn overhang) reaches {side} = {value} m, outside the cell's reachable box ({limit} m)")]
    OutsideReachable { side: &'static str, value: f64, limit: f64 },
    #[error("reachable box `{field}` is empty or inverted")]
    EmptyReachableBox { field: &'static str },
    #[error("sample period dt = {dt} s must be finite and > 0")]
    InvalidSamplePeriod { dt: f64 },
}

/// Which site corner the first stroke starts at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Corner {
    XMinYMin,
    XMaxYMin,
    XMinYMax,
    XMaxYMax,
}

/// The axis the strokes run along.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Axis {
    X,
    Y,
}

impl Axis {
    fn other(self) -> Axis {
        match self {
            Axis::X => Axis::Y,
            Axis::Y => Axis::X,
        }
    }
    /// The footprint yaw of a pass along this axis.
    fn yaw(self) -> f64 {
        match self {
            Axis::X => 0.0,
            Axis::Y => FRAC_PI_2,
        }
    }
}

/// How far apart the strokes are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Spacing {
    /// spacing = sponge_width x (1 - overlap), overlap in [0, 1).
    Overlap(f64),
    /// An explicit spacing (m), no wider than the sponge.
    Explicit(f64),
}

/// An axis-aligned box in the cell's work frame (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ReachBox {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

/// Everything a zigzag plan is made from; the coordinator ships this.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct ZigzagSpec {
    /// The site's corner in the cell's work frame (m).
    pub site_origin: [f64; 2],
    /// Site extent along x (m). Default 0.1.
    pub width: f64,
    /// Site extent along y (m). Default 0.1.
    pub height: f64,
    /// What the arm can reach, in the cell's work frame.
    pub reachable: ReachBox,
    /// Pressed sponge extent across the stroke (m). Default 0.025.
    pub sponge_width: f64,
    /// Pressed sponge extent along the stroke (m). Default 0.025.
    pub sponge_length: f64,
    /// Default 20 % overlap.
    pub spacing: Spacing,
    pub start_corner: Corner,
    pub stroke_axis: Axis,
    /// A second pass perpendicular to the first. Default true.
    pub second_pass: bool,
    /// Radius of the rounded turns (m), 0 for sharp stops. Default 5 mm.
    pub turn_radius: f64,
    /// m/s, default 0.01: a two-pass 10 cm site then takes about 97 s (the paper reports 95 s).
    pub max_speed: f64,
    /// m/s^2, default 0.05.
    pub max_accel: f64,
    /// m/s^3, default 0.5.
    pub max_jerk: f64,
    /// Set-point rate (Hz), default 500 (UR RTDE).
    pub control_rate_hz: f64,
}

impl Default for ZigzagSpec {
    fn default() -> Self {
        Self {
            site_origin: [0.35, -0.05],
            width: 0.1,
            height: 0.1,
            reachable: ReachBox { x_min: -0.85, x_max: 0.85, y_min: -0.85, y_max: 0.85 },
            sponge_width: 0.025,
            sponge_length: 0.025,
            spacing: Spacing::Overlap(0.2),
            start_corner: Corner::XMinYMin,
            stroke_axis: Axis::X,
            second_pass: true,
            turn_radius: 0.005,
            max_speed: 0.01,
            max_accel: 0.05,
            max_jerk: 0.5,
            control_rate_hz: 500.0,
        }
    }
}

impl ZigzagSpec {
    /// Strokes along the site's y axis, across the handle, one pass: the tool is always *pulled*.
    ///
    /// Why not [`ZigzagSpec::default`] (strokes along x plus a perpendicular second pass): the handle leaves
    /// the TCP along base -x, so strokes along x alternate between pulling and pushing the raked handle, and a
    /// pushing stroke at 10 N buckles an elastic handle. People swab by pulling; so does this plan.
    pub fn pulling() -> Self {
        Self { stroke_axis: Axis::Y, second_pass: false, ..Self::default() }
    }
}

/// What a piece of the path is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LegKind {
    /// A straight stroke, numbered within its pass.
    Stroke(usize),
    /// A turn (arc or across leg) after stroke k of the pass.
    Turn(usize),
    /// Between the first and the second pass.
    Transition,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Geometry {
    Line { from: [f64; 2], to: [f64; 2], yaw_from: f64, yaw_to: f64 },
    Arc { centre: [f64; 2], radius: f64, start_angle: f64, sweep: f64, yaw: f64 },
}

/// One timed piece of the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    geometry: Geometry,
    /// What this piece is for.
    pub kind: LegKind,
    /// 0 or 1.
    pub pass: u8,
    /// Start time (s).
    pub t0: f64,
    pub profile: SegmentProfile,
}

/// A timed set-point, in the site frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetPoint {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    /// Footprint heading (rad): 0 for strokes along x, pi/2 along y.
    pub yaw: f64,
    pub vx: f64,
    pub vy: f64,
    pub speed: f64,
    /// Index of the segment in the plan.
    pub leg: usize,
    /// The stroke index within the pass, when on a stroke.
    pub stroke: Option<usize>,
    pub pass: u8,
    pub in_turn: bool,
}

impl SetPoint {
    /// The set-point's position in the cell's work frame.
    pub fn cell_xy(&self, plan: &ZigzagPlan) -> [f64; 2] {
        [plan.spec.site_origin[0] + self.x, plan.spec.site_origin[1] + self.y]
    }
}

/// A validated, timed zigzag plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ZigzagSpec", into = "ZigzagSpec")]
pub struct ZigzagPlan {
    spec: ZigzagSpec,
    spacing: f64,
    strokes_per_pass: [usize; 2],
    segments: Vec<Segment>,
    duration: f64,
}

impl From<ZigzagPlan> for ZigzagSpec {
    fn from(p: ZigzagPlan) -> Self {
        p.spec
    }
}

impl TryFrom<ZigzagSpec> for ZigzagPlan {
    type Error = PlanError;
    fn try_from(spec: ZigzagSpec) -> Result<Self, PlanError> {
        ZigzagPlan::new(spec)
    }
}

fn finite(field: &'static str, v: f64) -> Result<f64, PlanError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(PlanError::NonFinite { field, value: v })
    }
}

fn positive(field: &'static str, v: f64) -> Result<f64, PlanError> {
    if finite(field, v)? > 0.0 {
        Ok(v)
    } else {
        Err(PlanError::NonPositive { field, value: v })
    }
}

/// Stroke lines of one pass in canonical (u along strokes, v across) coordinates.
struct PassLayout {
    u0: f64,
    u1: f64,
    lines: Vec<f64>,
}

fn layout(len_u: f64, len_v: f64, sponge_w: f64, sponge_l: f64, spacing: f64) -> PassLayout {
    let span = len_v - sponge_w;
    // Enough strokes that the actual spacing does not exceed the requested one (1e-9 absorbs
    // rounding of an exact fit, e.g. 75 mm / 18.75 mm).
    let gaps = (span / spacing - 1e-9).ceil().max(0.0) as usize;
    let step = if gaps == 0 { 0.0 } else { span / gaps as f64 };
    PassLayout {
        u0: sponge_l / 2.0,
        u1: len_u - sponge_l / 2.0,
        lines: (0..=gaps).map(|k| sponge_w / 2.0 + k as f64 * step).collect(),
    }
}

impl ZigzagPlan {
    /// Validates `spec` and builds the timed path.
    pub fn new(spec: ZigzagSpec) -> Result<Self, PlanError> {
        finite("site_origin.x", spec.site_origin[0])?;
        finite("site_origin.y", spec.site_origin[1])?;
        let r = &spec.reachable;
        for (f, v) in [
            ("reachable.x_min", r.x_min),
            ("reachable.x_max", r.x_max),
            ("reachable.y_min", r.y_min),
            ("reachable.y_max", r.y_max),
        ] {
            finite(f, v)?;
        }
        if r.x_min >= r.x_max {
            return Err(PlanError::EmptyReachableBox { field: "reachable.x_min/x_max" });
        }
        if r.y_min >= r.y_max {
            return Err(PlanError::EmptyReachableBox { field: "reachable.y_min/y_max" });
        }
        positive("width", spec.width)?;
        positive("height", spec.height)?;
        positive("sponge_width", spec.sponge_width)?;
        positive("sponge_length", spec.sponge_length)?;
        positive("max_speed", spec.max_speed)?;
        positive("max_accel", spec.max_accel)?;
        positive("max_jerk", spec.max_jerk)?;
        positive("control_rate_hz", spec.control_rate_hz)?;
        if finite("turn_radius", spec.turn_radius)? < 0.0 {
            return Err(PlanError::Negative { field: "turn_radius", value: spec.turn_radius });
        }
        let spacing = match spec.spacing {
            Spacing::Overlap(o) => {
                finite("spacing.overlap", o)?;
                if !(0.0..1.0).contains(&o) {
                    return Err(PlanError::OverlapOutOfRange { overlap: o });
                }
                spec.sponge_width * (1.0 - o)
            }
            Spacing::Explicit(s) => {
                positive("spacing.explicit", s)?;
                if s > spec.sponge_width {
                    return Err(PlanError::SpacingWiderThanSponge {
                        spacing: s,
                        sponge_width: spec.sponge_width,
                    });
                }
                s
            }
        };
        let axes = if spec.second_pass {
            vec![spec.stroke_axis, spec.stroke_axis.other()]
        } else {
            vec![spec.stroke_axis]
        };
        for &axis in &axes {
            let (len_u, len_v) = match axis {
                Axis::X => (spec.width, spec.height),
                Axis::Y => (spec.height, spec.width),
            };
            if spec.sponge_length >= len_u {
                return Err(PlanError::SpongeLargerThanSite {
                    field: "sponge_length",
                    sponge: spec.sponge_length,
                    site: len_u,
                });
            }
            if spec.sponge_width > len_v {
                return Err(PlanError::SpongeLargerThanSite {
                    field: "sponge_width",
                    sponge: spec.sponge_width,
                    site: len_v,
                });
            }
            let lay = layout(len_u, len_v, spec.sponge_width, spec.sponge_length, spacing);
            if lay.lines.len() > 1 {
                let actual = lay.lines[1] - lay.lines[0];
                if spec.turn_radius > actual / 2.0 + 1e-12 {
                    return Err(PlanError::TurnRadiusTooLarge {
                        turn_radius: spec.turn_radius,
                        max: actual / 2.0,
                    });
                }
            }
        }
        // Reach: the site plus the turn overhang along each stroke axis in use.
        let rho = spec.turn_radius;
        let over_x = if axes.contains(&Axis::X) { rho } else { 0.0 };
        let over_y = if axes.contains(&Axis::Y) { rho } else { 0.0 };
        let [ox, oy] = spec.site_origin;
        for (side, value, limit, outside) in [
            ("x_min", ox - over_x, r.x_min, ox - over_x < r.x_min),
            ("x_max", ox + spec.width + over_x, r.x_max, ox + spec.width + over_x > r.x_max),
            ("y_min", oy - over_y, r.y_min, oy - over_y < r.y_min),
            ("y_max", oy + spec.height + over_y, r.y_max, oy + spec.height + over_y > r.y_max),
        ] {
            if outside {
                return Err(PlanError::OutsideReachable { side, value, limit });
            }
        }
        Ok(Self::build(spec, spacing, &axes))
    }

    fn build(spec: ZigzagSpec, spacing: f64, axes: &[Axis]) -> Self {
        let (v_max, a_max, j_max) = (spec.max_speed, spec.max_accel, spec.max_jerk);
        let rho = spec.turn_radius;
        let mut segments: Vec<Segment> = Vec::new();
        let mut strokes_per_pass = [0usize; 2];
        let mut corner = spec.start_corner;
        let mut t = 0.0;
        let mut last_end: Option<([f64; 2], f64)> = None;
        for (pass, &axis) in axes.iter().enumerate() {
            let (len_u, len_v) = match axis {
                Axis::X => (spec.width, spec.height),
                Axis::Y => (spec.height, spec.width),
            };
            let lay = layout(len_u, len_v, spec.sponge_width, spec.sponge_length, spacing);
            strokes_per_pass[pass] = lay.lines.len();
            let stroke_len = lay.u1 - lay.u0;
            // Turn speed: centripetal limit, and no faster than the first stroke can reach from rest.
            let mut v_turn = if rho > 0.0 { v_max.min((a_max * rho).sqrt()) } else { 0.0 };
            if lay.lines.len() > 1 && v_turn > 0.0 {
                while SegmentProfile::fit(stroke_len, 0.0, v_turn, v_max, a_max, j_max).is_none() {
                    v_turn *= 0.9;
                }
            }
            // Canonical (u, v) -> site (x, y), mirrored so the pass starts at `corner`.
            let (flip_x, flip_y) = match corner {
                Corner::XMinYMin => (false, false),
                Corner::XMaxYMin => (true, false),
                Corner::XMinYMax => (false, true),
                Corner::XMaxYMax => (true, true),
            };
            let to_site = |u: f64, v: f64| -> [f64; 2] {
                let (x, y) = match axis {
                    Axis::X => (u, v),
                    Axis::Y => (v, u),
                };
                [if flip_x { spec.width - x } else { x }, if flip_y { spec.height - y } else { y }]
            };
            // Angles map under the same reflection and swap.
            let map_angle = |phi: f64| -> f64 {
                let (s, c) = phi.sin_cos();
                let (dx, dy) = match axis {
                    Axis::X => (c, s),
                    Axis::Y => (s, c),
                };
                let (dx, dy) = (if flip_x { -dx } else { dx }, if flip_y { -dy } else { dy });
                dy.atan2(dx)
            };
            let mirrored = flip_x ^ flip_y ^ (axis == Axis::Y);
            let yaw = axis.yaw();
            let start = to_site(lay.u0, lay.lines[0]);
            if let Some((from, yaw_from)) = last_end {
                // Transition: move and turn together; the sponge's far edge moves at most as fast
                // as the path speed (turn distance counted at half the sponge's larger side).
                let lever = spec.sponge_width.max(spec.sponge_length) / 2.0;
                let virtual_len = dist(from, start).max((yaw - yaw_from).abs() * lever);
                if virtual_len > 0.0 {
                    let profile = SegmentProfile::fit(virtual_len, 0.0, 0.0, v_max, a_max, j_max)
                        .expect("a rest-to-rest profile fits any positive length");
                    push(
                        &mut segments,
                        &mut t,
                        Geometry::Line { from, to: start, yaw_from, yaw_to: yaw },
                        LegKind::Transition,
                        pass as u8,
                        profile,
                    );
                }
            }
            let n = lay.lines.len();
            for (k, &v_k) in lay.lines.iter().enumerate() {
                let forward = k % 2 == 0;
                let (ua, ub) = if forward { (lay.u0, lay.u1) } else { (lay.u1, lay.u0) };
                let v_in = if k == 0 { 0.0 } else { v_turn };
                let v_out = if k + 1 == n { 0.0 } else { v_turn };
                let profile = SegmentProfile::fit(stroke_len, v_in, v_out, v_max, a_max, j_max)
                    .expect("v_turn was reduced until every stroke fits");
                let line = Geometry::Line {
                    from: to_site(ua, v_k),
                    to: to_site(ub, v_k),
                    yaw_from: yaw,
                    yaw_to: yaw,
                };
                push(&mut segments, &mut t, line, LegKind::Stroke(k), pass as u8, profile);
                if k + 1 == n {
                    last_end = Some((to_site(ub, v_k), yaw));
                    break;
                }
                let v_next = lay.lines[k + 1];
                let dir = if forward { 1.0 } else { -1.0 };
                let u_c = ub + dir * rho; // the across leg's u
                if rho > 0.0 {
                    // Quarter arc from heading +-u to heading +v, centre (ub, v_k + rho).
                    let (a0, sweep) =
                        if forward { (-FRAC_PI_2, FRAC_PI_2) } else { (-FRAC_PI_2, -FRAC_PI_2) };
                    push(
                        &mut segments,
                        &mut t,
                        arc(&map_angle, mirrored, to_site(ub, v_k + rho), rho, a0, sweep, yaw),
                        LegKind::Turn(k),
                        pass as u8,
                        SegmentProfile::constant(rho * FRAC_PI_2, v_turn),
                    );
                }
                let across = v_next - v_k - 2.0 * rho;
                if across > 1e-12 {
                    let line = Geometry::Line {
                        from: to_site(u_c, v_k + rho),
                        to: to_site(u_c, v_next - rho),
                        yaw_from: yaw,
                        yaw_to: yaw,
                    };
                    let profile = SegmentProfile::fit(across, v_turn, v_turn, v_max, a_max, j_max)
                        .expect("equal end speeds fit any length");
                    push(&mut segments, &mut t, line, LegKind::Turn(k), pass as u8, profile);
                }
                if rho > 0.0 {
                    // Quarter arc from heading +v to heading -+u, centre (ub, v_next - rho).
                    let (a0, sweep) = if forward { (0.0, FRAC_PI_2) } else { (PI, -FRAC_PI_2) };
                    push(
                        &mut segments,
                        &mut t,
                        arc(&map_angle, mirrored, to_site(ub, v_next - rho), rho, a0, sweep, yaw),
                        LegKind::Turn(k),
                        pass as u8,
                        SegmentProfile::constant(rho * FRAC_PI_2, v_turn),
                    );
                }
            }
            // The second pass starts at the site corner nearest to where this one ended.
            let (end, _) = last_end.expect("every pass has a stroke");
            corner = match (end[0] > spec.width / 2.0, end[1] > spec.height / 2.0) {
                (false, false) => Corner::XMinYMin,
                (true, false) => Corner::XMaxYMin,
                (false, true) => Corner::XMinYMax,
                (true, true) => Corner::XMaxYMax,
            };
        }
        Self { spec, spacing, strokes_per_pass, segments, duration: t }
    }

    pub fn spec(&self) -> &ZigzagSpec {
        &self.spec
    }
    /// The requested stroke spacing (m); the layout may use a slightly smaller one to fit evenly.
    pub fn spacing(&self) -> f64 {
        self.spacing
    }
    /// Strokes in the first and second pass (0 when there is none).
    pub fn strokes_per_pass(&self) -> [usize; 2] {
        self.strokes_per_pass
    }
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }
    /// Total duration (s).
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// The set-point at time `t` (clamped to [0, duration]).
    pub fn at(&self, t: f64) -> SetPoint {
        let t = t.clamp(0.0, self.duration);
        let leg = self.segments.partition_point(|s| s.t0 <= t).saturating_sub(1);
        self.eval(leg, t)
    }

    fn eval(&self, leg: usize, t: f64) -> SetPoint {
        let seg = &self.segments[leg];
        let (s, speed) = seg.profile.eval(t - seg.t0);
        let frac = if seg.profile.length > 0.0 { (s / seg.profile.length).clamp(0.0, 1.0) } else { 1.0 };
        let (x, y, yaw, vx, vy) = match seg.geometry {
            Geometry::Line { from, to, yaw_from, yaw_to } => {
                let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
                let l = seg.profile.length;
                (
                    from[0] + frac * dx,
                    from[1] + frac * dy,
                    yaw_from + frac * (yaw_to - yaw_from),
                    speed * dx / l,
                    speed * dy / l,
                )
            }
            Geometry::Arc { centre, radius, start_angle, sweep, yaw } => {
                let phi = start_angle + frac * sweep;
                let (sn, cs) = phi.sin_cos();
                let sign = sweep.signum();
                (centre[0] + radius * cs, centre[1] + radius * sn, yaw, -sign * speed * sn, sign * speed * cs)
            }
        };
        let (stroke, in_turn) = match seg.kind {
            LegKind::Stroke(k) => (Some(k), false),
            LegKind::Turn(_) => (None, true),
            LegKind::Transition => (None, false),
        };
        SetPoint { t, x, y, yaw, vx, vy, speed, leg, stroke, pass: seg.pass, in_turn }
    }

    /// Set-points at the control rate: t = k / control_rate_hz for k = 0, 1, ... until the first
    /// t >= duration (which holds the end point).
    pub fn setpoints(&self) -> SetPoints<'_> {
        SetPoints { plan: self, dt: 1.0 / self.spec.control_rate_hz, k: 0, leg: 0, done: false }
    }

    /// Set-points every `dt` seconds (same convention as [`ZigzagPlan::setpoints`]).
    pub fn sample(&self, dt: f64) -> Result<SetPoints<'_>, PlanError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(PlanError::InvalidSamplePeriod { dt });
        }
        Ok(SetPoints { plan: self, dt, k: 0, leg: 0, done: false })
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn push(
    segments: &mut Vec<Segment>,
    t: &mut f64,
    geometry: Geometry,
    kind: LegKind,
    pass: u8,
    profile: SegmentProfile,
) {
    segments.push(Segment { geometry, kind, pass, t0: *t, profile });
    *t += profile.duration();
}

/// An arc given in canonical coordinates, mapped to the site frame: the centre through `to_site`,
/// the start angle through the axis swap/reflection, and the sweep's sense reversed when the map
/// is a mirror image.
fn arc(
    map_angle: &dyn Fn(f64) -> f64,
    mirrored: bool,
    centre: [f64; 2],
    radius: f64,
    start_angle: f64,
    sweep: f64,
    yaw: f64,
) -> Geometry {
    Geometry::Arc {
        centre,
        radius,
        start_angle: map_angle(start_angle),
        sweep: if mirrored { -sweep } else { sweep },
        yaw,
    }
}

/// Iterator over timed set-points; keeps a cursor so each step is O(1).
#[derive(Debug, Clone)]
pub struct SetPoints<'a> {
    plan: &'a ZigzagPlan,
    dt: f64,
    k: u64,
    leg: usize,
    done: bool,
}

impl Iterator for SetPoints<'_> {
    type Item = SetPoint;
    fn next(&mut self) -> Option<SetPoint> {
        if self.done || self.plan.segments.is_empty() {
            return None;
        }
        let t_raw = self.k as f64 * self.dt;
        self.k += 1;
        if t_raw >= self.plan.duration {
            self.done = true;
        }
        let t = t_raw.min(self.plan.duration);
        let segs = &self.plan.segments;
        while self.leg + 1 < segs.len() && segs[self.leg + 1].t0 <= t {
            self.leg += 1;
        }
        let mut p = self.plan.eval(self.leg, t);
        p.t = t_raw;
        Some(p)
    }
}
