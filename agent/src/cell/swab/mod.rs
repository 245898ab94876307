//! One swab as a [`CycleTask`]: transit, approach, contact angle alignment (phase 1), zigzag tracking with
//! force regulation and centroid regulation (phase 2), retract — an explicit phase machine
//! ([`PhaseState`]: an enum carrying each phase's own data, one file per phase). Every cycle reads the
//! devices, calibrates, passes the safety envelope, decides, passes the envelope again and sends one servo
//! target.
//!
//! The configuration is validated in [`SwabTask::new`] (every part is built there once, so a bad setting is
//! a [`SwabError`], never a panic on the real-time thread); [`CycleTask::start`] builds the run's state
//! afresh and reserves the trace; `cycle` does not allocate while the trace fits its reserved capacity.
//!
//! Control modes (the paper's switch between force and position control, framework figure): approach and
//! retract are position-controlled (the force loop is off); alignment is force-controlled with the TCP
//! held; tracking is hybrid — the plan drives the sponge's x, y while the force law drives the roll, with
//! the TCP height fixed where contact was found, so the roll alone sets the pressing depth through the
//! elastic handle.
//!
//! Centroid regulation (Algorithm 2, [`centroid`]) acts on two further motions, each on the axis it can
//! reach: a *tilt* of the face about its own centre (roll corrections accumulated, the TCP height
//! compensated so the pressing depth is the force loop's alone) moves the pressure centre across the roll
//! axis; a set-point *lead* along the planned motion
//! ([`PathLead`](swab_common::contact::regulation::PathLead)) takes out the sponge's friction lag,
//! which lies along the stroke and which no roll can move when the stroke runs along the roll axis.
//!
//! # Layout
//! - this file: the configuration, the task, the devices' side of a cycle ([`CellIo`]), the force loop
//!   ([`ForceLoop`]) and the context a phase's cycle gets ([`Cx`]);
//! - [`transit`], [`approach`], [`align`], [`track`], [`retract`]: one phase each, its data and its cycle;
//! - [`centroid`]: the centroid loop; [`metrics`]: the tracking metrics; [`trace`]: the trace sink.
//!
//! Dependencies point one way: the recorder (`crate::record`) consumes what this module produces (the
//! [`crate::cell::tap`], [`SwabOutcome`]); nothing in `cell` imports `record`, and nothing here imports the
//! simulator.

mod align;
mod approach;
mod centroid;
mod metrics;
mod retract;
mod story;
mod trace;
mod track;
mod transit;

use super::estimate::{EstimateError, ForceEstimateConfig, ForceEstimator, PadForceCalibration};
use super::force::{ForceInput, ForceLaw, ForceOutput};
use super::rt::{Cycle, CycleTask};
use super::safety::{Fault, Observation, SafetyConfig, SafetyConfigError, SafetyEnvelope, Source};
use super::tap::Tap;
use crate::drivers::calibration::{ForceCalibration, PadCalibration};
use crate::drivers::DriverError;
use crate::hal::{nanos_to_secs, CellHardware, Nanos, Pose, ToolGeometry, PAD_CELLS};
use centroid::{CentroidLoop, PadForces};
use metrics::TrackingMetrics;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use swab_common::contact::regulation::{PathLeadConfig, RegulatorConfig};
use swab_common::contact::ContactError;
use swab_common::plan::ZigzagPlan;
use trace::TraceSink;

pub use metrics::SwabMetrics;
pub use story::{FaultAction, FaultReport, PhaseChange, PhaseLog, MAX_PHASE_CHANGES};
pub use swab_common::trace::{ControlMode, Phase, TraceRow};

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
    /// The wetness-aware force estimate the laws track ([`crate::cell::estimate`]); it learns only once
    /// the task has a pad force calibration ([`SwabTask::with_pad_force_calibration`]).
    pub force_estimate: ForceEstimateConfig,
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
            force_estimate: ForceEstimateConfig::default(),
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

/// What is wrong with a swab's configuration; [`SwabTask::new`] refuses it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SwabError {
    #[error("swab safety envelope: {0}")]
    Safety(#[from] SafetyConfigError),
    #[error("swab.regulator: {0} (fix the centroid regulator's settings)")]
    Regulator(#[source] ContactError),
    #[error("swab.path_lead: {0} (fix the set-point lead's settings)")]
    PathLead(#[source] ContactError),
    #[error("swab.fuzzy_window / fuzzy_r: {0} (a window of at least a few frames and a positive r)")]
    FuzzyEn(#[source] ContactError),
    #[error("coverage grid: {0}")]
    Coverage(#[source] ContactError),
    #[error("pad calibration: {0}")]
    PadCalibration(#[source] DriverError),
    #[error("control period must be positive, got {0} ns")]
    Period(Nanos),
    #[error("swab.force_estimate: {0}")]
    Estimate(#[from] EstimateError),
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
    /// The phases it went through, with when each began.
    pub phases: PhaseLog,
    /// What the fault was, where, and what the cell did (with [`fault`](Self::fault)).
    pub fault_report: Option<FaultReport>,
}

impl SwabOutcome {
    pub fn complete(&self) -> bool {
        self.fault.is_none()
    }
}

/// The phase a swab is in, with that phase's own data.
enum PhaseState {
    Transit(transit::Transit),
    Approach(approach::Approach),
    Align(align::Align),
    Track(track::Track),
    Retract(retract::Retract),
    /// A fault is latched: retracting from the last trusted pose (or stopped), then done.
    Faulted {
        /// The phase the fault was raised in.
        during: Phase,
        /// The protective stop was requested (no further motion).
        stopped: bool,
    },
}

impl PhaseState {
    fn phase(&self) -> Phase {
        match self {
            PhaseState::Transit(_) => Phase::Transit,
            PhaseState::Approach(_) => Phase::Approach,
            PhaseState::Align(_) => Phase::Align,
            PhaseState::Track(_) => Phase::Track,
            PhaseState::Retract(_) => Phase::Retract,
            PhaseState::Faulted { .. } => Phase::Faulted,
        }
    }
}

/// What a phase's cycle decided.
enum Next {
    Stay,
    Enter(PhaseState),
    Done,
}

/// What stays fixed over a swab.
struct Setup {
    cfg: SwabConfig,
    motion: Motion,
    geometry: ToolGeometry,
    safety_cfg: SafetyConfig,
    period: Nanos,
    /// Where the pad's corner is in the cell frame (m): the site is measured on it.
    pad_origin_xy: [f64; 2],
    /// The site frame's origin and the sponge's start, cell frame (m), fixed in `start`.
    site_origin: [f64; 2],
    start_xy: [f64; 2],
}

impl Setup {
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

    /// The force alignment brings the contact to.
    fn align_target(&self) -> f64 {
        match &self.motion {
            Motion::Zigzag(_) => self.cfg.target_force_n,
            Motion::Hold { reference, .. } => reference.start(),
        }
    }

    /// A cell-frame point in the site frame.
    fn site_xy(&self, xy: [f64; 2]) -> [f64; 2] {
        [xy[0] - self.site_origin[0], xy[1] - self.site_origin[1]]
    }

    /// The TCP pose that puts the rigid tool's face centre at `xy` at TCP height `tcp_z`, at roll `theta`.
    fn tcp_for(&self, tcp_z: f64, xy: [f64; 2], theta: f64) -> Pose {
        let p = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta);
        Pose::new(Vector3::new(p.position.x, p.position.y, tcp_z), p.orientation)
    }

    /// [`Self::tcp_for`] with the face further tilted by `tilt` about its own centre: orientation at roll
    /// theta + tilt, the TCP moved so the rigid face centre stays where roll `theta` alone puts it (same
    /// xy, same depth), so the tilt changes the contact angle and not the pressing depth.
    fn tcp_for_tilted(&self, tcp_z: f64, xy: [f64; 2], theta: f64, tilt: f64) -> Pose {
        if tilt == 0.0 {
            return self.tcp_for(tcp_z, xy, theta);
        }
        let plain = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta);
        let tilted = self.geometry.tcp_pose_for_sponge(xy, 0.0, theta + tilt);
        let z = tcp_z + (tilted.position.z - plain.position.z);
        Pose::new(Vector3::new(tilted.position.x, tilted.position.y, z), tilted.orientation)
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
}

/// What one cycle measured, calibrated and checked.
struct Measured {
    tcp: Pose,
    /// The force the laws track: the wetness-aware estimate ([`ForceEstimator`]), the calibrated FSR
    /// reading when it is off.
    force_n: f64,
    new_pad_frame: bool,
}

/// The devices' side of a cycle: calibration, the safety envelope on everything read and sent, the last
/// command and the latest pad frame.
struct CellIo {
    calib: ForceCalibration,
    /// Pad raw counts to calibrated units per cell (`gain * max(raw - offset, 0)`): the cell's
    /// commissioning fit, or a uniform gain (to which the centroid is invariant).
    pad_cal: PadCalibration,
    safety: SafetyEnvelope,
    /// The FSR corrected online from the pad's total force.
    estimator: ForceEstimator,
    last_target: Option<Pose>,
    last_pad_seq: Option<u32>,
    pad_forces: PadForces,
}

impl CellIo {
    fn measure<H: CellHardware>(&mut self, hw: &mut H, now: Nanos) -> Result<Measured, Fault> {
        let arm = hw.read_state().map_err(|_| Fault::Device { sensor: Source::Arm })?;
        let fs = hw.read_force().map_err(|_| Fault::Device { sensor: Source::ForceCell })?;
        let pad = hw.read_frame().map_err(|_| Fault::Device { sensor: Source::Pad })?;
        let fsr_n = if self.calib.in_range(fs.adc) { self.calib.newtons(fs.adc) } else { f64::INFINITY };
        // The force limit sees the larger of the FSR and the estimate; a non-finite FSR is refused as such.
        let checked_n = if fsr_n.is_finite() { fsr_n.max(self.estimator.estimate(fsr_n)) } else { fsr_n };
        let obs = Observation {
            now,
            tcp: arm.tcp,
            arm_stamp: arm.stamp,
            safety_mode: arm.safety_mode,
            force_n: checked_n,
            force_stamp: fs.stamp,
            pad_stamp: Some(pad.stamp),
        };
        self.safety.check_observation(&obs)?;
        // Only checked samples reach the estimator.
        self.estimator.fsr(fs.stamp, fsr_n);
        let new_pad_frame = self.last_pad_seq != Some(pad.seq);
        if new_pad_frame {
            self.last_pad_seq = Some(pad.seq);
            self.pad_cal.apply(&pad, &mut self.pad_forces);
            self.estimator.pad_frame(&pad);
        }
        Ok(Measured { tcp: arm.tcp, force_n: self.estimator.estimate(fsr_n), new_pad_frame })
    }

    fn send<H: CellHardware>(&mut self, hw: &mut H, target: &Pose) -> Result<(), Fault> {
        let sent = self.safety.check_command(target)?;
        hw.servo(&sent).map_err(|_| Fault::Device { sensor: Source::Arm })?;
        self.last_target = Some(sent);
        Ok(())
    }
}

/// The force loop: the law, the reference over its preview horizon (refilled each cycle, allocated once)
/// and the roll it commanded last.
struct ForceLoop {
    law: ForceLaw,
    r_future: Vec<f64>,
    theta: f64,
}

impl ForceLoop {
    fn step(
        &mut self,
        safety: &mut SafetyEnvelope,
        m: &Measured,
        r: f64,
        r_dot: f64,
        r_ddot: f64,
    ) -> Result<ForceOutput, Fault> {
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
        safety.note_saturation(out.saturated)?;
        Ok(out)
    }
}

/// How a cycle was controlled, for its trace row.
struct RowControl {
    mode: ControlMode,
    force_ref_n: f64,
    region: usize,
    beta: f64,
    centroid: Option<[f64; 2]>,
    centroid_error_m: Option<f64>,
    misaligned: bool,
    unstable: bool,
}

impl RowControl {
    /// A position-controlled cycle (transit, approach, retract): no force reference, no region.
    fn position() -> Self {
        Self {
            mode: ControlMode::Position,
            force_ref_n: 0.0,
            region: 0,
            beta: 1.0,
            centroid: None,
            centroid_error_m: None,
            misaligned: false,
            unstable: false,
        }
    }
}

/// Everything a phase's cycle works with besides its own data.
struct Cx<'a> {
    setup: &'a Setup,
    io: &'a mut CellIo,
    force: &'a mut ForceLoop,
    centroid: &'a mut CentroidLoop,
    metrics: &'a mut TrackingMetrics,
    trace: &'a mut TraceSink,
    /// This cycle's time and the swab's first cycle's.
    now: Nanos,
    t0: Nanos,
    /// Seconds since the current phase began.
    elapsed: f64,
}

impl Cx<'_> {
    fn force_step(&mut self, m: &Measured, r: f64, r_dot: f64, r_ddot: f64) -> Result<ForceOutput, Fault> {
        self.force.step(&mut self.io.safety, m, r, r_dot, r_ddot)
    }

    fn send<H: CellHardware>(&mut self, hw: &mut H, target: &Pose) -> Result<(), Fault> {
        self.io.send(hw, target)
    }

    /// One trace row (and tap event) for this cycle in `phase`.
    fn record(&mut self, phase: Phase, m: &Measured, plan_xy: [f64; 2], c: RowControl) {
        let t_ns = self.now.saturating_sub(self.t0);
        let row = TraceRow {
            t_s: nanos_to_secs(t_ns),
            phase,
            mode: c.mode,
            force_n: m.force_n,
            force_ref_n: c.force_ref_n,
            roll_rad: self.force.theta,
            tcp: [m.tcp.position.x, m.tcp.position.y, m.tcp.position.z],
            plan_xy,
            region: c.region,
            beta: c.beta,
            centroid: c.centroid,
            centroid_error_m: c.centroid_error_m,
            fuzzy_en: self.centroid.last_fuzzy,
            misaligned: c.misaligned,
            unstable: c.unstable,
            tilt_rad: self.centroid.tilt,
            lead_m: self.centroid.lead_m(),
        };
        self.trace.push(t_ns, row, &m.tcp, self.io.last_pad_seq, &self.io.pad_forces);
    }

    /// A position-controlled cycle's row.
    fn record_position(&mut self, phase: Phase, m: &Measured, plan_xy: [f64; 2]) {
        self.record(phase, m, plan_xy, RowControl::position());
    }
}

/// How long devices may stay silent at the start of a swab before it is a fault.
const STARTUP_GRACE: Nanos = 100_000_000;

/// Everything a swab needs.
pub struct SwabTask {
    setup: Setup,
    io: CellIo,
    force: ForceLoop,
    centroid: CentroidLoop,
    metrics: TrackingMetrics,
    trace: TraceSink,
    state: PhaseState,
    phases: PhaseLog,
    fault_report: Option<FaultReport>,
    /// The swab's first cycle and the current phase's.
    t0: Nanos,
    phase_t0: Nanos,
}

impl SwabTask {
    /// A swab over `motion` with the given force law and FSR calibration. Every part the configuration
    /// describes is built here, so an invalid setting is refused now, before any cycle runs.
    pub fn new(
        cfg: SwabConfig,
        motion: Motion,
        law: ForceLaw,
        calib: ForceCalibration,
        geometry: ToolGeometry,
        safety_cfg: SafetyConfig,
        period: Nanos,
    ) -> Result<Self, SwabError> {
        if period == 0 {
            return Err(SwabError::Period(period));
        }
        let safety = SafetyEnvelope::new(safety_cfg.clone(), period, ToolGeometry::nominal_orientation())?;
        let centroid = CentroidLoop::new(&cfg)?;
        let metrics = TrackingMetrics::new()?;
        // Without the cell's own fit: one gain for every cell (the centroid is invariant to it).
        let pad_cal = PadCalibration::uniform(0.01, 0.0).map_err(SwabError::PadCalibration)?;
        let r_future = vec![0.0; law.preview_horizon()];
        let estimator = ForceEstimator::new(cfg.force_estimate.clone(), None)?;
        Ok(Self {
            setup: Setup {
                cfg,
                motion,
                geometry,
                safety_cfg,
                period,
                pad_origin_xy: [0.35, -0.05],
                site_origin: [0.0; 2],
                start_xy: [0.0; 2],
            },
            io: CellIo {
                calib,
                pad_cal,
                safety,
                estimator,
                last_target: None,
                last_pad_seq: None,
                pad_forces: [[0.0; PAD_CELLS]; PAD_CELLS],
            },
            force: ForceLoop { law, r_future, theta: 0.0 },
            centroid,
            metrics,
            trace: TraceSink::default(),
            state: PhaseState::Transit(transit::Transit),
            phases: PhaseLog::default(),
            fault_report: None,
            t0: 0,
            phase_t0: 0,
        })
    }

    /// Streams every recorded cycle, new pad frame and fault into `tap` (never blocks; a full queue
    /// counts a drop).
    pub fn with_tap(mut self, tap: Tap) -> Self {
        self.trace.attach(tap);
        self
    }

    /// Where the pad's corner is in the cell frame (m): the site is measured on it.
    pub fn with_pad_origin(mut self, origin: [f64; 2]) -> Self {
        self.setup.pad_origin_xy = origin;
        self
    }

    /// Sets the pad's per-cell calibration (the cell's commissioning fit, `[hardware] pad_calibration`).
    pub fn with_pad_calibration(mut self, cal: PadCalibration) -> Self {
        self.io.pad_cal = cal;
        self
    }

    /// Gives the force estimate the pad as a force sensor, so it learns the FSR's wetness-dependent gain
    /// and offset (`swab.force_estimate.enabled` still decides whether it is used).
    pub fn with_pad_force_calibration(mut self, cal: PadForceCalibration) -> Result<Self, SwabError> {
        self.io.estimator = ForceEstimator::new(self.setup.cfg.force_estimate.clone(), Some(cal))?;
        Ok(self)
    }

    /// True when the loop tracks the pad-corrected estimate rather than the FSR as calibrated.
    pub fn estimates_force(&self) -> bool {
        self.io.estimator.active()
    }

    fn finish(&mut self, now: Nanos, fault: Option<Fault>, last_phase: Phase) -> SwabOutcome {
        let metrics = self.metrics.finish(nanos_to_secs(now.saturating_sub(self.t0)));
        let (phases, fault_report) = (self.phases, self.fault_report.filter(|_| fault.is_some()));
        SwabOutcome { fault, last_phase, metrics, trace: self.trace.take(), phases, fault_report }
    }

    /// One cycle of a running phase: `Err` is a fault to latch.
    fn run_cycle<H: CellHardware>(&mut self, hw: &mut H, now: Nanos, abort: bool) -> Result<Next, Fault> {
        if abort {
            return Err(Fault::Aborted);
        }
        // Devices that have produced no sample yet get a short grace period at start (100 ms); nothing is
        // commanded meanwhile.
        if self.io.last_target.is_none() && now.saturating_sub(self.t0) < STARTUP_GRACE {
            let ready = hw.read_force().is_ok() && hw.read_frame().is_ok() && hw.read_state().is_ok();
            if !ready {
                return Ok(Next::Stay);
            }
        }
        let m = self.io.measure(hw, now)?;
        let mut cx = Cx {
            setup: &self.setup,
            io: &mut self.io,
            force: &mut self.force,
            centroid: &mut self.centroid,
            metrics: &mut self.metrics,
            trace: &mut self.trace,
            now,
            t0: self.t0,
            elapsed: nanos_to_secs(now.saturating_sub(self.phase_t0)),
        };
        match &mut self.state {
            PhaseState::Transit(p) => p.cycle(&mut cx, hw, &m),
            PhaseState::Approach(p) => p.cycle(&mut cx, hw, &m),
            PhaseState::Align(p) => p.cycle(&mut cx, hw, &m),
            PhaseState::Track(p) => p.cycle(&mut cx, hw, &m),
            PhaseState::Retract(p) => p.cycle(&mut cx, hw, &m),
            // Handled by `cycle` before it gets here; nothing to run.
            PhaseState::Faulted { .. } => Ok(Next::Stay),
        }
    }

    /// A cycle with a fault latched: retract from the last trusted pose, or stop; then end.
    fn faulted_cycle<H: CellHardware>(
        &mut self,
        hw: &mut H,
        now: Nanos,
        during: Phase,
        stopped: bool,
    ) -> Cycle<SwabOutcome> {
        let safety = &mut self.io.safety;
        match safety.retract_target() {
            Some(t) if !stopped => {
                if hw.servo(&t).is_err() {
                    let _ = hw.protective_stop();
                    self.state = PhaseState::Faulted { during, stopped: true };
                    if let Some(r) = self.fault_report.as_mut() {
                        r.action = FaultAction::ProtectiveStop;
                    }
                }
                Cycle::Continue
            }
            _ => {
                if safety.retract_target().is_none() && self.io.last_target.is_none() && !stopped {
                    let _ = hw.protective_stop();
                }
                let f = safety.fault();
                Cycle::Done(self.finish(now, f, during))
            }
        }
    }
}

impl<H: CellHardware> CycleTask<H> for SwabTask {
    type Outcome = SwabOutcome;
    type Error = SwabError;

    /// Builds the run's state afresh from the validated configuration and reserves the trace.
    fn start(&mut self, _hw: &mut H, now: Nanos) -> Result<(), SwabError> {
        let s = &mut self.setup;
        self.t0 = now;
        self.phase_t0 = now;
        self.trace.reserve(s.expected_cycles());
        self.io.safety =
            SafetyEnvelope::new(s.safety_cfg.clone(), s.period, ToolGeometry::nominal_orientation())?;
        self.io.last_target = None;
        self.io.estimator.reset();
        self.io.last_pad_seq = None;
        self.io.pad_forces = [[0.0; PAD_CELLS]; PAD_CELLS];
        self.force.theta = 0.0;
        self.centroid = CentroidLoop::new(&s.cfg)?;
        self.metrics = TrackingMetrics::new()?;
        let (origin, start) = match &s.motion {
            Motion::Zigzag(plan) => (plan.spec().site_origin, plan.at(0.0).cell_xy(plan)),
            Motion::Hold { .. } => (s.pad_origin_xy, [s.pad_origin_xy[0] + 0.05, s.pad_origin_xy[1] + 0.05]),
        };
        s.site_origin = origin;
        s.start_xy = start;
        self.state = PhaseState::Transit(transit::Transit);
        self.phases.clear();
        self.phases.enter(Phase::Transit, 0.0);
        self.fault_report = None;
        Ok(())
    }

    fn cycle(&mut self, hw: &mut H, now: Nanos, abort: bool) -> Cycle<SwabOutcome> {
        if let PhaseState::Faulted { during, stopped } = self.state {
            return self.faulted_cycle(hw, now, during, stopped);
        }
        match self.run_cycle(hw, now, abort) {
            Ok(Next::Stay) => Cycle::Continue,
            Ok(Next::Enter(state)) => {
                self.phases.enter(state.phase(), nanos_to_secs(now.saturating_sub(self.t0)));
                self.state = state;
                self.phase_t0 = now;
                Cycle::Continue
            }
            Ok(Next::Done) => Cycle::Done(self.finish(now, None, Phase::Retract)),
            Err(f) => {
                let during = self.state.phase();
                self.trace.fault(now.saturating_sub(self.t0), during, f);
                let safety = &mut self.io.safety;
                safety.latch(f);
                let mut stopped = false;
                if safety.retract_target().is_none() {
                    // No trusted pose to retract from: stop the robot instead of moving on bad data.
                    let _ = hw.protective_stop();
                    stopped = true;
                }
                let at_s = nanos_to_secs(now.saturating_sub(self.t0));
                self.phases.enter(Phase::Faulted, at_s);
                self.fault_report = Some(FaultReport {
                    fault: safety.fault().unwrap_or(f),
                    during,
                    at_s,
                    last_trusted: safety.retract_from(),
                    action: if stopped { FaultAction::ProtectiveStop } else { FaultAction::Retracted },
                });
                self.state = PhaseState::Faulted { during, stopped };
                Cycle::Continue
            }
        }
    }
}
