//! The closed-loop twin a refitted model set must pass before it is signed (fleet learning).
//!
//! A refit is judged by the one-step held-out residual ([`crate::region_stats`]), which says nothing about
//! the closed loop: a refit with a slightly wrong input gain predicts well and still drives the roll into
//! its limit. The twin closes the loop in simulation, with the very law a cell runs — SA-KLQR built by
//! [`CellModelSet::build`], the reference preview `r + a1 dt r' + a2 dt^2 r''` of the cell's force law,
//! the lifting clamped to its identified box ([`lift_in_box`]) — against a *plant* made of a model set's
//! identified region models:
//!
//! `F_{k+1} = F0_i + a_i^T (Psi(x_k) - z0_i) + b_i (u_k - u0_i)`, with `i` the region nearest to
//! `(F_k, theta_k)` (eq. k1), `(z0_i, u0_i)` its operating point (`F0_i` the force there, the first identity
//! observable of `z0_i`) and `x_k = [F_k, F_k-1, F_k-2, theta_k, theta_k-1, theta_k-2]` the cell's delay
//! state, shifted exactly (the roll is the law's own command; only the force is predicted, by row 0 of the
//! region's `(A, B)`, the row whose one-step error the cell's mismatch monitor watches). The bundle ships
//! `(A, B)` without the affine term identification fitted with them, so the plant is taken through the
//! operating point the LQR was designed about — at rest there, as the region's identification run was on
//! average — rather than through the origin, where `A z + B u` alone does not hold any force.
//!
//! Two plants are used (see [`check`]): the *current* set's models (identified on the cells, in service,
//! their closed loop seen on every swab so far) and the *candidate's* own models (what the fleet's pooled
//! statistics now say the plant is). A candidate must stay inside the canary guard's limits on both, and
//! must track no worse than the current set does on the candidate's plant. This is what the twin can
//! promise and no more: it checks the loop on the plant as identified, not the sponge's contact mechanics,
//! the pad or the centroid loop, which the canary (under its own tighter guard, agent side) still checks.
//! docs/design-decisions.md ("Closed-loop twin") says why that is trustworthy enough to sign.
//!
//! Scenarios (per [`TwinConfig`]): *alignment then tracking* of the whole set, from first contact
//! (`contact_force_n`, roll 0) with the cell's cosine force ramp to each target force, a hold, then
//! tracking under a sinusoidal roll disturbance (a surface undulating under the stroke: the plant sees
//! `theta + delta`); and, per region, the region *alone* (controller and plant reduced to that region) at
//! its own operating point with a reference step under the same disturbance, so that every refitted region
//! is exercised even where the whole-set path does not pass.

use crate::control::{Cmd, Obs, SaKlqr};
use crate::koopman::{lift_in_box, lifting_box, Lifting};
use crate::models::{CellModelSet, ModelSetError};
use crate::region_stats::{Refit, RegionRefit};
use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};

/// What is wrong with a twin run's inputs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TwinError {
    #[error("twin: {which} model set: {source}")]
    Set {
        which: &'static str,
        #[source]
        source: ModelSetError,
    },
    #[error("twin: the controller and plant sets differ in {what}: the plant cannot stand in for the cell")]
    Mismatch { what: &'static str },
    #[error("twin setting {name} = {value}: {reason}")]
    Config { name: &'static str, value: f64, reason: &'static str },
}

/// Scenarios and limits of the twin. The limits are the canary guard's (tighter than the cell's safety
/// envelope, so that a candidate that passes leaves the cell's envelope a margin).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct TwinConfig {
    /// Force at first contact, where alignment's ramp starts, N (the cell's contact threshold).
    pub contact_force_n: f64,
    /// Target forces of the alignment-and-tracking scenario, N.
    pub target_forces_n: Vec<f64>,
    /// Alignment's cosine ramp, s (the cell's `align_ramp_s`), and the hold at the target after it, s.
    pub align_ramp_s: f64,
    pub align_hold_s: f64,
    /// Tracking time, s, and the roll disturbance over it (a sine: amplitude, rad, and frequency, Hz).
    pub track_s: f64,
    pub disturbance_rad: f64,
    pub disturbance_hz: f64,
    /// Reference step of the per-region scenario, N, held for `region_step_s` each way.
    pub region_step_n: f64,
    pub region_step_s: f64,
    /// Limits (the canary guard's): force, roll from nominal, consecutive saturated cycles (the cell's
    /// envelope limits the roll rate by clamping, so the rate is reported, not judged).
    pub max_force_n: f64,
    pub max_roll_rad: f64,
    pub max_saturated_cycles: u32,
    /// The candidate may track at most this fraction worse than the current set on the candidate's plant,
    /// and at most `old_plant_tolerance` worse on the current set's plant.
    pub tracking_tolerance: f64,
    pub old_plant_tolerance: f64,
    /// Differences in RMSE below this are not judged, N: the twin has no noise, its RMSEs are hundredths
    /// of a newton (against ~0.5 N on a real swab), and a refit of the same plant moves them by a few
    /// thousandths.
    pub tracking_floor_n: f64,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self {
            contact_force_n: 0.8,
            target_forces_n: vec![7.0, 10.0, 13.0],
            align_ramp_s: 0.8,
            align_hold_s: 1.2,
            track_s: 3.0,
            disturbance_rad: 0.02,
            disturbance_hz: 2.0,
            region_step_n: 1.0,
            region_step_s: 1.0,
            // The agent's canary guard (cell::safety::SafetyConfig::canary_guard of the default envelope).
            max_force_n: 20.0,
            max_roll_rad: 0.5,
            max_saturated_cycles: 125,
            tracking_tolerance: 0.05,
            old_plant_tolerance: 0.5,
            tracking_floor_n: 0.005,
        }
    }
}

impl TwinConfig {
    pub fn validate(&self) -> Result<(), TwinError> {
        let positive = [
            ("contact_force_n", self.contact_force_n),
            ("align_ramp_s", self.align_ramp_s),
            ("align_hold_s", self.align_hold_s),
            ("track_s", self.track_s),
            ("region_step_s", self.region_step_s),
            ("max_force_n", self.max_force_n),
            ("max_roll_rad", self.max_roll_rad),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(TwinError::Config { name, value, reason: "must be finite and positive" });
            }
        }
        let non_negative = [
            ("disturbance_rad", self.disturbance_rad),
            ("disturbance_hz", self.disturbance_hz),
            ("region_step_n", self.region_step_n),
            ("tracking_tolerance", self.tracking_tolerance),
            ("old_plant_tolerance", self.old_plant_tolerance),
            ("tracking_floor_n", self.tracking_floor_n),
        ];
        for (name, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(TwinError::Config { name, value, reason: "must be finite and non-negative" });
            }
        }
        for &f in &self.target_forces_n {
            if !(f.is_finite() && f > self.contact_force_n && f < self.max_force_n) {
                return Err(TwinError::Config {
                    name: "target_forces_n",
                    value: f,
                    reason: "a target must lie between contact_force_n and max_force_n",
                });
            }
        }
        if self.target_forces_n.is_empty() {
            return Err(TwinError::Config {
                name: "target_forces_n",
                value: 0.0,
                reason: "needs at least one target",
            });
        }
        Ok(())
    }
}

/// One closed-loop run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinRun {
    /// Which scenario: `align+track F N` or `region i`.
    pub scenario: String,
    pub max_force_n: f64,
    pub max_abs_roll_rad: f64,
    pub max_roll_rate_rad_s: f64,
    pub longest_saturation_cycles: u32,
    /// Force RMSE against the reference over the scored part (tracking; the whole run per region), N.
    pub rmse_n: f64,
    /// The first limit the run broke, if any (the run stops there).
    pub violation: Option<String>,
}

/// The region models of a set as a plant (module doc).
struct Plant {
    lifting: Lifting,
    bounds: (Vec<f64>, Vec<f64>),
    scratch: Vec<f64>,
    z: Vec<f64>,
    rows: Vec<(Vec<f64>, Vec<f64>)>,
    /// Each region's operating point: lifted state and input.
    points: Vec<(Vec<f64>, f64)>,
    centres: Vec<[f64; 2]>,
    inv_scale: [f64; 2],
}

impl Plant {
    fn new(set: &CellModelSet) -> Result<Self, TwinError> {
        let (_, lifting, rows) = set.build().map_err(|source| TwinError::Set { which: "plant", source })?;
        let s = &set.settings.scheduling_scale;
        if s.len() != 2 || lifting.input_dim() != 6 {
            return Err(TwinError::Mismatch {
                what: "state layout (the twin runs the cell's (F, theta) delay state)",
            });
        }
        Ok(Self {
            bounds: lifting_box(&lifting),
            scratch: vec![0.0; lifting.input_dim()],
            z: vec![0.0; lifting.dim()],
            centres: set.regions.iter().map(|r| [r.centre[0], r.centre[1]]).collect(),
            points: set.regions.iter().map(|r| (r.z0.clone(), r.u0[0])).collect(),
            inv_scale: [1.0 / s[0], 1.0 / s[1]],
            lifting,
            rows,
        })
    }

    /// The next force from the delay state `x` and the roll increment `u` (module doc).
    fn next_force(&mut self, x: &[f64; 6], u: f64) -> f64 {
        let d = |c: &[f64; 2]| {
            let (a, b) = ((x[0] - c[0]) * self.inv_scale[0], (x[3] - c[1]) * self.inv_scale[1]);
            a * a + b * b
        };
        let i = (0..self.centres.len())
            .min_by(|&i, &j| d(&self.centres[i]).total_cmp(&d(&self.centres[j])))
            .unwrap_or(0);
        lift_in_box(&self.lifting, x, (&self.bounds.0, &self.bounds.1), &mut self.scratch, &mut self.z);
        let ((a, b), (z0, u0)) = (&self.rows[i], &self.points[i]);
        z0[0] + a.iter().zip(&self.z).zip(z0).map(|((a, z), z0)| a * (z - z0)).sum::<f64>() + b[0] * (u - u0)
    }
}

/// The cell's SA-KLQR force law on a set (as `agent::cell::force::SaKlqrLaw` runs it).
struct Law {
    ctrl: SaKlqr,
    lifting: Lifting,
    bounds: (Vec<f64>, Vec<f64>),
    scratch: Vec<f64>,
    z: Vec<f64>,
    cmd: Cmd,
    dt: f64,
}

impl Law {
    fn new(set: &CellModelSet) -> Result<Self, TwinError> {
        let (ctrl, lifting, _) =
            set.build().map_err(|source| TwinError::Set { which: "controller", source })?;
        Ok(Self {
            cmd: ctrl.new_cmd(),
            bounds: lifting_box(&lifting),
            scratch: vec![0.0; lifting.input_dim()],
            z: vec![0.0; lifting.dim()],
            ctrl,
            lifting,
            dt: set.control_period_s,
        })
    }

    /// The roll increment and whether it was clamped; `None` when the controller refuses (non-finite).
    fn step(&mut self, x: &[f64; 6], r: f64, r_dot: f64) -> Option<(f64, bool)> {
        lift_in_box(&self.lifting, x, (&self.bounds.0, &self.bounds.1), &mut self.scratch, &mut self.z);
        let (a1, _) = self.ctrl.preview(0);
        let r = [r + a1 * self.dt * r_dot];
        let obs = Obs {
            z: &self.z,
            y: &[x[0]],
            r: &r,
            schedule: &[x[0], x[3]],
            orientation: UnitQuaternion::identity(),
        };
        self.ctrl.step(&obs, &mut self.cmd).ok()?;
        Some((self.cmd.u[0], self.cmd.saturated))
    }
}

fn push(x: &mut [f64; 6], f: f64, theta: f64) {
    *x = [f, x[0], x[1], theta, x[3], x[4]];
}

/// A reference over time: (r, r', scored, roll disturbance).
type Profile<'a> = &'a dyn Fn(f64) -> (f64, f64, bool, f64);

/// Runs `controller` against `plant` from rest at `(f0, theta0)` for `duration_s` along `profile`.
fn run(
    controller: &CellModelSet,
    plant: &CellModelSet,
    scenario: String,
    (f0, theta0): (f64, f64),
    duration_s: f64,
    profile: Profile<'_>,
    cfg: &TwinConfig,
) -> Result<TwinRun, TwinError> {
    if controller.lifting != plant.lifting {
        return Err(TwinError::Mismatch { what: "lifting" });
    }
    if controller.control_period_s != plant.control_period_s {
        return Err(TwinError::Mismatch { what: "control period" });
    }
    let mut law = Law::new(controller)?;
    let mut plant = Plant::new(plant)?;
    let dt = law.dt;
    law.ctrl.reset(&[0.0]).map_err(|_| TwinError::Mismatch { what: "input dimension" })?;
    let mut x = [f0, f0, f0, theta0, theta0, theta0];
    // What the plant sees: the roll plus the disturbance.
    let mut xp = x;
    let mut out = TwinRun {
        scenario,
        max_force_n: f0,
        max_abs_roll_rad: theta0.abs(),
        max_roll_rate_rad_s: 0.0,
        longest_saturation_cycles: 0,
        rmse_n: 0.0,
        violation: None,
    };
    let (mut saturated_run, mut sse, mut scored) = (0u32, 0.0, 0usize);
    let steps = (duration_s / dt).round() as usize;
    for k in 0..steps {
        let t = k as f64 * dt;
        let (r, r_dot, score, _) = profile(t);
        let Some((u, saturated)) = law.step(&x, r, r_dot) else {
            out.violation = Some(format!("the controller refused a non-finite state at {t:.3} s"));
            break;
        };
        let delta_next = profile(t + dt).3;
        let delta = profile(t).3;
        let f_next = plant.next_force(&xp, u + delta_next - delta);
        let theta = x[3] + u;
        push(&mut x, f_next, theta);
        push(&mut xp, f_next, theta + delta_next);
        saturated_run = if saturated { saturated_run + 1 } else { 0 };
        out.longest_saturation_cycles = out.longest_saturation_cycles.max(saturated_run);
        out.max_force_n = out.max_force_n.max(f_next);
        out.max_abs_roll_rad = out.max_abs_roll_rad.max(theta.abs());
        out.max_roll_rate_rad_s = out.max_roll_rate_rad_s.max(u.abs() / dt);
        if score {
            let (r_next, ..) = profile(t + dt);
            sse += (f_next - r_next).powi(2);
            scored += 1;
        }
        out.violation = if !(f_next.is_finite() && theta.is_finite()) {
            Some(format!("the loop diverged at {t:.3} s"))
        } else if f_next > cfg.max_force_n {
            Some(format!("force {f_next:.2} N over the limit {:.2} N at {t:.3} s", cfg.max_force_n))
        } else if theta.abs() > cfg.max_roll_rad {
            Some(format!("roll {theta:.3} rad over the limit {:.3} rad at {t:.3} s", cfg.max_roll_rad))
        } else if saturated_run > cfg.max_saturated_cycles {
            Some(format!("input saturated for {saturated_run} cycles at {t:.3} s"))
        } else {
            None
        };
        if out.violation.is_some() {
            break;
        }
    }
    out.rmse_n = if scored > 0 { (sse / scored as f64).sqrt() } else { f64::INFINITY };
    Ok(out)
}

/// The roll disturbance `t` s into tracking: a stroke's worth of surface undulation, a sine of
/// `disturbance_rad` at `disturbance_hz`.
fn disturbance(t: f64, cfg: &TwinConfig) -> f64 {
    cfg.disturbance_rad * (2.0 * std::f64::consts::PI * cfg.disturbance_hz * t).sin()
}

/// Alignment from first contact to `target`, a hold, then tracking under a roll disturbance.
pub fn align_and_track(
    controller: &CellModelSet,
    plant: &CellModelSet,
    target: f64,
    cfg: &TwinConfig,
) -> Result<TwinRun, TwinError> {
    use std::f64::consts::PI;
    let (f0, ramp, hold, track) = (cfg.contact_force_n, cfg.align_ramp_s, cfg.align_hold_s, cfg.track_s);
    let profile = move |t: f64| {
        if t < ramp {
            let w = 0.5 - 0.5 * (PI * t / ramp).cos();
            let r_dot = (target - f0) * 0.5 * PI * (PI * t / ramp).sin() / ramp;
            (f0 + (target - f0) * w, r_dot, false, 0.0)
        } else {
            let tt = t - ramp - hold;
            (target, 0.0, tt >= 0.0, disturbance(tt.max(0.0), cfg))
        }
    };
    run(
        controller,
        plant,
        format!("align+track {target:.1} N"),
        (f0, 0.0),
        ramp + hold + track,
        &profile,
        cfg,
    )
}

/// Region `region` alone (controller and plant reduced to it) at its operating point: hold, step up by
/// `region_step_n`, step back.
pub fn region_alone(
    controller: &CellModelSet,
    plant: &CellModelSet,
    region: usize,
    cfg: &TwinConfig,
) -> Result<TwinRun, TwinError> {
    let alone = |s: &CellModelSet| {
        let mut one = s.clone();
        one.regions = s.regions.get(region).cloned().into_iter().collect();
        one
    };
    let (c, p) = (alone(controller), alone(plant));
    let Some(centre) = c.regions.first().map(|r| [r.centre[0], r.centre[1]]) else {
        return Err(TwinError::Mismatch { what: "regions" });
    };
    let (f_c, step, hold) = (centre[0], cfg.region_step_n, cfg.region_step_s);
    let profile = move |t: f64| {
        let r = if t >= hold && t < 2.0 * hold { f_c + step } else { f_c };
        (r, 0.0, true, disturbance(t, cfg))
    };
    run(&c, &p, format!("region {region}"), (f_c, centre[1]), 3.0 * hold, &profile, cfg)
}

/// The twin's verdict on a candidate set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinCheck {
    /// `None`: the candidate may be signed. Otherwise the first reason it may not.
    pub refusal: Option<String>,
    /// Candidate on the current plant, candidate on its own plant, current set on the candidate's plant,
    /// current set on its own plant, per scenario.
    pub runs: Vec<TwinComparison>,
}

/// One scenario run four ways.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinComparison {
    pub candidate_on_current: TwinRun,
    pub candidate_on_candidate: TwinRun,
    pub current_on_candidate: TwinRun,
    pub current_on_current: TwinRun,
}

impl TwinComparison {
    /// Relative judgement: on each plant, a limit the candidate breaks where the current set keeps it, or
    /// tracking worse than the current set where both keep every limit. A plant on which the current set
    /// itself breaks a limit says nothing about the candidate (the identified models are one-step
    /// predictors and not every scenario on them is a faithful cell); such runs are reported, not judged.
    fn refusal(&self, cfg: &TwinConfig) -> Option<String> {
        let name = &self.candidate_on_current.scenario;
        let plants = [
            ("current", &self.candidate_on_current, &self.current_on_current, cfg.old_plant_tolerance),
            ("refitted", &self.candidate_on_candidate, &self.current_on_candidate, cfg.tracking_tolerance),
        ];
        for (plant, cand, cur, _) in plants {
            if let (Some(v), None) = (&cand.violation, &cur.violation) {
                return Some(format!("{name} on the {plant} plant: {v} (the current set keeps the limits)"));
            }
        }
        for (plant, cand, cur, tol) in plants {
            if cand.violation.is_none()
                && cur.violation.is_none()
                && cand.rmse_n > cur.rmse_n * (1.0 + tol) + cfg.tracking_floor_n
            {
                return Some(format!(
                    "{name} on the {plant} plant: tracks worse than the current set ({:.3} N vs {:.3} N RMSE)",
                    cand.rmse_n, cur.rmse_n
                ));
            }
        }
        None
    }

    /// Whether the current set keeps every limit on both plants (the scenario can judge the candidate).
    pub fn informative(&self) -> bool {
        self.current_on_current.violation.is_none() || self.current_on_candidate.violation.is_none()
    }
}

fn compare(
    current: &CellModelSet,
    candidate: &CellModelSet,
    scenario: &dyn Fn(&CellModelSet, &CellModelSet) -> Result<TwinRun, TwinError>,
) -> Result<TwinComparison, TwinError> {
    Ok(TwinComparison {
        candidate_on_current: scenario(candidate, current)?,
        candidate_on_candidate: scenario(candidate, candidate)?,
        current_on_candidate: scenario(current, candidate)?,
        current_on_current: scenario(current, current)?,
    })
}

/// Runs region `region` alone, four ways.
pub fn check_region(
    current: &CellModelSet,
    candidate: &CellModelSet,
    region: usize,
    cfg: &TwinConfig,
) -> Result<TwinCheck, TwinError> {
    cfg.validate()?;
    if current.regions.len() != candidate.regions.len() {
        return Err(TwinError::Mismatch { what: "number of regions" });
    }
    let c = compare(current, candidate, &|ctrl, plant| region_alone(ctrl, plant, region, cfg))?;
    Ok(TwinCheck { refusal: c.refusal(cfg), runs: vec![c] })
}

/// Runs the whole candidate set through alignment and tracking at every target force, four ways; the
/// first refusal is kept, every run is reported.
pub fn check(
    current: &CellModelSet,
    candidate: &CellModelSet,
    cfg: &TwinConfig,
) -> Result<TwinCheck, TwinError> {
    cfg.validate()?;
    let mut out = TwinCheck { refusal: None, runs: Vec::new() };
    for &target in &cfg.target_forces_n {
        let c = compare(current, candidate, &|ctrl, plant| align_and_track(ctrl, plant, target, cfg))?;
        if out.refusal.is_none() {
            out.refusal = c.refusal(cfg);
        }
        out.runs.push(c);
    }
    Ok(out)
}

/// A refit after the twin: regions the twin refused alone are back at the current model; `set` is `None`
/// when no refitted region is left or the whole set failed (`refusal`).
#[derive(Debug, Clone)]
pub struct Screened {
    pub set: Option<CellModelSet>,
    pub regions: Vec<RegionRefit>,
    pub refusal: Option<String>,
    /// The whole-set check, when it ran.
    pub check: Option<TwinCheck>,
}

/// Screens a refit: each updated region alone ([`check_region`]; a refused one keeps the current model),
/// then the whole set ([`check`]). Only a set that passes both may be signed.
pub fn screen(current: &CellModelSet, refit: Refit, cfg: &TwinConfig) -> Result<Screened, TwinError> {
    let Refit { set, mut regions } = refit;
    let Some(mut set) = set else { return Ok(Screened { set: None, regions, refusal: None, check: None }) };
    let mut kept = Vec::new();
    for line in regions.iter_mut().filter(|l| l.updated) {
        let verdict = check_region(current, &set, line.region, cfg)?;
        match verdict.refusal {
            Some(why) => {
                set.regions[line.region] = current.regions[line.region].clone();
                line.updated = false;
                line.why = format!("closed-loop twin: {why}; kept the current model");
            }
            None => kept.push(line.region.to_string()),
        }
    }
    if kept.is_empty() {
        return Ok(Screened { set: None, regions, refusal: None, check: None });
    }
    set.provenance = format!("{}; closed-loop twin passed (regions {})", set.provenance, kept.join(","));
    set.validate().map_err(|source| TwinError::Set { which: "screened", source })?;
    let whole = check(current, &set, cfg)?;
    match whole.refusal.clone() {
        Some(why) => Ok(Screened { set: None, regions, refusal: Some(why), check: Some(whole) }),
        None => Ok(Screened { set: Some(set), regions, refusal: None, check: Some(whole) }),
    }
}

/// A model set of the cell's layout (the 6-state delay vector on the identity lifting) around a simple
/// plant `F' = a F + c theta + b u` (the roll shifted exactly), for tests of the twin and of learning.
#[doc(hidden)]
pub mod testing {
    use crate::control::{design_tracking_lqr, DareOptions, TrackingWeights};
    use crate::koopman::{LiftingSpec, ObservableSpec};
    use crate::linalg::DMat;
    use crate::models::{CellModelSet, RegionModel};
    use faer::Mat;

    /// The plant's (a, c, b): 10 N at a roll of 0.2 rad at rest (c / (1 - a) = 50 N/rad).
    pub const PLANT: (f64, f64, f64) = (0.95, 2.5, 1.5);

    /// Region `(A, B)` of the plant `(a, c, b)` on the delay state.
    pub fn region_ab(a: f64, c: f64, b: f64) -> (Mat<f64>, Mat<f64>) {
        let mut am = Mat::<f64>::zeros(6, 6);
        am[(0, 0)] = a;
        am[(0, 3)] = c;
        am[(1, 0)] = 1.0;
        am[(2, 1)] = 1.0;
        am[(3, 3)] = 1.0;
        am[(4, 3)] = 1.0;
        am[(5, 4)] = 1.0;
        let mut bm = Mat::<f64>::zeros(6, 1);
        bm[(0, 0)] = b;
        bm[(3, 0)] = 1.0;
        (am, bm)
    }

    /// A region at `centre` with model `(a, c, b)` and its designed gains.
    pub fn region(centre: [f64; 2], (a, c, b): (f64, f64, f64)) -> RegionModel {
        let (am, bm) = region_ab(a, c, b);
        let cm = Mat::from_fn(1, 6, |_, j| if j == 0 { 1.0 } else { 0.0 });
        let weights = TrackingWeights {
            q: Mat::from_fn(6, 6, |i, j| {
                if i == j {
                    if i == 0 {
                        1.0
                    } else {
                        1e-3
                    }
                } else {
                    0.0
                }
            }),
            q_integral: Mat::from_fn(1, 1, |_, _| 0.05),
            r: Mat::from_fn(1, 1, |_, _| 2e3),
        };
        let z0 = vec![centre[0], centre[0], centre[0], centre[1], centre[1], centre[1]];
        let g = design_tracking_lqr(
            am.as_ref(),
            bm.as_ref(),
            cm.as_ref(),
            &z0,
            &[0.0],
            &weights,
            &DareOptions::default(),
        )
        .expect("design");
        RegionModel {
            centre: centre.to_vec(),
            a: DMat::from_faer(am.as_ref()),
            b: DMat::from_faer(bm.as_ref()),
            c: DMat::from_faer(cm.as_ref()),
            z0,
            u0: vec![0.0],
            q: DMat::from_faer(weights.q.as_ref()),
            q_integral: DMat::from_faer(weights.q_integral.as_ref()),
            r: DMat::from_faer(weights.r.as_ref()),
            k: DMat::from_faer(g.k.as_ref()),
            k_r: DMat::from_faer(g.k_r.as_ref()),
            k_i: DMat::from_faer(g.k_i.as_ref()),
            validation_rmse_n: 0.1,
            validation_r2: 0.9,
        }
    }

    /// Transitions `(x, u, x')` of the plant `(a, c, b)` on the delay state under a random roll walk about
    /// `theta_mid` (+- 0.12 rad), with measurement noise `noise` (N) on the force.
    pub fn delay_transitions(
        (a, c, b): (f64, f64, f64),
        theta_mid: f64,
        n: usize,
        noise: f64,
        seed: u64,
    ) -> Vec<([f64; 6], f64, [f64; 6])> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let f0 = c * theta_mid / (1.0 - a);
        let mut x = [f0, f0, f0, theta_mid, theta_mid, theta_mid];
        (0..n)
            .map(|_| {
                // A random walk that leans back toward the middle, so the roll stays in its band.
                let u = rng.random_range(-0.004..0.004) - 0.02 * (x[3] - theta_mid);
                let f = a * x[0] + c * x[3] + b * u + noise * rng.random_range(-1.0..1.0);
                let next = [f, x[0], x[1], x[3] + u, x[3], x[4]];
                let t = (x, u, next);
                x = next;
                t
            })
            .collect()
    }

    /// Statistics of `data` on `set`, each transition filed under the region nearest to `(F, theta)`.
    pub fn learn_delay(
        set: &CellModelSet,
        data: &[([f64; 6], f64, [f64; 6])],
    ) -> crate::region_stats::SwabLearning {
        let mut l = crate::region_stats::SwabLearning::new(set);
        let s = &set.settings.scheduling_scale;
        for (x, u, xn) in data {
            let d = |i: usize| {
                let c = &set.regions[i].centre;
                ((x[0] - c[0]) / s[0]).powi(2) + ((x[3] - c[1]) / s[1]).powi(2)
            };
            let region = (0..set.regions.len()).min_by(|&i, &j| d(i).total_cmp(&d(j))).unwrap_or(0);
            l.push(set, region, x, &[*u], xn).expect("push");
        }
        l
    }

    /// Two regions (6 N and 12 N) on the plant `(a, c, b)`.
    pub fn delay_set(plant: (f64, f64, f64)) -> CellModelSet {
        crate::region_stats::testing::test_set(
            LiftingSpec { state_dim: 6, scaler: None, observables: vec![ObservableSpec::Identity] },
            vec![region([6.0, 0.12], plant), region([12.0, 0.24], plant)],
            vec![3.0, 0.1],
            0.004,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::testing::{delay_set, region, PLANT};
    use super::*;

    fn with_region(set: &CellModelSet, i: usize, plant: (f64, f64, f64)) -> CellModelSet {
        let mut s = set.clone();
        s.regions[i] = region([s.regions[i].centre[0], s.regions[i].centre[1]], plant);
        s
    }

    #[test]
    fn the_current_set_on_its_own_plant_aligns_and_tracks_inside_the_guard() {
        let set = delay_set(PLANT);
        let cfg = TwinConfig::default();
        for &f in &cfg.target_forces_n {
            let r = align_and_track(&set, &set, f, &cfg).unwrap();
            assert!(r.violation.is_none(), "{r:?}");
            // The disturbance (0.02 rad, 1 N of force at rest) is mostly taken out: the RMSE stays well
            // under a newton.
            assert!(r.rmse_n < 0.5 && r.rmse_n > 0.0, "{r:?}");
        }
        let same = check(&set, &set, &cfg).unwrap();
        assert_eq!(same.refusal, None, "{:?}", same.runs);
    }

    #[test]
    fn a_refit_with_a_wrong_input_gain_is_refused() {
        let set = delay_set(PLANT);
        // The refit believes the force 3x more sensitive to the roll than it is: on the plant in service its
        // gains are 3x too low, and under the stroke's disturbance it tracks worse than the current set
        // (measured: 0.060 N against 0.035 N RMSE at 10 N).
        let (a, c, b) = PLANT;
        let wrong = with_region(&set, 1, (a, c * 3.0, b * 3.0));
        let verdict = check(&set, &wrong, &TwinConfig::default()).unwrap();
        let why = verdict.refusal.expect("refused");
        assert!(why.contains("on the current plant: tracks worse"), "{why}");
        // The other way round (3x less sensitive: 3x too high gains) tracks worse on its own plant.
        let wrong = with_region(&set, 1, (a, c / 3.0, b / 3.0));
        let why = check(&set, &wrong, &TwinConfig::default()).unwrap().refusal.expect("refused");
        assert!(why.contains("on the refitted plant"), "{why}");
        // The region it did not touch passes alone.
        assert_eq!(check_region(&set, &wrong, 0, &TwinConfig::default()).unwrap().refusal, None);
    }

    #[test]
    fn a_refit_with_an_unstable_region_is_refused() {
        let set = delay_set(PLANT);
        // The refit's force model runs away (a > 1) and pushes the other way (c < 0).
        let unstable = with_region(&set, 1, (1.02, -0.5, 0.3));
        let verdict = check(&set, &unstable, &TwinConfig::default()).unwrap();
        let why = verdict.refusal.expect("refused");
        assert!(
            why.contains("on the current plant") && why.contains("the current set keeps the limits"),
            "{why}"
        );
        let alone = check_region(&set, &unstable, 1, &TwinConfig::default()).unwrap();
        assert!(alone.refusal.is_some(), "{alone:?}");
    }

    #[test]
    fn a_refit_that_tracks_the_new_plant_better_passes() {
        // The plant softened (30 % less force per roll): the current set tracks it worse than a refit that
        // knows it.
        let set = delay_set(PLANT);
        let (a, c, b) = PLANT;
        let soft = (a, c * 0.7, b * 0.7);
        let refit = with_region(&with_region(&set, 0, soft), 1, soft);
        let cfg = TwinConfig::default();
        let verdict = check(&set, &refit, &cfg).unwrap();
        assert_eq!(verdict.refusal, None, "{:?}", verdict.runs);
        let r = &verdict.runs[1];
        assert!(r.candidate_on_candidate.rmse_n < r.current_on_candidate.rmse_n, "{r:?}");
    }

    #[test]
    fn bad_settings_are_named() {
        let cfg = TwinConfig { target_forces_n: vec![30.0], ..TwinConfig::default() };
        let set = delay_set(PLANT);
        let e = check(&set, &set, &cfg).unwrap_err().to_string();
        assert!(e.contains("target_forces_n"), "{e}");
    }
}
