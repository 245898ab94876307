//! The state-adaptive Koopman LQR (SA-KLQR), the paper's Algorithm 1.
//!
//! Offline ([`SaKlqrBuilder::build`]): one tracking LQR per region (a DARE each, see [`super::lqr`]), flattened
//! into contiguous arrays. On line ([`SaKlqr::step`], 500 Hz): no allocation, no Riccati solve —
//! 1. nearest centre in the normalised scheduling space (eq. k1): i* = argmin_i ||(s - c_i) / scale||;
//! 2. beta-buffered blending of the whole affine law (eq. k2), Theta <- (1 - beta) Theta + beta Theta_{i*},
//!    where Theta = (K, K_r, K_I, bias) and bias = u0 + K z0 - K_r y0 (blending the law's parameters, not
//!    the region's z0 and u0 separately, keeps the blend linear and exact);
//! 3. u = bias - K z + K_r r + K_I xi, clamped to the rate limit around the previous command and to the
//!    saturation limits;
//! 4. conditional integration (anti-windup): xi += r - y unless an input is clamped and the error would push it
//!    further into its limit;
//! 5. the roll increment as a quaternion (eq. q): q_new = q_current * q_increment, q_increment the rotation by
//!    theta about [`SaKlqrConfig::roll_axis`], an axis of the tool frame (right-multiplication: the increment
//!    is expressed in the current tool frame). The default is the tool's +y axis: the paper's state is "the
//!    end-effector y-axis rolling angle" and the simulated cell rolls about tool +y, whereas eq. q as printed,
//!    (sin(theta/2), 0, 0, cos(theta/2)), is a rotation about x; we follow the text and the cell, and keep the
//!    axis configurable.
//!
//! Adaptive beta (our rule; the paper leaves it open):
//!   beta = beta_min + (beta_max - beta_min) * depth * ramp,
//!   depth = (d_2 - d_1) / (d_2 + d_1) in [0, 1] (d_1, d_2: distances to the nearest and second-nearest
//!   centres; 0 on the boundary between two regions, 1 at a centre), ramp = min(1, steps since the last
//!   switch / switch_ramp_steps). Near a boundary, where selection may flicker, and right after a switch, the
//!   gains move slowly (at beta_min per step); deep inside a region they converge fast. On the first step the
//!   selected region's gains are taken as they are.

use super::lqr::{design_tracking_lqr, LqrGains, TrackingWeights};
use super::preview::{BoxQp, PreviewDesign, QpOutcome};
use super::{check_obs, ControlError, DareOptions, Fault};
use faer::Mat;
use nalgebra::{Unit, UnitQuaternion, Vector3};

/// Run-time limits and blending rule of [`SaKlqr`].
#[derive(Debug, Clone, PartialEq)]
pub struct SaKlqrConfig {
    /// Per scheduling coordinate, the length that counts as one unit of distance (normalisation).
    pub scheduling_scale: Vec<f64>,
    /// Input saturation, per input.
    pub u_min: Vec<f64>,
    pub u_max: Vec<f64>,
    /// Largest change of each input per step (rate limit); `f64::INFINITY` disables it.
    pub du_max: Vec<f64>,
    /// Blending factor bounds, 0 < beta_min <= beta_max <= 1.
    pub beta_min: f64,
    pub beta_max: f64,
    /// Steps over which beta ramps up again after a switch (0: no ramp).
    pub switch_ramp_steps: u32,
    /// Which input is the roll increment (radians per step) turned into the orientation command, if any.
    pub roll_input: Option<usize>,
    /// The tool-frame axis the roll increment turns about (eq. q): q_new = q_current * q_increment with
    /// q_increment = (axis sin(theta/2), cos(theta/2)), theta = u[roll_input]. Use
    /// [`SaKlqrConfig::TOOL_Y`] (the paper's and the cell's roll axis) unless the tool is mounted otherwise.
    /// Must be a finite unit vector (checked when the controller is built).
    pub roll_axis: Unit<Vector3<f64>>,
}

impl SaKlqrConfig {
    /// The tool's +y axis, the default roll axis: the paper's "end-effector y-axis rolling angle".
    pub const TOOL_Y: Unit<Vector3<f64>> = Unit::new_unchecked(Vector3::new(0.0, 1.0, 0.0));
}

/// One region for the builder: its centre in scheduling space, its local model and operating point, weights.
#[derive(Debug, Clone)]
pub struct RegionSpec {
    pub centre: Vec<f64>,
    pub a: Mat<f64>,
    pub b: Mat<f64>,
    pub c: Mat<f64>,
    pub z0: Vec<f64>,
    pub u0: Vec<f64>,
    pub weights: TrackingWeights,
}

/// Collects regions, then runs one DARE per region (offline).
#[derive(Debug, Clone, Default)]
pub struct SaKlqrBuilder {
    regions: Vec<(Vec<f64>, RegionSource)>,
}

#[derive(Debug, Clone)]
enum RegionSource {
    Model(Box<RegionSpec>),
    Gains(Box<LqrGains>),
}

impl SaKlqrBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a region whose gains the builder will compute from its model.
    pub fn add_region(&mut self, spec: RegionSpec) -> &mut Self {
        self.regions.push((spec.centre.clone(), RegionSource::Model(Box::new(spec))));
        self
    }

    /// Adds a region with gains computed elsewhere (e.g. shipped in a bundle).
    pub fn add_gains(&mut self, centre: Vec<f64>, gains: LqrGains) -> &mut Self {
        self.regions.push((centre, RegionSource::Gains(Box::new(gains))));
        self
    }

    /// Designs every region's gains and checks that all regions agree in dimensions and with `config`.
    pub fn build(&self, config: SaKlqrConfig, opts: &DareOptions) -> Result<SaKlqr, ControlError> {
        if self.regions.is_empty() {
            return Err(ControlError::NoRegions);
        }
        let mut gains = Vec::with_capacity(self.regions.len());
        for (index, (_, src)) in self.regions.iter().enumerate() {
            let g = match src {
                RegionSource::Model(s) => design_tracking_lqr(
                    s.a.as_ref(),
                    s.b.as_ref(),
                    s.c.as_ref(),
                    &s.z0,
                    &s.u0,
                    &s.weights,
                    opts,
                )
                .map_err(|e| ControlError::Region { index, source: Box::new(e) })?,
                RegionSource::Gains(g) => (**g).clone(),
            };
            gains.push(g);
        }
        let centres: Vec<&[f64]> = self.regions.iter().map(|(c, _)| c.as_slice()).collect();
        SaKlqr::from_gains(config, &centres, &gains)
    }
}

/// What the controller observes at a step. The caller lifts: `z` is Psi(x) for the current state.
#[derive(Debug, Clone, Copy)]
pub struct Obs<'a> {
    /// Lifted state z (n).
    pub z: &'a [f64],
    /// Measured force(s) y (p), the FSR reading.
    pub y: &'a [f64],
    /// Force reference r (p).
    pub r: &'a [f64],
    /// Scheduling coordinates s (e.g. force, roll angle, zigzag leg), in the units of the centres.
    pub schedule: &'a [f64],
    /// The tool's current orientation.
    pub orientation: UnitQuaternion<f64>,
}

/// What a step writes: caller-owned, allocated once with [`SaKlqr::new_cmd`].
#[derive(Debug, Clone, PartialEq)]
pub struct Cmd {
    /// The command after rate limit and saturation (m).
    pub u: Vec<f64>,
    /// The orientation target q_current * q_increment (eq. q); the observed orientation if no roll input.
    pub orientation: UnitQuaternion<f64>,
    /// The region selected this step (eq. k1).
    pub region: usize,
    /// The blending factor used this step (eq. k2).
    pub beta: f64,
    /// Whether any input was clamped by the rate or saturation limits.
    pub saturated: bool,
    /// Whether anti-windup froze the integrator this step.
    pub integrator_frozen: bool,
}

/// The SA-KLQR controller: flat per-region gains and the blended law in preallocated buffers.
#[derive(Debug, Clone)]
pub struct SaKlqr {
    n: usize,
    m: usize,
    p: usize,
    s: usize,
    regions: usize,
    config: SaKlqrConfig,
    inv_scale: Vec<f64>,
    centres: Vec<f64>, // regions x s, already divided by the scale
    k: Vec<f64>,       // regions x m x n, row-major per region
    k_r: Vec<f64>,     // regions x m x p
    k_i: Vec<f64>,     // regions x m x p
    bias: Vec<f64>,    // regions x m
    preview: Vec<f64>, // regions x 2p: (a1, a2) per output, reference preview (lqr module doc)
    cur_k: Vec<f64>,
    cur_k_r: Vec<f64>,
    cur_k_i: Vec<f64>,
    cur_bias: Vec<f64>,
    cur_preview: Vec<f64>,
    xi: Vec<f64>,
    u_last: Vec<f64>,
    selected: usize,
    steps_since_switch: u32,
    started: bool,
    gains: Vec<LqrGains>,
    preview_qp: Option<Box<PreviewQp>>,
}

/// The constrained preview ([`super::preview`]): every region's condensed QP, the blend in force, and the
/// solver's workspace, all allocated when the preview is set.
#[derive(Debug, Clone)]
struct PreviewQp {
    horizon: usize,
    nv: usize,
    nr: usize,
    h: Vec<f64>,
    f_z: Vec<f64>,
    f_xi: Vec<f64>,
    f_r: Vec<f64>,
    g0: Vec<f64>,
    cur_h: Vec<f64>,
    cur_f_z: Vec<f64>,
    cur_f_xi: Vec<f64>,
    cur_f_r: Vec<f64>,
    cur_g0: Vec<f64>,
    g: Vec<f64>,
    r_full: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    v: Vec<f64>,
    qp: BoxQp,
    last: QpOutcome,
}

/// `got == expected`, else [`ControlError::RegionShape`] naming region `index` and `what`.
fn region_shape(index: usize, what: &'static str, got: usize, expected: usize) -> Result<(), ControlError> {
    if got != expected {
        Err(ControlError::RegionShape { index, what, got, expected })
    } else {
        Ok(())
    }
}

fn param(name: &'static str, value: f64, reason: &'static str) -> ControlError {
    ControlError::InvalidParameter { name, value, reason }
}

impl SaKlqr {
    /// Assembles the controller from per-region gains and centres (no DARE here).
    pub fn from_gains(
        config: SaKlqrConfig,
        centres: &[&[f64]],
        gains: &[LqrGains],
    ) -> Result<Self, ControlError> {
        let regions = gains.len();
        if regions == 0 || centres.len() != regions {
            return Err(ControlError::NoRegions);
        }
        let (n, m, p) = (gains[0].n(), gains[0].m(), gains[0].p());
        let s = config.scheduling_scale.len();
        for (i, (g, c)) in gains.iter().zip(centres).enumerate() {
            region_shape(i, "lifted state (n)", g.n(), n)?;
            region_shape(i, "inputs (m)", g.m(), m)?;
            region_shape(i, "outputs (p)", g.p(), p)?;
            region_shape(i, "centre", c.len(), s)?;
            if let Some(j) = c.iter().position(|v| !v.is_finite()) {
                return Err(ControlError::NonFinite { name: "region centre", row: i, col: j, value: c[j] });
            }
        }
        for (what, v) in [("u_min", &config.u_min), ("u_max", &config.u_max), ("du_max", &config.du_max)] {
            region_shape(0, what, v.len(), m)?;
        }
        for (j, &sc) in config.scheduling_scale.iter().enumerate() {
            if !(sc.is_finite() && sc > 0.0) {
                let _ = j;
                return Err(param("scheduling_scale", sc, "every scale must be finite and positive"));
            }
        }
        for i in 0..m {
            let (lo, hi, du) = (config.u_min[i], config.u_max[i], config.du_max[i]);
            if !(lo < hi) || lo.is_nan() || hi.is_nan() {
                return Err(param("u_min/u_max", lo, "need u_min < u_max for every input"));
            }
            if !(du > 0.0) {
                return Err(param("du_max", du, "rate limits must be positive (INFINITY disables)"));
            }
        }
        if !(config.beta_min > 0.0 && config.beta_min <= config.beta_max && config.beta_max <= 1.0) {
            return Err(param("beta_min", config.beta_min, "need 0 < beta_min <= beta_max <= 1"));
        }
        if let Some(j) = config.roll_input {
            if j >= m {
                return Err(param("roll_input", j as f64, "index must be below the number of inputs"));
            }
        }
        let axis = config.roll_axis.into_inner();
        if let Some(j) = axis.iter().position(|v| !v.is_finite()) {
            return Err(param("roll_axis", axis[j], "every component must be finite"));
        }
        if !((axis.norm() - 1.0).abs() <= 1e-9) {
            return Err(param(
                "roll_axis",
                axis.norm(),
                "the axis must have unit norm (build it with Unit::new_normalize)",
            ));
        }
        let inv_scale: Vec<f64> = config.scheduling_scale.iter().map(|v| 1.0 / v).collect();
        let mut out = Self {
            n,
            m,
            p,
            s,
            regions,
            inv_scale,
            centres: Vec::with_capacity(regions * s),
            k: Vec::with_capacity(regions * m * n),
            k_r: Vec::with_capacity(regions * m * p),
            k_i: Vec::with_capacity(regions * m * p),
            bias: Vec::with_capacity(regions * m),
            preview: Vec::with_capacity(regions * 2 * p),
            cur_k: vec![0.0; m * n],
            cur_k_r: vec![0.0; m * p],
            cur_k_i: vec![0.0; m * p],
            cur_bias: vec![0.0; m],
            cur_preview: vec![0.0; 2 * p],
            xi: vec![0.0; p],
            u_last: vec![0.0; m],
            selected: 0,
            steps_since_switch: 0,
            started: false,
            gains: gains.to_vec(),
            preview_qp: None,
            config,
        };
        for (g, c) in gains.iter().zip(centres) {
            out.centres.extend(c.iter().zip(&out.inv_scale).map(|(v, is)| v * is));
            for i in 0..m {
                out.k.extend((0..n).map(|j| g.k[(i, j)]));
                out.k_r.extend((0..p).map(|j| g.k_r[(i, j)]));
                out.k_i.extend((0..p).map(|j| g.k_i[(i, j)]));
            }
            out.bias.extend(g.bias());
            for j in 0..p {
                out.preview.push(g.preview_steps.get(j).copied().unwrap_or(0.0));
                out.preview.push(g.preview_steps2.get(j).copied().unwrap_or(0.0));
            }
        }
        if let Some(&v) = out.preview.iter().find(|v| !v.is_finite()) {
            return Err(param("preview_steps", v, "every region's reference preview must be finite"));
        }
        Ok(out)
    }

    /// Turns on the constrained reference preview ([`super::preview`]): one design per region, in region
    /// order, all of the controller's dimensions and one horizon; `max_iter` caps the active-set iterations
    /// per step. From then on [`SaKlqr::step_with_preview`] minimises each region's LQR cost over the horizon
    /// under the input bounds instead of applying the static law (the reference derivative preview
    /// [`SaKlqr::preview`] is then for callers that do not pass the future reference).
    pub fn set_preview(&mut self, designs: &[PreviewDesign], max_iter: usize) -> Result<(), ControlError> {
        if designs.len() != self.regions {
            return Err(ControlError::RegionShape {
                index: designs.len().min(self.regions),
                what: "preview designs (one per region)",
                got: designs.len(),
                expected: self.regions,
            });
        }
        let horizon = designs[0].horizon;
        if horizon == 0 || horizon > super::preview::MAX_PREVIEW_HORIZON {
            return Err(param("preview horizon", horizon as f64, "must be between 1 and 400 steps"));
        }
        let (nv, nr) = (horizon * self.m, (horizon + 1) * self.p);
        let mut q = PreviewQp {
            horizon,
            nv,
            nr,
            h: Vec::with_capacity(self.regions * nv * nv),
            f_z: Vec::with_capacity(self.regions * nv * self.n),
            f_xi: Vec::with_capacity(self.regions * nv * self.p),
            f_r: Vec::with_capacity(self.regions * nv * nr),
            g0: Vec::with_capacity(self.regions * nv),
            cur_h: vec![0.0; nv * nv],
            cur_f_z: vec![0.0; nv * self.n],
            cur_f_xi: vec![0.0; nv * self.p],
            cur_f_r: vec![0.0; nv * nr],
            cur_g0: vec![0.0; nv],
            g: vec![0.0; nv],
            r_full: vec![0.0; nr],
            lo: vec![0.0; nv],
            hi: vec![0.0; nv],
            v: vec![0.0; nv],
            qp: BoxQp::new(nv, max_iter),
            last: QpOutcome::default(),
        };
        for (index, d) in designs.iter().enumerate() {
            let shape = |what, got, expected| region_shape(index, what, got, expected);
            shape("preview horizon", d.horizon, horizon)?;
            shape("preview lifted state (n)", d.n, self.n)?;
            shape("preview inputs (m)", d.m, self.m)?;
            shape("preview outputs (p)", d.p, self.p)?;
            shape("preview H", d.h.len(), nv * nv)?;
            shape("preview F_z", d.f_z.len(), nv * self.n)?;
            shape("preview F_xi", d.f_xi.len(), nv * self.p)?;
            shape("preview F_r", d.f_r.len(), nv * nr)?;
            shape("preview g0", d.g0.len(), nv)?;
            for v in [&d.h, &d.f_z, &d.f_xi, &d.f_r, &d.g0] {
                if let Some(&x) = v.iter().find(|x| !x.is_finite()) {
                    return Err(param("preview design", x, "every entry must be finite"));
                }
            }
            q.h.extend_from_slice(&d.h);
            q.f_z.extend_from_slice(&d.f_z);
            q.f_xi.extend_from_slice(&d.f_xi);
            q.f_r.extend_from_slice(&d.f_r);
            q.g0.extend_from_slice(&d.g0);
        }
        q.v.iter_mut().enumerate().for_each(|(k, v)| *v = self.u_last[k % self.m]);
        self.preview_qp = Some(Box::new(q));
        Ok(())
    }

    /// The preview horizon in steps (0: no constrained preview).
    pub fn preview_horizon(&self) -> usize {
        self.preview_qp.as_ref().map_or(0, |q| q.horizon)
    }

    /// How the last step's preview QP ended (None without a preview).
    pub fn last_qp(&self) -> Option<QpOutcome> {
        self.preview_qp.as_ref().map(|q| q.last)
    }

    /// A command buffer of the right size (allocate once, before the loop).
    pub fn new_cmd(&self) -> Cmd {
        Cmd {
            u: vec![0.0; self.m],
            orientation: UnitQuaternion::identity(),
            region: 0,
            beta: 0.0,
            saturated: false,
            integrator_frozen: false,
        }
    }

    /// Forgets the blend and the integrator; `u_last` is the command currently applied (for the rate limit).
    pub fn reset(&mut self, u_last: &[f64]) -> Result<(), Fault> {
        check_obs("u_last", u_last, self.m)?;
        self.u_last.copy_from_slice(u_last);
        self.xi.iter_mut().for_each(|v| *v = 0.0);
        if let Some(q) = self.preview_qp.as_mut() {
            let m = self.m;
            q.v.iter_mut().enumerate().for_each(|(k, v)| *v = u_last[k % m]);
        }
        self.started = false;
        self.steps_since_switch = 0;
        Ok(())
    }

    /// Number of regions.
    pub fn regions(&self) -> usize {
        self.regions
    }
    /// Per-region gains (with their DARE certificates), in insertion order.
    pub fn region_gains(&self) -> &[LqrGains] {
        &self.gains
    }
    /// The integrator state xi (sum of r - y).
    pub fn integrator(&self) -> &[f64] {
        &self.xi
    }
    /// The blended state feedback currently in force (m x n, row-major).
    pub fn current_k(&self) -> &[f64] {
        &self.cur_k
    }
    /// The blended reference preview currently in force for output `j`: (a1 in control periods, a2 in control
    /// periods squared), see [`super::lqr::LqrGains::preview_steps`]; the caller feeds r + a1 dt r' +
    /// a2 dt^2 r'' as the reference. (0, 0) before the first step and for an output index out of range.
    pub fn preview(&self, j: usize) -> (f64, f64) {
        match self.cur_preview.get(2 * j..2 * j + 2) {
            Some(v) => (v[0], v[1]),
            None => (0.0, 0.0),
        }
    }
    /// The configuration.
    pub fn config(&self) -> &SaKlqrConfig {
        &self.config
    }

    /// One control step (Algorithm 1, steps 4-6). Never allocates; rejects non-finite or mis-sized
    /// observations with a [`Fault`] and then leaves `cmd` and the controller state untouched. With a
    /// preview set, the future reference is taken as held at `obs.r` ([`SaKlqr::step_with_preview`]).
    pub fn step(&mut self, obs: &Obs<'_>, cmd: &mut Cmd) -> Result<(), Fault> {
        self.step_with_preview(obs, &[], cmd)
    }

    /// [`SaKlqr::step`] with the future reference r_{k+1}, r_{k+2}, ... (p values per step, oldest first) for
    /// the constrained preview. Beyond what `r_future` gives (it may be empty or shorter than the horizon)
    /// the reference is held at its last value; entries past the horizon are ignored. Without a preview set
    /// `r_future` is only checked.
    pub fn step_with_preview(&mut self, obs: &Obs<'_>, r_future: &[f64], cmd: &mut Cmd) -> Result<(), Fault> {
        let (n, m, p, s) = (self.n, self.m, self.p, self.s);
        check_obs("z", obs.z, n)?;
        check_obs("y", obs.y, p)?;
        check_obs("r", obs.r, p)?;
        check_obs("schedule", obs.schedule, s)?;
        if r_future.len() % p != 0 {
            return Err(Fault::Dimension { field: "r_future", got: r_future.len(), expected: p });
        }
        check_obs("r_future", r_future, r_future.len())?;
        if cmd.u.len() != m {
            return Err(Fault::Dimension { field: "cmd.u", got: cmd.u.len(), expected: m });
        }
        let q = obs.orientation.quaternion();
        if !(q.coords.iter().all(|v| v.is_finite()) && (q.norm() - 1.0).abs() < 1e-6) {
            return Err(Fault::BadOrientation);
        }

        // Eq. k1: nearest and second-nearest centres (squared normalised distances).
        let (mut best, mut d1, mut d2) = (0usize, f64::INFINITY, f64::INFINITY);
        for i in 0..self.regions {
            let c = &self.centres[i * s..(i + 1) * s];
            let mut d = 0.0;
            for j in 0..s {
                let t = obs.schedule[j] * self.inv_scale[j] - c[j];
                d += t * t;
            }
            if d < d1 {
                d2 = d1;
                d1 = d;
                best = i;
            } else if d < d2 {
                d2 = d;
            }
        }
        let (d1, d2) = (d1.sqrt(), d2.sqrt());
        let depth = if d2.is_finite() && d1 + d2 > 0.0 { (d2 - d1) / (d2 + d1) } else { 1.0 };
        if best != self.selected {
            self.selected = best;
            self.steps_since_switch = 0;
        } else {
            self.steps_since_switch = self.steps_since_switch.saturating_add(1);
        }
        let ramp = if self.config.switch_ramp_steps == 0 {
            1.0
        } else {
            (self.steps_since_switch as f64 / self.config.switch_ramp_steps as f64).min(1.0)
        };
        let beta = if self.started {
            self.config.beta_min + (self.config.beta_max - self.config.beta_min) * depth * ramp
        } else {
            1.0
        };
        self.started = true;

        // Eq. k2 on the whole affine law.
        let blend = |cur: &mut [f64], sel: &[f64]| {
            for (c, &t) in cur.iter_mut().zip(sel) {
                *c += beta * (t - *c);
            }
        };
        blend(&mut self.cur_k, &self.k[best * m * n..(best + 1) * m * n]);
        blend(&mut self.cur_k_r, &self.k_r[best * m * p..(best + 1) * m * p]);
        blend(&mut self.cur_k_i, &self.k_i[best * m * p..(best + 1) * m * p]);
        blend(&mut self.cur_bias, &self.bias[best * m..(best + 1) * m]);
        blend(&mut self.cur_preview, &self.preview[best * 2 * p..(best + 1) * 2 * p]);
        if let Some(q) = self.preview_qp.as_deref_mut() {
            let (nv, nr) = (q.nv, q.nr);
            blend(&mut q.cur_h, &q.h[best * nv * nv..(best + 1) * nv * nv]);
            blend(&mut q.cur_f_z, &q.f_z[best * nv * n..(best + 1) * nv * n]);
            blend(&mut q.cur_f_xi, &q.f_xi[best * nv * p..(best + 1) * nv * p]);
            blend(&mut q.cur_f_r, &q.f_r[best * nv * nr..(best + 1) * nv * nr]);
            blend(&mut q.cur_g0, &q.g0[best * nv..(best + 1) * nv]);
            // The reference over the horizon: r_0 = r, then r_future, held at its last value.
            q.r_full[..p].copy_from_slice(obs.r);
            for j in 1..=q.horizon {
                let (dst, src) = (j * p, (j - 1) * p);
                if src + p <= r_future.len() {
                    q.r_full[dst..dst + p].copy_from_slice(&r_future[src..src + p]);
                } else {
                    q.r_full.copy_within(dst - p..dst, dst);
                }
            }
            for row in 0..nv {
                let mut acc = q.cur_g0[row];
                let fz = &q.cur_f_z[row * n..(row + 1) * n];
                for j in 0..n {
                    acc += fz[j] * obs.z[j];
                }
                for j in 0..p {
                    acc += q.cur_f_xi[row * p + j] * self.xi[j];
                }
                let fr = &q.cur_f_r[row * nr..(row + 1) * nr];
                for j in 0..nr {
                    acc += fr[j] * q.r_full[j];
                }
                q.g[row] = acc;
            }
            // Bounds: saturation on every move; the rate window around the applied input on the first.
            for row in 0..nv {
                let i = row % m;
                let (mut lo, mut hi) = (self.config.u_min[i], self.config.u_max[i]);
                if row < m {
                    let du = self.config.du_max[i];
                    let (rl, rh) = (lo.max(self.u_last[i] - du), hi.min(self.u_last[i] + du));
                    if rl <= rh {
                        (lo, hi) = (rl, rh);
                    }
                }
                q.lo[row] = lo;
                q.hi[row] = hi;
            }
            // Warm start: last cycle's plan shifted by one step.
            q.v.copy_within(m..nv, 0);
            q.last = q.qp.solve(&q.cur_h, &q.g, &q.lo, &q.hi, &mut q.v);
        }

        // Eq. u_k, then rate limit and saturation.
        let mut saturated = false;
        let mut frozen = false;
        for i in 0..m {
            let krow = &self.cur_k[i * n..(i + 1) * n];
            let mut acc = self.cur_bias[i];
            for j in 0..n {
                acc -= krow[j] * obs.z[j];
            }
            let mut wind = 0.0; // K_I e: the direction this step's integration would move input i
            for j in 0..p {
                acc += self.cur_k_r[i * p + j] * obs.r[j] + self.cur_k_i[i * p + j] * self.xi[j];
                wind += self.cur_k_i[i * p + j] * (obs.r[j] - obs.y[j]);
            }
            let du = self.config.du_max[i];
            let lo = self.config.u_min[i].max(self.u_last[i] - du);
            let hi = self.config.u_max[i].min(self.u_last[i] + du);
            // The rate window may lie outside [u_min, u_max] after a reset; saturation wins.
            let (lo, hi) = if lo <= hi { (lo, hi) } else { (self.config.u_min[i], self.config.u_max[i]) };
            let u = match self.preview_qp.as_deref() {
                // The preview's first move, already within the same window.
                Some(q) => q.v[i].clamp(lo, hi),
                None => acc.clamp(lo, hi),
            };
            // Which limit the input sits at (+1 upper, -1 lower): by the clamp for the static law, by the
            // bound itself for the preview (whose optimum may rest on a bound the static law would not reach).
            let at = match self.preview_qp.as_deref() {
                Some(_) => {
                    let tol = 1e-9 * (hi - lo).abs().min(1.0);
                    if u >= hi - tol {
                        1.0
                    } else if u <= lo + tol {
                        -1.0
                    } else {
                        0.0
                    }
                }
                None => (acc - u).signum() * (u != acc) as u8 as f64,
            };
            if at != 0.0 {
                saturated = true;
                // Conditional integration: freeze if integrating would push further into the limit.
                if at * wind > 0.0 {
                    frozen = true;
                }
            }
            cmd.u[i] = u;
        }
        if !frozen {
            for j in 0..p {
                self.xi[j] += obs.r[j] - obs.y[j];
            }
        }
        self.u_last.copy_from_slice(&cmd.u);

        // Eq. q: q_new = q_current * q_increment, q_increment a roll by theta about the configured tool axis.
        cmd.orientation = match self.config.roll_input {
            Some(j) => obs.orientation * UnitQuaternion::from_axis_angle(&self.config.roll_axis, cmd.u[j]),
            None => obs.orientation,
        };
        cmd.region = best;
        cmd.beta = beta;
        cmd.saturated = saturated;
        cmd.integrator_frozen = frozen;
        Ok(())
    }
}
