//! [`UrCell`]: the real cell as one [`CellHardware`](crate::hal::CellHardware): the UR arm over RTDE,
//! the embedded FSR and the pad over serial, and the monotonic clock all three stamp their samples on.
//!
//! It is what `cell::rt::spawn` runs a [`SwabTask`](crate::cell::swab::SwabTask) on, exactly as on the
//! simulated cell. Every trait call is non-blocking and allocation-free: reads copy the latest sample the
//! reader threads published ([`super::Latest`]: a `try_lock` that never waits), a servo target is one
//! non-blocking `send`. Freshness is judged by the loop's safety envelope from the sample stamps, in its
//! own control cycles; the drivers' backstops (`stale_after`) sit above it.
//!
//! The thread that first sleeps on the cell's clock is the loop's: it is raised to a real-time priority
//! there, best effort ([`super::realtime`]), as are the drivers' reader threads.

use super::realtime::{elevate_current_thread, Priority, DATA_THREAD_FIFO};
use super::rtde::{RtdeArm, RtdeConfig, RtdeStats};
use super::serial::{FsrSerial, PadSerial, SerialConfig, SerialStats};
use super::{DriverError, MonotonicClock};
use crate::hal::{
    Arm, ArmError, ArmState, Clock, ForceCell, ForceSample, Nanos, PadFrame, Pose, PressurePad, SensorError,
};

/// Where the cell's three devices are.
#[derive(Debug, Clone)]
pub struct HardwareConfig {
    pub rtde: RtdeConfig,
    pub fsr: SerialConfig,
    pub pad: SerialConfig,
}

/// Link counters of the three devices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UrCellStats {
    pub arm: RtdeStats,
    pub force: SerialStats,
    pub pad: SerialStats,
}

/// The real swab cell.
pub struct UrCell {
    arm: RtdeArm,
    force: FsrSerial,
    pad: PadSerial,
    clock: MonotonicClock,
    loop_priority: Option<Priority>,
}

impl UrCell {
    /// Connects to the controller (handshake, recipes, start) and opens both serial devices, all on one
    /// new monotonic clock.
    pub fn open(cfg: &HardwareConfig) -> Result<Self, DriverError> {
        let clock = MonotonicClock::default();
        let arm = RtdeArm::connect(cfg.rtde.clone(), clock)?;
        let force = FsrSerial::open(cfg.fsr.clone(), clock)?;
        let pad = PadSerial::open(cfg.pad.clone(), clock)?;
        Ok(Self { arm, force, pad, clock, loop_priority: None })
    }

    /// The RTDE driver (snapshot with runtime state and registers, controller version, counters).
    pub fn arm(&mut self) -> &mut RtdeArm {
        &mut self.arm
    }

    pub fn force(&self) -> &FsrSerial {
        &self.force
    }

    pub fn pad(&self) -> &PadSerial {
        &self.pad
    }

    /// The clock every stamp is on.
    pub fn clock(&self) -> MonotonicClock {
        self.clock
    }

    /// The priority the loop's thread obtained (`None` until the loop has slept once).
    pub fn loop_priority(&self) -> Option<Priority> {
        self.loop_priority
    }

    pub fn stats(&self) -> UrCellStats {
        UrCellStats { arm: self.arm.stats(), force: self.force.stats(), pad: self.pad.stats() }
    }
}

impl Arm for UrCell {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        self.arm.read_state()
    }
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        self.arm.servo(target)
    }
    fn protective_stop(&mut self) -> Result<(), ArmError> {
        self.arm.protective_stop()
    }
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        self.arm.clear_stop()
    }
}

impl ForceCell for UrCell {
    fn read_force(&mut self) -> Result<ForceSample, SensorError> {
        self.force.read_force()
    }
}

impl PressurePad for UrCell {
    fn read_frame(&mut self) -> Result<PadFrame, SensorError> {
        self.pad.read_frame()
    }
}

impl Clock for UrCell {
    fn now(&self) -> Nanos {
        self.clock.now()
    }
    fn sleep_until(&mut self, t: Nanos) {
        if self.loop_priority.is_none() {
            self.loop_priority = Some(elevate_current_thread(DATA_THREAD_FIFO + 1));
        }
        self.clock.sleep_until(t)
    }
}
