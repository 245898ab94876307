//! [`EmulatedCell`]: the simulated cell's physics behind the real protocols, on wall-clock time.
//!
//! One [`SimCell`] is shared by three protocol-level simulators, so a driver (or the whole cell loop) on
//! the other side of a TCP socket and two pseudo-terminals sees one consistent physical world:
//! - a *plant* thread advances the cell's physics to the wall clock every `physics_period` (1 ms): the
//!   arm tracks its servo targets with the sim's bandwidth and latency, the swab bends and presses;
//! - the RTDE controller ([`RtdeSimServer`]) applies each received servo target to the cell's arm (the
//!   semantics of `swab_servo.script`, its watchdog included) and streams the cell's measured TCP pose,
//!   joints, robot mode, safety status, runtime state and registers at the requested rate (500 Hz);
//! - the FSR microcontroller samples the cell's ADC once per `fsr_period` (1 ms, sample-and-hold of the
//!   sim's converter, as an MCU samples an analog line on its own clock) and frames it on its pty;
//! - the pad forwards each new 16x16 scan of the cell's pad (100 Hz at the sim's defaults) to its pty.
//!
//! Faults of the sim's own schedule ([`crate::sim::FaultEvent`]) carry over: a sensor dropout makes its
//! device go silent, a protective stop shows in the safety status. The protocol-level faults (a stalled
//! stream, a dropped client, corrupt frames, a silent device) are injected through [`EmulatedCell::rtde`],
//! [`EmulatedCell::fsr`] and [`EmulatedCell::pad`].

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::hardware::HardwareConfig;
use super::rtde::{RtdeConfig, RtdeSimConfig, RtdeSimServer};
use super::serial::{DeviceSim, FsrSimulator, PadSimulator, SerialConfig};
use super::DriverError;
use crate::hal::ToolGeometry;
use crate::hal::{
    secs_to_nanos, Arm, ArmError, ArmState, Clock, ForceCell, Nanos, Pose, PressurePad, SafetyMode,
};
use crate::sim::{GroundTruth, SimCell, SimConfig};

/// Settings of the rig.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct EmulatedCellConfig {
    /// The simulated cell.
    pub sim: SimConfig,
    /// The RTDE controller (port, watchdog window, reported version).
    pub rtde: RtdeSimConfig,
    /// How often the plant thread advances the physics to the wall clock.
    pub physics_period: Duration,
    /// The FSR device's sampling period (~1 kHz).
    pub fsr_period: Duration,
    /// How often the pad device looks for a new scan of the sim's pad (it sends each scan once).
    pub pad_poll: Duration,
}

impl EmulatedCellConfig {
    /// Defaults around a simulated cell: physics every 1 ms, FSR at 1 kHz, pad polled every 2 ms.
    pub fn new(sim: SimConfig) -> Self {
        Self {
            sim,
            rtde: RtdeSimConfig::default(),
            physics_period: Duration::from_millis(1),
            fsr_period: Duration::from_millis(1),
            pad_poll: Duration::from_millis(2),
        }
    }

    fn validate(&self) -> Result<(), DriverError> {
        for (field, d) in [
            ("physics_period", self.physics_period),
            ("fsr_period", self.fsr_period),
            ("pad_poll", self.pad_poll),
        ] {
            if d.is_zero() {
                return Err(DriverError::InvalidConfig { field, reason: "must be > 0".into() });
            }
        }
        let control = Duration::from_secs_f64(self.sim.control_period_s);
        if self.physics_period > control {
            return Err(DriverError::InvalidConfig {
                field: "physics_period",
                reason: format!(
                    "{:?} is longer than the control period {control:?}: the arm would skip servo ticks",
                    self.physics_period
                ),
            });
        }
        Ok(())
    }
}

/// The shared cell as the RTDE controller's arm: every call locks the cell briefly.
pub struct SharedSimArm(Arc<Mutex<SimCell>>);

fn lock(cell: &Mutex<SimCell>) -> MutexGuard<'_, SimCell> {
    cell.lock().unwrap_or_else(|p| p.into_inner())
}

impl Arm for SharedSimArm {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        lock(&self.0).read_state()
    }
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        lock(&self.0).servo(target)
    }
    fn protective_stop(&mut self) -> Result<(), ArmError> {
        lock(&self.0).protective_stop()
    }
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        lock(&self.0).clear_stop()
    }
}

/// What the plant thread has done.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RigStats {
    /// Physics advances so far.
    pub physics_steps: u64,
    /// Simulated time, ns since the rig started.
    pub sim_time: Nanos,
    /// Longest wait between two advances (the plant's scheduling jitter), ns.
    pub max_step_gap: Nanos,
    /// Longest wait of the plant thread for the cell's lock, ns (another holder was descheduled).
    pub max_lock_wait: Nanos,
}

/// What the cell looked like after a physics step: ground truth and the arm's safety status.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigTruth {
    pub truth: GroundTruth,
    pub safety_mode: SafetyMode,
}

#[derive(Default)]
struct PlantShared {
    /// Published by the plant after each step with `try_lock` (it never waits on a reader), so an
    /// observer on a normal-priority thread reads the world without taking the cell's lock: a holder of
    /// that lock descheduled by the machine's load would stall the physics and all three devices.
    truth: Mutex<Option<RigTruth>>,
    /// A protective stop requested by [`EmulatedCell::protective_stop`], applied by the plant at its next step.
    stop_request: AtomicBool,
    shutdown: AtomicBool,
    steps: AtomicU64,
    sim_time: AtomicU64,
    max_gap: AtomicU64,
    max_lock_wait: AtomicU64,
}

/// The physics advancing on the wall clock; stops when dropped.
struct Plant {
    shared: Arc<PlantShared>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for Plant {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn plant_loop(cell: Arc<Mutex<SimCell>>, shared: Arc<PlantShared>, period: Duration) {
    super::realtime::elevate_current_thread(super::realtime::SIM_DEVICE_FIFO);
    let start = Instant::now();
    let origin = lock(&cell).now();
    let mut last = start;
    while !shared.shutdown.load(Ordering::Acquire) {
        let now = Instant::now();
        let gap = now.duration_since(last).as_nanos() as u64;
        last = now;
        shared.max_gap.fetch_max(gap, Ordering::Relaxed);
        let t = origin + now.duration_since(start).as_nanos() as Nanos;
        // After a long scheduling gap this simulates the whole gap at once: simulated time follows the
        // wall clock, so the devices' samples keep the physical meaning of their stamps.
        let before = Instant::now();
        let mut c = lock(&cell);
        shared.max_lock_wait.fetch_max(before.elapsed().as_nanos() as u64, Ordering::Relaxed);
        c.sleep_until(t);
        if shared.stop_request.swap(false, Ordering::AcqRel) {
            // The robot's safety system acts now, on the physics' own thread (see `EmulatedCell::protective_stop`).
            let _ = c.protective_stop();
        }
        if let Ok(mut slot) = shared.truth.try_lock() {
            *slot = c.read_state().ok().map(|s| RigTruth { truth: c.truth(), safety_mode: s.safety_mode });
        }
        drop(c);
        shared.sim_time.store(t - origin, Ordering::Relaxed);
        shared.steps.fetch_add(1, Ordering::Relaxed);
        // At least a short sleep even when behind: this thread may run at a real-time priority.
        std::thread::sleep(period.saturating_sub(now.elapsed()).max(Duration::from_micros(100)));
    }
}

/// The simulated cell behind an RTDE controller on 127.0.0.1 and two device ptys.
pub struct EmulatedCell {
    // Declaration order is drop order: the servers stop before the plant.
    rtde: RtdeSimServer<SharedSimArm>,
    fsr: DeviceSim,
    pad: DeviceSim,
    plant: Plant,
    cell: Arc<Mutex<SimCell>>,
    geometry: ToolGeometry,
    sim: SimConfig,
}

impl EmulatedCell {
    /// Builds the cell, starts its physics on the wall clock and the three device simulators.
    pub fn spawn(cfg: EmulatedCellConfig) -> Result<Self, DriverError> {
        cfg.validate()?;
        let cell = SimCell::new(cfg.sim.clone())
            .map_err(|e| DriverError::InvalidConfig { field: "sim", reason: e.to_string() })?;
        let geometry = *cell.geometry();
        let cell = Arc::new(Mutex::new(cell));

        let shared = Arc::new(PlantShared::default());
        let (c2, s2, period) = (cell.clone(), shared.clone(), cfg.physics_period);
        let thread = std::thread::Builder::new()
            .name("sim-plant".into())
            .spawn(move || plant_loop(c2, s2, period))
            .map_err(|e| DriverError::io("spawning the simulated plant", &e))?;
        let plant = Plant { shared, thread: Some(thread) };

        let rtde = RtdeSimServer::spawn(SharedSimArm(cell.clone()), cfg.rtde.clone())?;
        let c_fsr = cell.clone();
        // A dropout of the sim's FSR (its fault schedule) silences the device.
        let fsr = FsrSimulator::spawn_source(cfg.fsr_period, move || {
            lock(&c_fsr).read_force().ok().map(|s| s.adc)
        })?;
        let c_pad = cell.clone();
        let mut last_seq = None;
        let pad = PadSimulator::spawn_source(cfg.pad_poll, move |cells| match lock(&c_pad).read_frame() {
            Ok(f) if last_seq != Some(f.seq) => {
                last_seq = Some(f.seq);
                *cells = f.cells;
                true
            }
            _ => false,
        })?;
        Ok(Self { rtde, fsr, pad, plant, cell, geometry, sim: cfg.sim })
    }

    /// Where a driver finds the three devices (the drivers' default settings, this rig's endpoints).
    pub fn hardware_config(&self) -> HardwareConfig {
        HardwareConfig::new(
            RtdeConfig::new(self.rtde.addr()),
            SerialConfig::fsr(self.fsr.path()),
            SerialConfig::pad(self.pad.path()),
        )
    }

    /// The RTDE controller (its address, stall and drop hooks, counters).
    pub fn rtde(&self) -> &RtdeSimServer<SharedSimArm> {
        &self.rtde
    }

    /// The FSR device (its pty, fault injection, pause).
    pub fn fsr(&self) -> &DeviceSim {
        &self.fsr
    }

    /// The pad device (its pty, fault injection, pause).
    pub fn pad(&self) -> &DeviceSim {
        &self.pad
    }

    /// The cell after the plant's latest physics step (`None` before the first), read without taking the
    /// cell's lock: what a test polls while the loop runs.
    pub fn truth(&self) -> Option<RigTruth> {
        *self.plant.shared.truth.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The robot's safety system stops the arm (a bumped cell, a force limit on the controller), at the
    /// plant's next physics step (within `physics_period`). A request flag rather than
    /// [`with_cell`](Self::with_cell): a caller on a normal-priority thread descheduled while holding the cell's lock
    /// would stall the physics and all three devices behind it (on the loaded 2-core CI machine, for
    /// long enough that the loop rightly faults on stale samples before it sees the stop).
    pub fn protective_stop(&self) {
        self.plant.shared.stop_request.store(true, Ordering::Release);
    }

    /// Runs `f` on the simulated cell. Hold it briefly: the physics and all three devices wait meanwhile,
    /// and on a loaded machine a caller on a normal-priority thread can be descheduled holding it; while
    /// the loop runs, poll [`EmulatedCell::truth`] and stop the arm with [`EmulatedCell::protective_stop`].
    pub fn with_cell<R>(&self, f: impl FnOnce(&mut SimCell) -> R) -> R {
        f(&mut lock(&self.cell))
    }

    /// The cell's tool geometry (to build a swab for it).
    pub fn geometry(&self) -> &ToolGeometry {
        &self.geometry
    }

    /// The simulated cell's configuration.
    pub fn sim_config(&self) -> &SimConfig {
        &self.sim
    }

    /// The control period of the simulated cell.
    pub fn control_period(&self) -> Nanos {
        secs_to_nanos(self.sim.control_period_s)
    }

    /// What the plant has done.
    pub fn stats(&self) -> RigStats {
        let s = &self.plant.shared;
        RigStats {
            physics_steps: s.steps.load(Ordering::Relaxed),
            sim_time: s.sim_time.load(Ordering::Relaxed),
            max_step_gap: s.max_gap.load(Ordering::Relaxed),
            max_lock_wait: s.max_lock_wait.load(Ordering::Relaxed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_names_the_field() {
        let mut c = EmulatedCellConfig::new(SimConfig::default());
        c.fsr_period = Duration::ZERO;
        assert!(matches!(c.validate(), Err(DriverError::InvalidConfig { field: "fsr_period", .. })));
        let mut c = EmulatedCellConfig::new(SimConfig::default());
        c.physics_period = Duration::from_millis(3);
        assert!(matches!(c.validate(), Err(DriverError::InvalidConfig { field: "physics_period", .. })));
    }
}
