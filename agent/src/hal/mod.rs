//! Hardware abstraction: one trait per device of a swab cell, implemented by the simulated cell
//! ([`crate::sim`]) and by the real drivers (UR e-Series over RTDE, the FSR in the sponge, the 16x16 pad).
//! The control loop is written against these traits only, so it cannot tell simulation from hardware.
//!
//! Conventions shared by every trait:
//! - Time is [`Nanos`]: nanoseconds on the cell's monotonic [`Clock`]; every sample carries the stamp at
//!   which it was *measured* (not read), so the loop can judge staleness itself.
//! - Lengths in metres, angles in radians, forces in newtons. Poses are the TCP in the robot base frame
//!   (UR convention: z up, away from the base plate).
//! - A read returns the latest sample the device has, which may be old; it fails only when the device
//!   cannot answer at all. Deciding whether a sample is fresh enough is the caller's job.
//! - Errors are small `Copy` enums: cheap to return from the 500 Hz loop, no allocation.
//!
//! The tool's nominal geometry ([`tool::ToolGeometry`]) lives here too: the real tool has it as the
//! simulated one does, and the loop builds its servo targets from it.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub mod tool;

pub use tool::ToolGeometry;

/// Nanoseconds on the cell's monotonic clock.
pub type Nanos = u64;

/// Nanoseconds per second.
pub const NANOS_PER_SEC: Nanos = 1_000_000_000;

/// Converts seconds to [`Nanos`] (negative or non-finite inputs give 0).
pub fn secs_to_nanos(s: f64) -> Nanos {
    if s.is_finite() && s > 0.0 {
        (s * NANOS_PER_SEC as f64).round() as Nanos
    } else {
        0
    }
}

/// Converts [`Nanos`] to seconds.
pub fn nanos_to_secs(n: Nanos) -> f64 {
    n as f64 / NANOS_PER_SEC as f64
}

/// A TCP pose in the robot base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position of the tool centre point, metres.
    pub position: Vector3<f64>,
    /// Orientation of the tool frame.
    pub orientation: UnitQuaternion<f64>,
}

impl Pose {
    /// A pose from a position and an orientation.
    pub fn new(position: Vector3<f64>, orientation: UnitQuaternion<f64>) -> Self {
        Self { position, orientation }
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite()) && self.orientation.coords.iter().all(|v| v.is_finite())
    }

    /// Applies a roll increment about the tool's own roll axis, the paper's eq. (q):
    /// q_new = q_current ⊗ q_increment, with q_increment = (sin(θ/2) about the axis, cos(θ/2)).
    pub fn with_roll_increment(&self, axis: &nalgebra::Unit<Vector3<f64>>, dtheta: f64) -> Self {
        let inc = UnitQuaternion::from_axis_angle(axis, dtheta);
        Self { position: self.position, orientation: self.orientation * inc }
    }
}

/// The robot controller's mode (UR's `robot_mode`, RTDE output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RobotMode {
    Disconnected,
    ConfirmSafety,
    Booting,
    PowerOff,
    PowerOn,
    Idle,
    Backdrive,
    Running,
    UpdatingFirmware,
}

/// The safety system's mode (UR's `safety_status`, RTDE output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SafetyMode {
    Normal,
    Reduced,
    ProtectiveStop,
    Recovery,
    SafeguardStop,
    SystemEmergencyStop,
    RobotEmergencyStop,
    Violation,
    Fault,
}

impl SafetyMode {
    /// True when the robot will execute motion commands in this mode.
    pub fn allows_motion(self) -> bool {
        matches!(self, SafetyMode::Normal | SafetyMode::Reduced)
    }
}

/// One reading of the arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmState {
    /// When the controller measured this state.
    pub stamp: Nanos,
    /// Actual TCP pose.
    pub tcp: Pose,
    /// Actual joint positions, radians, base to wrist 3.
    pub joints: [f64; 6],
    pub robot_mode: RobotMode,
    pub safety_mode: SafetyMode,
}

/// What went wrong talking to the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ArmError {
    #[error("arm connection lost")]
    Disconnected,
    #[error("arm did not answer in time")]
    Timeout,
    #[error("arm is in a protective or emergency stop")]
    Stopped,
    #[error("arm refused the servo target (outside its limits or not running)")]
    Rejected,
}

/// The robot arm, driven by servo targets at the control rate (UR: `servoL` through RTDE registers).
///
/// Guarantees an implementation must keep:
/// - `read_state` never blocks longer than one control period; its `stamp` is monotonic.
/// - `servo` sends one target for the next cycle; the arm tracks it with its own finite bandwidth and
///   a latency of one or two cycles. A target is never queued behind an older one.
/// - `protective_stop` stops motion as fast as the arm's safety system allows; it latches until the
///   operator clears it (simulation: until [`Arm::clear_stop`]).
pub trait Arm {
    /// Latest measured state.
    fn read_state(&mut self) -> Result<ArmState, ArmError>;
    /// Commands the TCP target pose for the next cycle.
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError>;
    /// Triggers a protective stop.
    fn protective_stop(&mut self) -> Result<(), ArmError>;
    /// Clears a latched protective stop where the implementation allows it (returns `Stopped` otherwise).
    fn clear_stop(&mut self) -> Result<(), ArmError>;
}

/// One sample of the embedded force-sensing resistor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ForceSample {
    /// When the ADC converted this sample.
    pub stamp: Nanos,
    /// Raw ADC count (12 bit: 0..=4095).
    pub adc: u16,
    /// Device sequence number (wraps); a gap means dropped samples.
    pub seq: u32,
}

/// Pad geometry: cells per side.
pub const PAD_CELLS: usize = 16;
/// Pad geometry: cell pitch, metres (16 cells over the 10 cm site).
pub const PAD_PITCH_M: f64 = 0.1 / PAD_CELLS as f64;

/// One frame of the 16x16 FSR pad.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PadFrame {
    /// When the frame's scan completed.
    pub stamp: Nanos,
    /// Raw 12-bit cell values, `cells[row][col]`; row along the pad's y axis, col along its x axis.
    pub cells: [[u16; PAD_CELLS]; PAD_CELLS],
    /// Device sequence number (wraps).
    pub seq: u32,
}

/// What went wrong reading a sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SensorError {
    #[error("sensor link lost")]
    Disconnected,
    #[error("sensor has produced no sample yet")]
    NoData,
    #[error("sensor sent a corrupt frame")]
    Corrupt,
    /// The link is up but the device has gone quiet: its newest sample is older than the driver's limit.
    /// Drivers return it instead of a sample too old for anyone to use; the control loop judges freshness
    /// itself, in its own control cycles, from the stamps of the samples it does get.
    #[error("sensor has gone quiet: its newest sample is older than the driver's staleness limit")]
    Stale,
}

/// The force-sensing resistor inside the sponge: raw ADC counts, calibrated by the caller.
///
/// Guarantees: `read_force` never blocks; it returns the latest sample with its measurement stamp.
pub trait ForceCell {
    fn read_force(&mut self) -> Result<ForceSample, SensorError>;
}

/// The 16x16 FSR matrix pad (10 cm x 10 cm) under the sampling site.
///
/// Guarantees: `read_frame` never blocks; it returns the latest complete frame.
pub trait PressurePad {
    fn read_frame(&mut self) -> Result<PadFrame, SensorError>;
}

/// The cell's time source.
///
/// Guarantees: `now` is monotonic (never goes back). `sleep_until` returns at or after `t`
/// (immediately when `t` has passed). A simulated clock *advances* the simulated world to `t`,
/// so simulated time runs as fast as the CPU allows.
pub trait Clock {
    fn now(&self) -> Nanos;
    fn sleep_until(&mut self, t: Nanos);
}

/// Everything a cell loop needs: an arm, the embedded FSR, the pad and a clock.
/// Implemented by the simulated cell and by the real one (`drivers::hardware::UrCell`).
pub trait CellHardware: Arm + ForceCell + PressurePad + Clock {}
impl<T: Arm + ForceCell + PressurePad + Clock> CellHardware for T {}

/// The wall clock for hardware: monotonic time since construction. `Copy`, so every driver and the cell
/// loop can hold a copy of the same origin: sample stamps and the loop's `now` are on one time base.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    origin: std::time::Instant,
}

impl Default for WallClock {
    fn default() -> Self {
        Self { origin: std::time::Instant::now() }
    }
}

impl Clock for WallClock {
    fn now(&self) -> Nanos {
        self.origin.elapsed().as_nanos() as Nanos
    }
    fn sleep_until(&mut self, t: Nanos) {
        let now = self.now();
        if t > now {
            std::thread::sleep(std::time::Duration::from_nanos(t - now));
        }
    }
}

/// A virtual clock that only moves when told to: for tests and for devices without physics.
#[derive(Debug, Default, Clone)]
pub struct VirtualClock {
    now: Nanos,
}

impl VirtualClock {
    /// Moves time forward by `dt` (never back).
    pub fn advance(&mut self, dt: Nanos) {
        self.now = self.now.saturating_add(dt);
    }
}

impl Clock for VirtualClock {
    fn now(&self) -> Nanos {
        self.now
    }
    fn sleep_until(&mut self, t: Nanos) {
        self.now = self.now.max(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roll_increment_composes_on_the_right() {
        let axis = Vector3::y_axis();
        let p = Pose::new(Vector3::zeros(), UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0));
        let q = p.with_roll_increment(&axis, 0.05);
        let (_, pitch, _) = q.orientation.euler_angles();
        assert!((pitch - 0.15).abs() < 1e-12, "pitch {pitch}");
    }

    #[test]
    fn virtual_clock_is_monotonic() {
        let mut c = VirtualClock::default();
        c.sleep_until(10);
        c.sleep_until(5);
        assert_eq!(c.now(), 10);
        c.advance(3);
        assert_eq!(c.now(), 13);
    }

    #[test]
    fn seconds_conversions() {
        assert_eq!(secs_to_nanos(0.002), 2_000_000);
        assert_eq!(secs_to_nanos(f64::NAN), 0);
        assert!((nanos_to_secs(1_500_000_000) - 1.5).abs() < 1e-15);
    }
}
