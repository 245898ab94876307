//! One swab as a [`CycleTask`]: approach, contact angle alignment (phase 1), zigzag tracking with force
//! regulation and centroid regulation (phase 2), retract. Every cycle reads the devices, calibrates, passes
//! the safety envelope, decides, passes the envelope again and sends one servo target. All buffers are
//! allocated in [`CycleTask::start`]; `cycle` does not allocate while the trace fits its reserved capacity.
//!
//! Control modes (the paper's switch between force and position control, framework figure): approach and
//! retract are position-controlled (the force loop is off); alignment is force-controlled with the TCP
//! held; tracking is hybrid — the plan drives the sponge's x, y while the force law drives the roll, with
//! the TCP height fixed where contact was found, so the roll alone sets the pressing depth through the
//! elastic handle.
//!
//! Centroid regulation (Algorithm 2) acts on two further motions, each on the axis it can reach: a *tilt*
//! of the face about its own centre (roll corrections accumulated, the TCP height compensated so the
//! pressing depth is the force loop's alone) moves the pressure centre across the roll axis; a set-point
//! *lead* along the planned motion ([`PathLead`]) takes out the sponge's friction lag, which lies along
//! the stroke and which no roll can move when the stroke runs along the roll axis.

use super::force::{ForceInput, ForceLaw};
use super::rt::{Cycle, CycleTask};
use super::safety::{Fault, Observation, SafetyConfig, SafetyEnvelope};
use crate::drivers::calibration::{ForceCalibration, PadCalibration};
use crate::hal::{nanos_to_secs, CellHardware, Nanos, Pose, ToolGeometry, PAD_CELLS};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use swab_common::contact::coverage::{CoverageGrid, GridSpec};
use swab_common::contact::fuzzy::{FuzzyEnParams, SlidingFuzzyEn, Tolerance};
use swab_common::contact::regulation::{
    PathLead, PathLeadConfig, RegulationInput, Regulator, RegulatorConfig,
};
use swab_common::contact::{centroid_error, centroid_pad, Contact};
use swab_common::plan::ZigzagPlan;

/// Parameters of a swab. Defaults follow the paper's setup (10 N target, 500 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct SwabConfig {
    /// Force to hold while swabbing, N.
    pub target_force_n: f64,
    /// Force that counts as contact during the approach, N.
    pub contact_threshold_n: f64,
    /// Height above the surface the approach starts from, m.
    pub approach_clearance_m: f64,
    /// Transit speed to the approach point, m/s.
    pub transit_speed_m_s: f64,
    /// Descent speed while looking for contact, m/s.
    pub approach_speed_m_s: f64,
    /// How far below the nominal surface the descent may go before giving up, m.
    pub approach_range_m: f64,
    /// Alignment: band around the target force, N, the time the force must stay in it, s, and the time limit, s.
    pub align_tolerance_n: f64,
    pub align_dwell_s: f64,
    pub align_timeout_s: f64,
    /// Time over which the force reference ramps from contact to target during alignment, s.
    pub align_ramp_s: f64,
    /// Lift after the swab, m, and its speed, m/s.
    pub retract_height_m: f64,
    pub retract_speed_m_s: f64,
    /// Run the centroid-based fuzzy force regulation (Algorithm 2) during tracking.
    pub centroid_regulation: bool,
    pub regulator: RegulatorConfig,
    /// Fuzzy Entropy of the centroid-error series (D in mm), window in pad frames.
    pub fuzzy_window: usize,
    /// Fuzzy Entropy tolerance r, absolute (mm^n with n = 2): the sliding estimator needs a fixed r; 0.3 is
    /// 0.2 x the ~1.5 mm SD of D seen on calm strokes of the simulated cell (Chen et al. 2007: r = 0.2 SD).
    pub fuzzy_r: f64,
    /// Pad cells below this (calibrated units) count as zero for the centroid and coverage.
    pub pad_cell_floor: f64,
    /// Pad total below this is "no contact".
    pub pad_contact_threshold: f64,
    /// Slow-down of the plan's clock at full path smoothing (0: never slow down).
    pub smoothing_slowdown: f64,
    /// Set-point lead along the motion (Algorithm 2, "modify trajectory"; see [`PathLead`]).
    pub path_lead: PathLeadConfig,
    /// Largest face tilt the centroid regulation may accumulate, rad (either way).
    pub max_tilt_rad: f64,
}

impl Default for SwabConfig {
    fn default() -> Self {
        Self {
            target_force_n: 10.0,
            contact_threshold_n: 0.8,
            approach_clearance_m: 0.01,
            transit_speed_m_s: 0.05,
            approach_speed_m_s: 0.01,
            approach_range_m: 0.03,
            align_tolerance_n: 0.5,
            align_dwell_s: 0.3,
            align_timeout_s: 8.0,
            align_ramp_s: 0.8,
            retract_height_m: 0.03,
            retract_speed_m_s: 0.03,
            centroid_regulation: true,
            regulator: RegulatorConfig::default(),
            fuzzy_window: 256,
            fuzzy_r: 0.3,
            pad_cell_floor: 0.05,
            pad_contact_threshold: 1.0,
            smoothing_slowdown: 0.5,
            path_lead: PathLeadConfig::default(),
            max_tilt_rad: 0.1,
        }
    }
}

/// What the tool does once aligned.
#[derive(Debug, Clone)]
pub enum Motion {
    /// Follow a zigzag plan.
    Zigzag(ZigzagPlan),
    /// Stay where contact was made and track a force reference for a while (the force-tracking experiments).
    Hold { duration_s: f64, reference: ForceReference },
}

/// A force reference over time, N (time from the start of the motion).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum ForceReference {
    Constant(f64),
    /// F0 + amp (sin(2 pi f t) + 1) / 2 (paper, force-tracking experiments).
    Sine {
        f0: f64,
        amp: f64,
        hz: f64,
    },
    /// F0 + amp (tri(f t) + 1) / 2 with tri a unit triangle wave starting at -1... rising through 0 like sine.
    Triangle {
        f0: f64,
        amp: f64,
        hz: f64,
    },
}

impl ForceReference {
    /// Value and first two derivatives at time t.
    pub fn eval(&self, t: f64) -> (f64, f64, f64) {
        use std::f64::consts::PI;
        match *self {
            ForceReference::Constant(f) => (f, 0.0, 0.0),
            ForceReference::Sine { f0, amp, hz } => {
                let w = 2.0 * PI * hz;
                (
                    f0 + amp * ((w * t).sin() + 1.0) / 2.0,
                    amp * w * (w * t).cos() / 2.0,
                    -amp * w * w * (w * t).sin() / 2.0,
                )
            }
            ForceReference::Triangle { f0, amp, hz } => {
                // Phase-aligned with the sine: 0 at t = 0, +1 at a quarter period, -1 at three quarters.
                let ph = (hz * t + 0.25).rem_euclid(1.0);
                let (tri, slope) =
                    if ph < 0.5 { (-1.0 + 4.0 * ph, 4.0 * hz) } else { (3.0 - 4.0 * ph, -4.0 * hz) };
                (f0 + amp * (tri + 1.0) / 2.0, amp * slope / 2.0, 0.0)
            }
        }
    }
    /// The value at t = 0 (where alignment must bring the force).
    pub fn start(&self) -> f64 {
        self.eval(0.0).0
    }
}

pub use swab_common::trace::{ControlMode, Phase, TraceRow};

/// Summary numbers of one swab.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SwabMetrics {
    /// Time spent tracking (phase 2), s.
    pub tracking_s: f64,
    /// Whole swab, first cycle to end of retract, s.
    pub total_s: f64,
    /// Alignment (phase 1) time, s.
    pub align_s: f64,
    /// Force error over phase 2 against the (unmodulated) reference: RMSE, MAE, max, N; mean |e| / ref, %.
    pub force_rmse_n: f64,
    pub force_mae_n: f64,
    pub force_max_ae_n: f64,
    pub force_error_pct: f64,
    /// Mean eq. D over phase 2 frames in contact, m.
    pub centroid_error_m: f64,
    /// Mean Fuzzy Entropy of the D series over phase 2.
    pub fuzzy_en: f64,
    /// Pad-measured coverage of the site, % and dose CV.
    pub coverage_pct: f64,
    pub dose_cv: f64,
    /// Roll corrections applied by the centroid regulation.
    pub roll_corrections: u32,
}

/// How a swab ended.
#[derive(Debug, Clone)]
pub struct SwabOutcome {
    /// None when the swab completed; the fault that stopped it otherwise (the swab is then incomplete).
    pub fault: Option<Fault>,
    /// The phase it was in when it ended or faulted.
    pub last_phase: Phase,
    pub metrics: SwabMetrics,
    pub trace: Vec<TraceRow>,
}

impl SwabOutcome {
    pub fn complete(&self) -> bool {
        self.fault.is_none()
    }
}

/// Everything a swab needs.
pub struct SwabTask {
    cfg: SwabConfig,
    motion: Motion,
    law: ForceLaw,
    calib: ForceCalibration,
    /// Pad raw counts to calibrated units per cell (`gain * max(raw - offset, 0)`): the cell's
    /// commissioning fit, or a uniform gain (to which the centroid is invariant).
    pad_cal: PadCalibration,
    geometry: ToolGeometry,
    safety_cfg: SafetyConfig,
    period: Nanos,
    // Run state.
    safety: Option<SafetyEnvelope>,
    phase: Phase,
    t0: Nanos,
    phase_t0: Nanos,
    start_xy: [f64; 2],
    site_origin: [f64; 2],
    interference: f64,
    tcp_z: f64,
    theta: f64,
    last_target: Option<Pose>,
    dwell_s: f64,
    contact_f: f64,
    plan_t: f64,
    smooth_xy: [f64; 2],
    regulator: Option<Regulator>,
    lead: Option<PathLead>,
    lead_offset: [f64; 2],
    tilt: f64,
    fuzzy: Option<SlidingFuzzyEn>,
    last_fuzzy: Option<f64>,
    last_pad_seq: Option<u32>,
    pad_forces: [[f64; PAD_CELLS]; PAD_CELLS],
    coverage: Option<CoverageGrid>,
    force_scale: f64,
    /// The reference over the force law's preview horizon, refilled each cycle (allocated once).
    r_future: Vec<f64>,
    trace: Vec<TraceRow>,
    // Metric sums over phase 2.
    n_track: u64,
    sum_e2: f64,
    sum_abs_e: f64,
    sum_rel_e: f64,
    max_abs_e: f64,
    sum_d: f64,
    n_d: u64,
    sum_fuzzy: f64,
    n_fuzzy: u64,
    roll_corrections: u32,
    align_s: f64,
    tracking_s: f64,
    fault_phase: Phase,
    stopped: bool,
    pad_origin_xy: [f64; 2],
    centre_offset: [f64; 2],
    offset_sum: [f64; 2],
    offset_n: u32,
    /// Telemetry for the recorder (`record::Tap`): one push per recorded cycle and per fault.
    tap: Option<crate::record::Tap>,
}

impl SwabTask {
    /// A swab over `motion` with the given force law and FSR calibration.
    pub fn new(
        cfg: SwabConfig,
        motion: Motion,
        law: ForceLaw,
        calib: ForceCalibration,
        geometry: ToolGeometry,
        safety_cfg: SafetyConfig,
        period: Nanos,
    ) -> Self {
        let r_future = vec![0.0; law.preview_horizon()];
        Self {
            cfg,
            motion,
            law,
            r_future,
            calib,
            // Without the cell's own fit: one gain for every cell (the centroid is invariant to it).
            pad_cal: PadCalibration::uniform(0.01, 0.0).expect("a finite, positive gain and a zero offset"),
            geometry,
            safety_cfg,
            period,
            safety: None,
            phase: Phase::Transit,
            t0: 0,
            phase_t0: 0,
            start_xy: [0.0; 2],
            site_origin: [0.0; 2],
            interference: 0.0,
            tcp_z: 0.0,
            theta: 0.0,
            last_target: None,
            dwell_s: 0.0,
            contact_f: 0.0,
            plan_t: 0.0,
            smooth_xy: [0.0; 2],
            regulator: None,
            lead: None,
            lead_offset: [0.0; 2],
            tilt: 0.0,
            fuzzy: None,
            last_fuzzy: None,
            last_pad_seq: None,
            pad_forces: [[0.0; PAD_CELLS]; PAD_CELLS],
            coverage: None,
            force_scale: 1.0,
            trace: Vec::new(),
            n_track: 0,
            sum_e2: 0.0,
            sum_abs_e: 0.0,
            sum_rel_e: 0.0,
            max_abs_e: 0.0,
            sum_d: 0.0,
            n_d: 0,
            sum_fuzzy: 0.0,
            n_fuzzy: 0,
            roll_corrections: 0,
            align_s: 0.0,
            tracking_s: 0.0,
            fault_phase: Phase::Transit,
            stopped: false,
            pad_origin_xy: [0.35, -0.05],
            centre_offset: [0.0; 2],
            offset_sum: [0.0; 2],
            offset_n: 0,
            tap: None,
        }
    }

    /// Streams every recorded cycle, new pad frame and fault into `tap` (never blocks; a full queue
    /// counts a drop).
    pub fn with_tap(mut self, tap: crate::record::Tap) -> Self {
        self.tap = Some(tap);
        self
    }

    /// Where the pad's corner is in the cell frame (m): the site is measured on it.
    pub fn with_pad_origin(mut self, origin: [f64; 2]) -> Self {
        self.pad_origin_xy = origin;
        self
    }

    /// Sets the pad's per-cell calibration (the cell's commissioning fit, `[hardware] pad_calibration`).
    pub fn with_pad_calibration(mut self, cal: PadCalibration) -> Self {
        self.pad_cal = cal;
        self
    }

    fn dt(&self) -> f64 {
        nanos_to_secs(self.period)
    }

    fn expected_cycles(&self) -> usize {
        let motion_s = match &self.motion {
            Motion::Zigzag(p) => p.duration() * (1.0 + self.cfg.smoothing_slowdown),
            Motion::Hold { duration_s, .. } => *duration_s,
        };
        let overhead = self.cfg.align_timeout_s + 10.0;
        ((motion_s + overhead) / self.dt()) as usize
    }

    /// The force reference during tracking at motion time t.
    fn reference(&self, t: f64) -> (f64, f64, f64) {
        match &self.motion {
            Motion::Zigzag(_) => (self.cfg.target_force_n, 0.0, 0.0),
            Motion::Hold { reference, .. } => reference.eval(t),
        }
    }

    /// The alignment reference at `elapsed` s into the phase and its rate: a smooth (cosine) ramp from the
    /// contact force to the target over `align_ramp_s`, then the target.
    fn align_reference(&self, elapsed: f64) -> (f64, f64) {
        use std::f64::consts::PI;
        let (from, to) = (self.contact_f, self.align_target());
        let ramp = (elapsed / self.cfg.align_ramp_s).min(1.0);
        let w = 0.5 - 0.5 * (PI * ramp).cos();
        let r_dot =
            if ramp < 1.0 { (to - from) * 0.5 * PI * (PI * ramp).sin() / self.cfg.align_ramp_s } else { 0.0 };
        (from + (to - from) * w, r_dot)
    }

    fn align_target(&self) -> f64 {
        match &self.motion {
            Motion::Zigzag(_) => self.cfg.target_force_n,
            Motion::Hold { reference, .. } => reference.start(),
        }
    }

    /// The TCP pose that puts the rigid tool's face centre at `xy` at the fixed TCP height, at roll `theta`.
    fn tcp_for(&self, xy: [f64; 2], theta: f64) -> Pose {
        let p = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta);
        Pose::new(Vector3::new(p.position.x, p.position.y, self.tcp_z), p.orientation)
    }

    /// [`Self::tcp_for`] with the face further tilted by `tilt` about its own centre: orientation at roll
    /// theta + tilt, the TCP moved so the rigid face centre stays where roll `theta` alone puts it (same
    /// xy, same depth), so the tilt changes the contact angle and not the pressing depth.
    fn tcp_for_tilted(&self, xy: [f64; 2], theta: f64, tilt: f64) -> Pose {
        if tilt == 0.0 {
            return self.tcp_for(xy, theta);
        }
        let plain = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta);
        let tilted = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta + tilt);
        let z = self.tcp_z + (tilted.position.z - plain.position.z);
        Pose::new(Vector3::new(tilted.position.x, tilted.position.y, z), tilted.orientation)
    }

    fn enter(&mut self, phase: Phase, now: Nanos) {
        self.phase = phase;
        self.phase_t0 = now;
    }

    fn finish(&mut self, now: Nanos, fault: Option<Fault>) -> SwabOutcome {
        let n = self.n_track.max(1) as f64;
        let coverage = self.coverage.as_mut().map(|c| c.finish());
        let metrics = SwabMetrics {
            tracking_s: self.tracking_s,
            total_s: nanos_to_secs(now.saturating_sub(self.t0)),
            align_s: self.align_s,
            force_rmse_n: (self.sum_e2 / n).sqrt(),
            force_mae_n: self.sum_abs_e / n,
            force_max_ae_n: self.max_abs_e,
            force_error_pct: 100.0 * self.sum_rel_e / n,
            centroid_error_m: if self.n_d > 0 { self.sum_d / self.n_d as f64 } else { 0.0 },
            fuzzy_en: if self.n_fuzzy > 0 { self.sum_fuzzy / self.n_fuzzy as f64 } else { 0.0 },
            coverage_pct: coverage.map(|c| 100.0 * c.covered_fraction).unwrap_or(0.0),
            dose_cv: coverage.and_then(|c| c.dose_cv).unwrap_or(0.0),
            roll_corrections: self.roll_corrections,
        };
        let last_phase = if fault.is_some() { self.fault_phase } else { Phase::Retract };
        SwabOutcome { fault, last_phase, metrics, trace: std::mem::take(&mut self.trace) }
    }
}

/// What the centroid regulation made of one pad frame.
#[derive(Debug, Clone, Copy, Default)]
struct RegulationStep {
    centroid: Option<[f64; 2]>,
    d: Option<f64>,
    roll_correction: f64,
    force_factor: f64,
    smoothing: f64,
    misaligned: bool,
    unstable: bool,
}

/// How long devices may stay silent at the start of a swab before it is a fault.
const STARTUP_GRACE: Nanos = 100_000_000;

/// What one cycle measured, calibrated and checked.
struct Measured {
    tcp: Pose,
    force_n: f64,
    new_pad_frame: bool,
}

impl SwabTask {
    fn measure<H: CellHardware>(&mut self, hw: &mut H, now: Nanos) -> Result<Measured, Fault> {
        use super::safety::Source;
        let arm = hw.read_state().map_err(|_| Fault::Device { sensor: Source::Arm })?;
        let fs = hw.read_force().map_err(|_| Fault::Device { sensor: Source::ForceCell })?;
        let pad = hw.read_frame().map_err(|_| Fault::Device { sensor: Source::Pad })?;
        let force_n = if self.calib.in_range(fs.adc) { self.calib.newtons(fs.adc) } else { f64::INFINITY };
        let obs = Observation {
            now,
            tcp: arm.tcp,
            arm_stamp: arm.stamp,
            safety_mode: arm.safety_mode,
            force_n,
            force_stamp: fs.stamp,
            pad_stamp: Some(pad.stamp),
        };
        let safety = self.safety.as_mut().expect("started");
        safety.check_observation(&obs)?;
        let new_pad_frame = self.last_pad_seq != Some(pad.seq);
        if new_pad_frame {
            self.last_pad_seq = Some(pad.seq);
            self.pad_cal.apply(&pad, &mut self.pad_forces);
        }
        Ok(Measured { tcp: arm.tcp, force_n, new_pad_frame })
    }

    /// Centroid regulation on a new pad frame: returns (centroid, D, roll correction, force factor, smoothing).
    fn regulate(&mut self, plan_xy: [f64; 2], plan_v: [f64; 2]) -> Result<RegulationStep, Fault> {
        let contact = centroid_pad(&self.pad_forces, self.cfg.pad_cell_floor, self.cfg.pad_contact_threshold)
            .map_err(|_| Fault::NonFinite { sensor: super::safety::Source::Pad })?;
        let (centroid, d, error) = match contact {
            Contact::Touching(c) => {
                let target = [plan_xy[0] + self.centre_offset[0], plan_xy[1] + self.centre_offset[1]];
                let (d, e) = centroid_error(&c, target[0], target[1]);
                (Some([c.x, c.y]), Some(d), Some(e))
            }
            Contact::None { .. } => (None, None, None),
        };
        if let (Some(d), Some(f)) = (d, self.fuzzy.as_mut()) {
            if let Ok(Some(v)) = f.push(d * 1e3) {
                self.last_fuzzy = Some(v);
            }
        }
        if !self.cfg.centroid_regulation {
            return Ok(RegulationStep {
                centroid,
                d,
                roll_correction: 0.0,
                force_factor: 1.0,
                smoothing: 0.0,
                misaligned: false,
                unstable: false,
            });
        }
        if let Some(lead) = self.lead.as_mut() {
            self.lead_offset = lead.step(error, plan_v).map_err(|_| Fault::Controller)?;
        }
        let reg = self.regulator.as_mut().expect("started");
        // The roll axis (tool +y) lies along base -Y at nominal: psi = pi/2 from site +x.
        let target = [plan_xy[0] + self.centre_offset[0], plan_xy[1] + self.centre_offset[1]];
        let input = RegulationInput {
            contact,
            target,
            roll_axis_angle: std::f64::consts::FRAC_PI_2,
            fuzzy_en: self.last_fuzzy,
        };
        let dec = reg.step(&input).map_err(|_| Fault::Controller)?;
        Ok(RegulationStep {
            centroid,
            d,
            roll_correction: dec.roll_correction,
            force_factor: dec.force_factor,
            smoothing: dec.path_smoothing,
            misaligned: dec.misaligned,
            unstable: dec.unstable,
        })
    }

    /// The desired centroid C* (eq. D) is where the pressure centre sits when the tool is aligned and at
    /// rest: the pad is averaged over the alignment dwell and its offset from the sponge's nominal centre is
    /// kept for the swab. (The paper leaves C* as "the ideal centroid"; a fixed geometric centre would count
    /// the tool's static rake and rim as error.)
    fn accumulate_centre(&mut self, nominal: [f64; 2]) {
        if let Ok(Contact::Touching(c)) =
            centroid_pad(&self.pad_forces, self.cfg.pad_cell_floor, self.cfg.pad_contact_threshold)
        {
            self.offset_sum[0] += c.x - nominal[0];
            self.offset_sum[1] += c.y - nominal[1];
            self.offset_n += 1;
        }
    }

    fn send<H: CellHardware>(&mut self, hw: &mut H, target: &Pose) -> Result<(), Fault> {
        let safety = self.safety.as_mut().expect("started");
        let sent = safety.check_command(target)?;
        hw.servo(&sent).map_err(|_| Fault::Device { sensor: super::safety::Source::Arm })?;
        self.last_target = Some(sent);
        Ok(())
    }

    /// Moves the target toward `goal` by at most `speed * dt`; true when there.
    fn step_toward(&self, from: &Pose, goal: &Pose, speed: f64) -> (Pose, bool) {
        let d = goal.position - from.position;
        let max = speed * self.dt();
        if d.norm() <= max {
            (*goal, true)
        } else {
            (Pose::new(from.position + d * (max / d.norm()), goal.orientation), false)
        }
    }

    /// Records a position-controlled cycle (transit, approach, retract): no force reference, no region.
    fn record_position(&mut self, now: Nanos, m: &Measured, plan_xy: [f64; 2]) {
        self.record(
            now,
            ControlMode::Position,
            m.force_n,
            0.0,
            &m.tcp,
            plan_xy,
            0,
            1.0,
            None,
            None,
            (false, false),
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        now: Nanos,
        mode: ControlMode,
        f: f64,
        f_ref: f64,
        tcp: &Pose,
        plan_xy: [f64; 2],
        region: usize,
        beta: f64,
        centroid: Option<[f64; 2]>,
        d: Option<f64>,
        flags: (bool, bool),
    ) {
        let row = TraceRow {
            t_s: nanos_to_secs(now.saturating_sub(self.t0)),
            phase: self.phase,
            mode,
            force_n: f,
            force_ref_n: f_ref,
            roll_rad: self.theta,
            tcp: [tcp.position.x, tcp.position.y, tcp.position.z],
            plan_xy,
            region,
            beta,
            centroid,
            centroid_error_m: d,
            fuzzy_en: self.last_fuzzy,
            misaligned: flags.0,
            unstable: flags.1,
            tilt_rad: self.tilt,
            lead_m: self.lead.as_ref().map_or(0.0, |l| l.lead_m()),
        };
        if let Some(tap) = self.tap.as_mut() {
            tap.cycle(now.saturating_sub(self.t0), &row, tcp, self.last_pad_seq, &self.pad_forces);
        }
        if self.trace.len() < self.trace.capacity() {
            self.trace.push(row);
        }
    }

    fn run_cycle<H: CellHardware>(
        &mut self,
        hw: &mut H,
        now: Nanos,
        abort: bool,
    ) -> Result<Option<()>, Fault> {
        if abort {
            return Err(Fault::Aborted);
        }
        // Devices that have produced no sample yet get a short grace period at start (100 ms); nothing is
        // commanded meanwhile.
        if self.last_target.is_none() && now.saturating_sub(self.t0) < STARTUP_GRACE {
            let ready = hw.read_force().is_ok() && hw.read_frame().is_ok() && hw.read_state().is_ok();
            if !ready {
                return Ok(None);
            }
        }
        let m = self.measure(hw, now)?;
        let dt = self.dt();
        let elapsed = nanos_to_secs(now.saturating_sub(self.phase_t0));
        let site_xy = |xy: [f64; 2], o: [f64; 2]| [xy[0] - o[0], xy[1] - o[1]];
        match self.phase {
            Phase::Transit => {
                let goal =
                    self.geometry.tcp_pose_for_sponge(self.start_xy, -self.cfg.approach_clearance_m, 0.0);
                let from = self.last_target.unwrap_or(m.tcp);
                let (t, there) = self.step_toward(&from, &goal, self.cfg.transit_speed_m_s);
                self.send(hw, &t)?;
                self.record_position(now, &m, site_xy(self.start_xy, self.site_origin));
                if there {
                    self.interference = -self.cfg.approach_clearance_m;
                    self.enter(Phase::Approach, now);
                }
            }
            Phase::Approach => {
                if m.force_n > self.cfg.contact_threshold_n {
                    self.tcp_z = self.last_target.map(|p| p.position.z).unwrap_or(m.tcp.position.z);
                    self.contact_f = m.force_n;
                    self.theta = 0.0;
                    self.law.reset(m.force_n, self.theta);
                    self.enter(Phase::Align, now);
                    return Ok(None);
                }
                self.interference += self.cfg.approach_speed_m_s * dt;
                if self.interference > self.cfg.approach_range_m {
                    return Err(Fault::NoContact);
                }
                let t = self.geometry.tcp_pose_for_sponge(self.start_xy, self.interference, 0.0);
                self.send(hw, &t)?;
                self.record_position(now, &m, site_xy(self.start_xy, self.site_origin));
            }
            Phase::Align => {
                let target = self.align_target();
                let ramp = (elapsed / self.cfg.align_ramp_s).min(1.0);
                let (r, r_dot) = self.align_reference(elapsed);
                for j in 0..self.r_future.len() {
                    self.r_future[j] = self.align_reference(elapsed + (j + 1) as f64 * dt).0;
                }
                let out = self.force_step(&m, r, r_dot, 0.0)?;
                let pose = self.tcp_for(self.start_xy, out.theta);
                self.theta = out.theta;
                self.send(hw, &pose)?;
                self.record(
                    now,
                    ControlMode::Force,
                    m.force_n,
                    r,
                    &m.tcp,
                    site_xy(self.start_xy, self.site_origin),
                    out.region,
                    out.beta,
                    None,
                    None,
                    (false, false),
                );
                if ramp >= 1.0 && (m.force_n - target).abs() <= self.cfg.align_tolerance_n {
                    self.dwell_s += dt;
                    if m.new_pad_frame {
                        self.accumulate_centre(site_xy(self.start_xy, self.site_origin));
                    }
                } else {
                    self.dwell_s = 0.0;
                }
                if self.dwell_s >= self.cfg.align_dwell_s {
                    self.align_s = elapsed;
                    if self.offset_n > 0 {
                        let n = self.offset_n as f64;
                        self.centre_offset = [self.offset_sum[0] / n, self.offset_sum[1] / n];
                    }
                    self.plan_t = 0.0;
                    self.smooth_xy = self.start_xy;
                    self.safety.as_mut().expect("started").reset_monitors();
                    self.enter(Phase::Track, now);
                } else if elapsed > self.cfg.align_timeout_s {
                    return Err(Fault::AlignmentTimeout);
                }
            }
            Phase::Track => {
                let t_motion = self.plan_t;
                let (done, plan_xy_cell, plan_v) = match &self.motion {
                    Motion::Zigzag(plan) => {
                        let sp = plan.at(t_motion.min(plan.duration()));
                        (t_motion >= plan.duration(), sp.cell_xy(plan), [sp.vx, sp.vy])
                    }
                    Motion::Hold { duration_s, .. } => (t_motion >= *duration_s, self.start_xy, [0.0; 2]),
                };
                let plan_site = site_xy(plan_xy_cell, self.site_origin);
                let RegulationStep {
                    centroid,
                    d,
                    roll_correction: roll_corr,
                    force_factor: factor,
                    smoothing,
                    misaligned: mis,
                    unstable: unst,
                } = if m.new_pad_frame {
                    self.regulate(plan_site, plan_v)?
                } else {
                    RegulationStep { force_factor: self.force_scale, ..RegulationStep::default() }
                };
                if m.new_pad_frame {
                    self.force_scale = factor;
                    if let Some(d) = d {
                        self.sum_d += d;
                        self.n_d += 1;
                    }
                    if let Some(v) = self.last_fuzzy {
                        self.sum_fuzzy += v;
                        self.n_fuzzy += 1;
                    }
                    let pad_origin = site_xy(self.pad_origin_xy, self.site_origin);
                    if let Some(cov) = self.coverage.as_mut() {
                        let _ = cov.add_pad_frame(
                            &self.pad_forces,
                            pad_origin,
                            self.cfg.pad_cell_floor * 4.0,
                            0.01,
                        );
                    }
                }
                let (r, r_dot, r_ddot) = self.reference(t_motion);
                // The reference ahead, on the plan's clock as it runs this cycle (slowed while smoothing).
                let rate = 1.0 - self.cfg.smoothing_slowdown * smoothing.clamp(0.0, 1.0);
                for j in 0..self.r_future.len() {
                    let t = t_motion + (j + 1) as f64 * dt * rate;
                    self.r_future[j] = self.reference(t).0 * self.force_scale;
                }
                let e = m.force_n - r;
                self.n_track += 1;
                self.sum_e2 += e * e;
                self.sum_abs_e += e.abs();
                self.sum_rel_e += e.abs() / r.abs().max(1e-9);
                self.max_abs_e = self.max_abs_e.max(e.abs());
                let out = self.force_step(
                    &m,
                    r * self.force_scale,
                    r_dot * self.force_scale,
                    r_ddot * self.force_scale,
                )?;
                if roll_corr != 0.0 {
                    self.roll_corrections += 1;
                }
                self.theta = out.theta;
                // Roll corrections accumulate into the face tilt (module doc), bounded.
                self.tilt = (self.tilt + roll_corr).clamp(-self.cfg.max_tilt_rad, self.cfg.max_tilt_rad);
                // Path smoothing (Algorithm 2, FuzzyEn high): low-pass the set-point and slow the plan's clock.
                // The lead (zero without regulation) moves the set-point ahead of the plan along the motion.
                let a = if m.new_pad_frame { smoothing } else { 0.0 };
                let goal = [plan_xy_cell[0] + self.lead_offset[0], plan_xy_cell[1] + self.lead_offset[1]];
                self.smooth_xy = [
                    a * self.smooth_xy[0] + (1.0 - a) * goal[0],
                    a * self.smooth_xy[1] + (1.0 - a) * goal[1],
                ];
                let pose = self.tcp_for_tilted(self.smooth_xy, self.theta, self.tilt);
                self.send(hw, &pose)?;
                self.record(
                    now,
                    ControlMode::Hybrid,
                    m.force_n,
                    r,
                    &m.tcp,
                    plan_site,
                    out.region,
                    out.beta,
                    centroid,
                    d,
                    (mis, unst),
                );
                self.plan_t += dt * (1.0 - self.cfg.smoothing_slowdown * smoothing.clamp(0.0, 1.0));
                self.tracking_s += dt;
                if done {
                    self.enter(Phase::Retract, now);
                }
            }
            Phase::Retract => {
                let from = self.last_target.unwrap_or(m.tcp);
                let xy = self.smooth_xy;
                let goal = self.geometry.tcp_pose_for_sponge(xy, -self.cfg.retract_height_m, 0.0);
                // Roll back first while lifting: the safety envelope limits the roll rate.
                let (t, there) = self.step_toward(&from, &goal, self.cfg.retract_speed_m_s);
                self.send(hw, &t)?;
                self.record_position(now, &m, site_xy(xy, self.site_origin));
                let roll_left = (from.orientation.inverse() * goal.orientation).angle();
                if there && roll_left < 1e-6 {
                    return Ok(Some(()));
                }
            }
            Phase::Faulted => unreachable!("handled by cycle"),
        }
        Ok(None)
    }

    fn force_step(
        &mut self,
        m: &Measured,
        r: f64,
        r_dot: f64,
        r_ddot: f64,
    ) -> Result<super::force::ForceOutput, Fault> {
        let orientation = ToolGeometry::orientation(self.theta);
        let inp = ForceInput {
            r,
            r_dot,
            r_ddot,
            r_future: &self.r_future,
            f: m.force_n,
            theta: self.theta,
            orientation,
        };
        let out = self.law.step(&inp)?;
        let safety = self.safety.as_mut().expect("started");
        safety.note_saturation(out.saturated)?;
        Ok(out)
    }
}

impl<H: CellHardware> CycleTask<H> for SwabTask {
    type Outcome = SwabOutcome;

    fn start(&mut self, hw: &mut H, now: Nanos) {
        self.t0 = now;
        self.phase_t0 = now;
        self.trace = Vec::with_capacity(self.expected_cycles());
        let nominal = ToolGeometry::nominal_orientation();
        self.safety = Some(
            SafetyEnvelope::new(self.safety_cfg.clone(), self.period, nominal)
                .expect("validated at construction"),
        );
        self.regulator = Regulator::new(self.cfg.regulator).ok();
        self.lead = PathLead::new(self.cfg.path_lead).ok();
        let params = FuzzyEnParams { r: Tolerance::Absolute(self.cfg.fuzzy_r), ..FuzzyEnParams::default() };
        self.fuzzy = SlidingFuzzyEn::new(self.cfg.fuzzy_window, &params).ok();
        let (origin, start) = match &self.motion {
            Motion::Zigzag(plan) => (plan.spec().site_origin, plan.at(0.0).cell_xy(plan)),
            Motion::Hold { .. } => {
                (self.pad_origin_xy, [self.pad_origin_xy[0] + 0.05, self.pad_origin_xy[1] + 0.05])
            }
        };
        self.site_origin = origin;
        self.start_xy = start;
        self.coverage = CoverageGrid::new(GridSpec::default()).ok();
        let _ = hw;
    }

    fn cycle(&mut self, hw: &mut H, now: Nanos, abort: bool) -> Cycle<SwabOutcome> {
        if self.phase == Phase::Faulted {
            let safety = self.safety.as_mut().expect("started");
            match safety.retract_target() {
                Some(t) if !self.stopped => {
                    if hw.servo(&t).is_err() {
                        let _ = hw.protective_stop();
                        self.stopped = true;
                    }
                    Cycle::Continue
                }
                _ => {
                    if safety.retract_target().is_none() && self.last_target.is_none() && !self.stopped {
                        let _ = hw.protective_stop();
                    }
                    let f = safety.fault();
                    Cycle::Done(self.finish(now, f))
                }
            }
        } else {
            match self.run_cycle(hw, now, abort) {
                Ok(None) => Cycle::Continue,
                Ok(Some(())) => Cycle::Done(self.finish(now, None)),
                Err(f) => {
                    if let Some(tap) = self.tap.as_mut() {
                        tap.safety(now.saturating_sub(self.t0), self.phase, f);
                    }
                    let safety = self.safety.as_mut().expect("started");
                    safety.latch(f);
                    self.fault_phase = self.phase;
                    self.phase = Phase::Faulted;
                    if safety.retract_target().is_none() {
                        // No trusted pose to retract from: stop the robot instead of moving on bad data.
                        let _ = hw.protective_stop();
                        self.stopped = true;
                    }
                    Cycle::Continue
                }
            }
        }
    }
}
