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
//! there, best effort ([`super::realtime`]), below the drivers' reader threads.
//!
//! Scheduling jitter is tolerated explicitly, in one place: when the loop's thread wakes more than
//! `catch_up_after` past its deadline (it overran: the machine stalled it), the readers were probably
//! stalled too, and the arm's and FSR's newest samples predate the stall. Before the cycle goes on to
//! judge their freshness, [`UrCell`] waits at most `catch_up` (default 1 ms, half a cycle) for both
//! readers to publish a sample received after the deadline, polling their lock-free counters. A device
//! that is really silent gains nothing from this (its sample stays old and the loop faults on it in the
//! same cycle); a reader that was merely late is not mistaken for a silent device.

use std::time::Duration;

use super::realtime::{elevate_current_thread, Priority, LOOP_THREAD_FIFO};
use super::rtde::{RtdeArm, RtdeConfig, RtdeStats};
use super::serial::{FsrSerial, PadSerial, SerialConfig, SerialStats};
use super::DriverError;
use crate::hal::WallClock;
use crate::hal::{
    Arm, ArmError, ArmState, Clock, ForceCell, ForceSample, Nanos, PadFrame, Pose, PressurePad, SensorError,
};

/// Where the cell's three devices are, and the loop's tolerance of its own lateness.
#[derive(Debug, Clone)]
pub struct HardwareConfig {
    pub rtde: RtdeConfig,
    pub fsr: SerialConfig,
    pub pad: SerialConfig,
    /// A wake-up this late past its deadline counts as a stall of the loop's thread.
    pub catch_up_after: Duration,
    /// After such a stall, the longest wait for the readers to catch up (zero: never wait).
    pub catch_up: Duration,
}

impl HardwareConfig {
    /// The three devices with the default tolerance: a wake-up 1 ms late is a stall; wait up to 1 ms.
    pub fn new(rtde: RtdeConfig, fsr: SerialConfig, pad: SerialConfig) -> Self {
        Self { rtde, fsr, pad, catch_up_after: Duration::from_millis(1), catch_up: Duration::from_millis(1) }
    }

    /// Raises each driver's staleness backstop (`stale_after`) to twice the loop's limit for that device
    /// (`safety`'s staleness cycles at `control_period_s`) where it sits below it, so the loop's own stamp
    /// check decides (module doc) even when the envelope's limits are widened.
    pub fn with_backstops_above(
        mut self,
        safety: &crate::cell::safety::SafetyConfig,
        control_period_s: f64,
    ) -> Self {
        let above = |cycles: u32| Duration::from_secs_f64(2.0 * f64::from(cycles) * control_period_s);
        self.rtde.stale_after = self.rtde.stale_after.max(above(safety.max_arm_staleness_cycles));
        self.fsr.stale_after = self.fsr.stale_after.max(above(safety.max_fsr_staleness_cycles));
        self.pad.stale_after = self.pad.stale_after.max(above(safety.max_pad_staleness_cycles));
        self
    }
}

/// Link counters of the three devices and the loop's stalls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UrCellStats {
    pub arm: RtdeStats,
    pub force: SerialStats,
    pub pad: SerialStats,
    /// Wake-ups later than `catch_up_after`.
    pub late_wakeups: u64,
    /// Of those, the ones after which the readers had not caught up within `catch_up`.
    pub catch_up_timeouts: u64,
}

/// The real swab cell.
pub struct UrCell {
    arm: RtdeArm,
    force: FsrSerial,
    pad: PadSerial,
    clock: WallClock,
    loop_priority: Option<Priority>,
    catch_up_after: Nanos,
    catch_up: Nanos,
    late_wakeups: u64,
    catch_up_timeouts: u64,
}

impl UrCell {
    /// Connects to the controller (handshake, recipes, start) and opens both serial devices, all on one
    /// new monotonic clock.
    pub fn open(cfg: &HardwareConfig) -> Result<Self, DriverError> {
        let clock = WallClock::default();
        let arm = RtdeArm::connect(cfg.rtde.clone(), clock)?;
        let force = FsrSerial::open(cfg.fsr.clone(), clock)?;
        let pad = PadSerial::open(cfg.pad.clone(), clock)?;
        Ok(Self {
            arm,
            force,
            pad,
            clock,
            loop_priority: None,
            catch_up_after: cfg.catch_up_after.as_nanos() as Nanos,
            catch_up: cfg.catch_up.as_nanos() as Nanos,
            late_wakeups: 0,
            catch_up_timeouts: 0,
        })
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
    pub fn clock(&self) -> WallClock {
        self.clock
    }

    /// The priority the loop's thread obtained (`None` until the loop has slept once).
    pub fn loop_priority(&self) -> Option<Priority> {
        self.loop_priority
    }

    pub fn stats(&self) -> UrCellStats {
        UrCellStats {
            arm: self.arm.stats(),
            force: self.force.stats(),
            pad: self.pad.stats(),
            late_wakeups: self.late_wakeups,
            catch_up_timeouts: self.catch_up_timeouts,
        }
    }

    /// True once the arm's and the FSR's newest samples arrived at or after `t`.
    fn fed_since(&mut self, t: Nanos) -> bool {
        let arm = self.arm.snapshot().is_some_and(|s| s.received >= t);
        arm && self.force.last_rx().is_some_and(|r| r >= t)
    }

    /// After a late wake-up: gives the readers up to `catch_up` to publish what arrived during the stall.
    fn catch_up(&mut self, deadline: Nanos) {
        let until = self.clock.now() + self.catch_up;
        while !self.fed_since(deadline) {
            if self.clock.now() >= until {
                self.catch_up_timeouts += 1;
                return;
            }
            std::thread::yield_now();
        }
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
            self.loop_priority = Some(elevate_current_thread(LOOP_THREAD_FIFO));
        }
        self.clock.sleep_until(t);
        if self.clock.now() > t + self.catch_up_after {
            self.late_wakeups += 1;
            if self.catch_up > 0 {
                self.catch_up(t);
            }
        }
    }
}
