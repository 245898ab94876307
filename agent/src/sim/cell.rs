//! [`SimCell`]: the simulated cell behind the hardware traits.

use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::arm::ArmModel;
use super::config::SimConfig;
use super::error::SimError;
use super::fault::{FaultEvent, FaultKind, Sensor};
use super::fsr::FsrReadout;
use super::pad::PadModel;
use super::tool::{Swab, ToolGeometry};
use crate::hal::{
    secs_to_nanos, Arm, ArmError, ArmState, Clock, ForceCell, ForceSample, Nanos, PadFrame, Pose,
    PressurePad, RobotMode, SafetyMode, SensorError, PAD_CELLS,
};

/// Random streams, one per consumer, so adding a read never shifts another stream.
const STREAM_FSR: u64 = 1;
const STREAM_PAD: u64 = 2;
pub(super) const STREAM_PAD_GAINS: u64 = 3;
const STREAM_ARM: u64 = 4;

/// Ground truth of the swab and contact at the current simulated time (not measurable on a real cell).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruth {
    pub time: Nanos,
    /// True TCP pose.
    pub tcp: Pose,
    /// Roll about tool +y from nominal, radians.
    pub roll_rad: f64,
    /// Normal contact force, newtons.
    pub contact_force_n: f64,
    /// Load on the embedded FSR element (after the sponge's transmission), newtons.
    pub fsr_load_n: f64,
    pub compression_m: f64,
    /// Compression over full compression, 0..1.
    pub compression_ratio: f64,
    /// Handle tip deflection away from the surface, metres.
    pub handle_deflection_m: f64,
    pub wetness: f64,
    pub absorbed_ml: f64,
    /// Current sponge stiffness, N/m.
    pub sponge_stiffness_n_per_m: f64,
    /// Current tip mass (sponge plus liquid), kg.
    pub tip_mass_kg: f64,
    /// Current (static, kinetic) friction coefficients.
    pub friction: (f64, f64),
    /// Footprint centre on the surface (base x, y), metres, and where the rigid tool would put it.
    pub footprint_xy: Vector2<f64>,
    pub rigid_footprint_xy: Vector2<f64>,
    /// Pressure centre (base x, y), metres: the true centroid of the contact.
    pub pressure_centre_xy: Vector2<f64>,
    /// Tangential force of the handle on the sponge, newtons.
    pub tangential_n: Vector2<f64>,
    /// Shear over the static friction limit (1: about to slip).
    pub pivot_ratio: f64,
    pub sticking: bool,
    pub permanent_set_m: f64,
}

/// Event counters of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimCounters {
    pub distortion_events: u64,
    pub protective_stops: u64,
    pub slip_onsets: u64,
    pub fsr_samples: u64,
    pub pad_frames: u64,
    /// One-shot faults fired plus windowed faults entered.
    pub faults_fired: u64,
    pub servo_rejected: u64,
}

/// The simulated cell. See the module doc for the model.
pub struct SimCell {
    cfg: SimConfig,
    geometry: ToolGeometry,
    arm: ArmModel,
    swab: Swab,
    pad: PadModel,
    fsr: FsrReadout,
    now: Nanos,
    substep: u64,
    period_ns: Nanos,
    h: f64,
    arm_state: ArmState,
    fsr_published: Option<ForceSample>,
    fsr_seq: u32,
    fsr_index: u64,
    fsr_period_ns: f64,
    fsr_last_t: Nanos,
    pad_published: Option<PadFrame>,
    pad_forces: [[f64; PAD_CELLS]; PAD_CELLS],
    pad_raw: [[u16; PAD_CELLS]; PAD_CELLS],
    pad_seq: u32,
    pad_index: u64,
    pad_period_ns: f64,
    rng_fsr: ChaCha8Rng,
    rng_pad: ChaCha8Rng,
    rng_arm: ChaCha8Rng,
    faults: Vec<FaultEvent>,
    fired: Vec<bool>,
    fsr_spike: (u16, u32),
    pad_spike: (usize, usize, u16, u32),
    counters: SimCounters,
    over_force_limit: bool,
    /// Paced: virtual seconds per wall second, and the wall instant of virtual time 0 (set at the first
    /// sleep). `None`: as fast as the machine runs.
    pace: Option<(f64, Option<std::time::Instant>)>,
}

pub(super) fn stream(seed: u64, s: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(s);
    r
}

impl SimCell {
    /// A cell at rest at the configured home pose, time 0. Refuses an invalid configuration.
    pub fn new(cfg: SimConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let geometry = ToolGeometry::from_config(&cfg.tool, &cfg.site);
        let home = Pose::new(
            Vector3::from(cfg.arm.home_position_m),
            ToolGeometry::orientation(cfg.arm.home_roll_rad),
        );
        let arm = ArmModel::new(&cfg.arm, home);
        let mut rng_gains = stream(cfg.seed, STREAM_PAD_GAINS);
        let pad = PadModel::new(&cfg.pad, &mut rng_gains);
        let mut faults = cfg.faults.clone();
        faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let arm_state = ArmState {
            stamp: 0,
            tcp: home,
            joints: arm.joints(),
            robot_mode: RobotMode::Running,
            safety_mode: SafetyMode::Normal,
        };
        let period_ns = secs_to_nanos(cfg.control_period_s);
        let mut cell = Self {
            geometry,
            swab: Swab::new(&cfg.tool, &cfg.site, &cfg.fsr),
            fsr: FsrReadout::new(&cfg.fsr),
            pad,
            arm,
            now: 0,
            substep: 0,
            period_ns,
            h: period_ns as f64 / 1e9 / cfg.substeps as f64,
            arm_state,
            fsr_published: None,
            fsr_seq: 0,
            fsr_index: 0,
            fsr_period_ns: 1e9 / cfg.fsr.sample_rate_hz,
            fsr_last_t: 0,
            pad_published: None,
            pad_forces: [[0.0; PAD_CELLS]; PAD_CELLS],
            pad_raw: [[0; PAD_CELLS]; PAD_CELLS],
            pad_seq: 0,
            pad_index: 0,
            pad_period_ns: 1e9 / cfg.pad.frame_rate_hz,
            rng_fsr: stream(cfg.seed, STREAM_FSR),
            rng_pad: stream(cfg.seed, STREAM_PAD),
            rng_arm: stream(cfg.seed, STREAM_ARM),
            fired: vec![false; faults.len()],
            faults,
            fsr_spike: (0, 0),
            pad_spike: (0, 0, 0, 0),
            counters: SimCounters::default(),
            over_force_limit: false,
            pace: None,
            cfg,
        };
        // Settle the swab's state (gravity sag, footprint) at the home pose without advancing time.
        cell.physics_substep_swab();
        cell.fire_faults(0);
        Ok(cell)
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The tool geometry (to build servo targets: [`ToolGeometry::tcp_pose_for_sponge`]).
    pub fn geometry(&self) -> &ToolGeometry {
        &self.geometry
    }

    /// Ground truth now.
    pub fn truth(&self) -> GroundTruth {
        let s = &self.swab;
        let tcp = self.arm.pose();
        GroundTruth {
            time: self.now,
            tcp,
            roll_rad: ToolGeometry::roll_of(&tcp.orientation),
            contact_force_n: s.force,
            fsr_load_n: s.fsr_load(),
            compression_m: s.compression,
            compression_ratio: s.compression_ratio(),
            handle_deflection_m: s.deflection,
            wetness: s.wetness(),
            absorbed_ml: s.absorbed_ml,
            sponge_stiffness_n_per_m: s.sponge_stiffness(),
            tip_mass_kg: s.tip_mass(),
            friction: s.friction(),
            footprint_xy: s.footprint,
            rigid_footprint_xy: s.rigid_footprint,
            pressure_centre_xy: s.footprint + s.pressure_offset,
            tangential_n: s.tangential,
            pivot_ratio: s.pivot_ratio(),
            sticking: s.sticking,
            permanent_set_m: s.permanent_set,
        }
    }

    /// True force on each pad cell at the last pad scan, newtons, `[row][col]`.
    pub fn true_cell_forces(&self) -> &[[f64; PAD_CELLS]; PAD_CELLS] {
        &self.pad_forces
    }

    pub fn counters(&self) -> SimCounters {
        let mut c = self.counters;
        c.distortion_events = self.swab.distortion_events;
        c.slip_onsets = self.swab.slip_onsets;
        c
    }

    fn substep_time(&self, k: u64) -> Nanos {
        k * self.period_ns / self.cfg.substeps as u64
    }

    fn window_active(&self, t: Nanos, pred: impl Fn(&FaultKind) -> bool) -> bool {
        self.faults.iter().any(|f| pred(&f.kind) && f.active_at(t))
    }

    fn sensor_dropout(&self, t: Nanos, which: Sensor) -> Option<SensorError> {
        self.faults.iter().find_map(|f| match f.kind {
            FaultKind::Dropout { sensor, corrupt, .. } if sensor == which && f.active_at(t) => {
                Some(if corrupt { SensorError::Corrupt } else { SensorError::Disconnected })
            }
            _ => None,
        })
    }

    fn latch_stop(&mut self) {
        if !self.arm.stopped {
            self.arm.stop();
            self.counters.protective_stops += 1;
        }
    }

    /// Faults that start at or before `t`: one-shots fire, windows are counted on entry.
    fn fire_faults(&mut self, t: Nanos) {
        for i in 0..self.faults.len() {
            if self.fired[i] || self.faults[i].start() > t {
                continue;
            }
            self.fired[i] = true;
            self.counters.faults_fired += 1;
            match self.faults[i].kind {
                FaultKind::ProtectiveStop => self.latch_stop(),
                FaultKind::WetnessJump { delta } => self.swab.add_wetness(delta),
                FaultKind::FsrSpike { adc, samples } => self.fsr_spike = (adc, samples),
                FaultKind::PadSpike { row, col, value, samples } => {
                    self.pad_spike = (row, col, value, samples)
                }
                _ => {}
            }
        }
    }

    /// Start of a control cycle: the due servo target becomes the arm's reference.
    fn control_tick(&mut self) {
        let tick = self.substep / self.cfg.substeps as u64;
        self.arm.take_due(tick);
    }

    /// End of a control cycle: the controller's measurement of the arm, stamped `t`.
    fn measure_arm(&mut self, t: Nanos) {
        let tcp = self.arm.pose();
        self.arm_state = ArmState {
            stamp: t,
            tcp,
            joints: self.arm.joints(),
            robot_mode: RobotMode::Running,
            safety_mode: if self.arm.stopped { SafetyMode::ProtectiveStop } else { SafetyMode::Normal },
        };
    }

    fn physics_substep_swab(&mut self) {
        let pose = self.arm.pose();
        let face = self.geometry.face_centre(&pose);
        let normal = self.geometry.face_normal(&pose);
        let dir = self.geometry.handle_direction(&pose);
        self.swab.step(&face, &normal, &dir, self.h);
    }

    fn sample_sensors(&mut self, t: Nanos) {
        while (self.fsr_index + 1) as f64 * self.fsr_period_ns <= t as f64 {
            self.fsr_index += 1;
            let dt = (t - self.fsr_last_t) as f64 / 1e9;
            self.fsr_last_t = t;
            let mut adc = self.fsr.sample(self.swab.fsr_load(), dt, &mut self.rng_fsr);
            if self.fsr_spike.1 > 0 {
                adc = self.fsr_spike.0;
                self.fsr_spike.1 -= 1;
            }
            self.fsr_seq = self.fsr_seq.wrapping_add(1);
            self.counters.fsr_samples += 1;
            if !self.window_active(t, |k| matches!(k, FaultKind::Stale { sensor: Sensor::Fsr, .. })) {
                self.fsr_published = Some(ForceSample { stamp: t, adc, seq: self.fsr_seq });
            }
        }
        while (self.pad_index + 1) as f64 * self.pad_period_ns <= t as f64 {
            self.pad_index += 1;
            self.pad.cell_forces(&self.swab, self.cfg.site.pad_origin_m, &mut self.pad_forces);
            self.pad.raw_frame(&self.pad_forces, &mut self.rng_pad, &mut self.pad_raw);
            if self.pad_spike.3 > 0 {
                let (r, c, v, _) = self.pad_spike;
                self.pad_raw[r][c] = v;
                self.pad_spike.3 -= 1;
            }
            self.pad_seq = self.pad_seq.wrapping_add(1);
            self.counters.pad_frames += 1;
            if !self.window_active(t, |k| matches!(k, FaultKind::Stale { sensor: Sensor::Pad, .. })) {
                self.pad_published = Some(PadFrame { stamp: t, cells: self.pad_raw, seq: self.pad_seq });
            }
        }
    }

    fn substep_once(&mut self) {
        if self.substep % self.cfg.substeps as u64 == 0 {
            self.control_tick();
        }
        self.arm.step(self.h);
        self.physics_substep_swab();
        // UR's force limit trips on the crossing; after an unlock the arm may retract out of the overload.
        let over = self.swab.force > self.cfg.arm.protective_stop_force_n;
        if over && !self.over_force_limit {
            self.latch_stop();
        }
        self.over_force_limit = over;
        self.substep += 1;
        let t1 = self.substep_time(self.substep);
        self.now = t1;
        self.fire_faults(t1);
        if self.substep % self.cfg.substeps as u64 == 0 {
            self.measure_arm(t1);
        }
        self.sample_sensors(t1);
    }
}

impl SimCell {
    /// Runs virtual time at `factor` times the wall clock (1: a real-time swab a live view can follow), by
    /// sleeping the calling thread in [`Clock::sleep_until`]; the physics is unchanged. A factor that is not
    /// finite and positive leaves the cell unpaced.
    pub fn paced(mut self, factor: f64) -> Self {
        self.pace = (factor.is_finite() && factor > 0.0).then_some((factor, None));
        self
    }
}

impl Clock for SimCell {
    fn now(&self) -> Nanos {
        self.now
    }

    /// Advances the physics in sub-steps up to `t` (no-op when `t` has passed).
    fn sleep_until(&mut self, t: Nanos) {
        while self.substep_time(self.substep + 1) <= t {
            self.substep_once();
        }
        self.now = self.now.max(t);
        if let Some((factor, origin)) = &mut self.pace {
            let origin = *origin.get_or_insert_with(std::time::Instant::now);
            let due = origin + std::time::Duration::from_secs_f64(self.now as f64 / 1e9 / *factor);
            if let Some(wait) = due.checked_duration_since(std::time::Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
}

impl Arm for SimCell {
    /// The state measured at the last control tick. During an `ArmPoseNan` window the position and joints
    /// are NaN (as a corrupt RTDE packet would deliver them).
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        let mut s = self.arm_state;
        if self.window_active(s.stamp, |k| matches!(k, FaultKind::ArmPoseNan { .. })) {
            s.tcp.position = Vector3::repeat(f64::NAN);
            s.joints = [f64::NAN; 6];
        }
        Ok(s)
    }

    /// Queues the target for `latency_cycles` (plus jitter) control ticks from now. Refuses non-finite
    /// targets and jumps beyond the configured limits (`Rejected`), and any target while stopped (`Stopped`).
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        if self.arm.stopped {
            return Err(ArmError::Stopped);
        }
        let current = self.arm.pose();
        let jump = (target.position - current.position).norm();
        let turn = target.orientation.angle_to(&current.orientation);
        if !target.is_finite()
            || jump > self.cfg.arm.max_target_jump_m
            || turn > self.cfg.arm.max_target_jump_rad
        {
            self.counters.servo_rejected += 1;
            return Err(ArmError::Rejected);
        }
        let tick = self.substep.div_ceil(self.cfg.substeps as u64);
        let now = self.now;
        let mut latency = self.cfg.arm.latency_cycles as u64;
        for f in &self.faults {
            if let FaultKind::LatencyJitter { extra_cycles, .. } = f.kind {
                if f.active_at(now) {
                    latency += self.rng_arm.random_range(0..=extra_cycles as u64);
                }
            }
        }
        self.arm.push_target(tick + latency, *target);
        Ok(())
    }

    fn protective_stop(&mut self) -> Result<(), ArmError> {
        self.latch_stop();
        self.arm_state.safety_mode = SafetyMode::ProtectiveStop;
        Ok(())
    }

    /// Clears a latched stop (the operator's "unlock"); the arm then holds its pose until the next target.
    /// The force limit trips again only on a new crossing, so a retract target can unload the tool.
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        self.arm.stopped = false;
        self.arm_state.safety_mode = SafetyMode::Normal;
        Ok(())
    }
}

impl ForceCell for SimCell {
    fn read_force(&mut self) -> Result<ForceSample, SensorError> {
        if let Some(e) = self.sensor_dropout(self.now, Sensor::Fsr) {
            return Err(e);
        }
        self.fsr_published.ok_or(SensorError::NoData)
    }
}

impl PressurePad for SimCell {
    fn read_frame(&mut self) -> Result<PadFrame, SensorError> {
        if let Some(e) = self.sensor_dropout(self.now, Sensor::Pad) {
            return Err(e);
        }
        self.pad_published.ok_or(SensorError::NoData)
    }
}
