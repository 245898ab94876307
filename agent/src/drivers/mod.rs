//! Hardware drivers for a real swab cell, implementing the [`crate::hal`] traits:
//!
//! - [`rtde`]: the UR e-Series over RTDE protocol version 2 (TCP port 30004): the client [`rtde::RtdeArm`]
//!   (an [`Arm`](crate::hal::Arm)), the wire codec, and a loopback server simulator [`rtde::RtdeSimServer`]
//!   driven by any [`Arm`](crate::hal::Arm) standing for the robot's physics. The URScript program the robot
//!   runs is `agent/urscript/swab_servo.script`.
//! - [`serial`]: the embedded FSR (ADC samples, ~1 kHz) and the 16x16 pad (12-bit frames, >= 100 Hz) over
//!   framed serial links (sync, sequence number, CRC-16/CCITT-FALSE; see `docs/protocols.md`), their reader
//!   threads, and pseudo-terminal simulators of both devices.
//! - [`calibration`]: ADC counts to newtons (monotone interpolation of a characterisation table) and the
//!   pad's per-cell gain and offset.
//! - [`doctor`]: probes the configured hardware and returns a printable commissioning report.
//! - [`hardware`]: [`hardware::UrCell`], the three drivers on one clock as a `CellHardware`: the same cell
//!   loop that swabs the simulated cell swabs a real one.
//! - [`realtime`]: best-effort `SCHED_FIFO` (or nice) for the loop and the threads that feed it.
//! - [`rig`]: [`rig::EmulatedCell`], one simulated cell's physics on the wall clock behind the RTDE controller
//!   simulator and both device simulators, so the whole loop is tested over a socket and two ptys.
//!
//! Every driver runs its I/O on its own thread and publishes the latest sample through [`Latest`], so the
//! trait reads never block, never allocate and never wait on a lock held across I/O.
//!
//! Where this departs from the obvious reading of the HAL, and why:
//! - Serial stamps are the host time a frame was read: the frames carry no device clock (adding one would
//!   need drift tracking between the MCU crystal and the host), so ~1 ms of USB latency is uncompensated.
//! - Staleness is judged twice. The cell loop's safety envelope faults (`Fault::Stale`) on the first cycle
//!   whose newest sample is more than 3 control cycles old by its stamp, counted on the loop's clock; the
//!   drivers keep returning the latest sample with its true stamp until then. Past a larger backstop
//!   (`stale_after`, 10 cycles for the FSR and the arm) a driver answers `SensorError::Stale` /
//!   `ArmError::Timeout` instead, for callers that do not read stamps; it sits above the loop's limit so
//!   the loop's report names the staleness rather than a generic device error.
//! - `Arm::clear_stop` on the real arm only releases the driver's latch once the controller reports that
//!   motion is allowed: RTDE cannot unlock a protective stop (the operator does, on the pendant).
//! - The RTDE simulator reports a watchdog trip as a latched protective stop, while the shipped script's
//!   `rtde_set_watchdog(..., "stop")` stops the program: both halt the arm and need an operator.

pub mod calibration;
pub mod doctor;
pub mod hardware;
pub mod realtime;
pub mod rig;
pub mod rtde;
pub mod serial;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, TryLockError};
use std::time::Instant;

/// What went wrong setting up or running a driver (the per-cycle trait errors stay the small
/// [`crate::hal::ArmError`] / [`crate::hal::SensorError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error("{context}: I/O error {kind:?}: {message}")]
    Io { context: &'static str, kind: std::io::ErrorKind, message: String },
    #[error("{context}: timed out after {millis} ms")]
    Timeout { context: &'static str, millis: u64 },
    #[error("RTDE: the controller refused protocol version {version}")]
    VersionRefused { version: u16 },
    #[error("RTDE: expected a '{expected}' package, got type {got:#04x}")]
    UnexpectedPackage { expected: char, got: u8 },
    #[error("RTDE: '{package}' package payload is {len} bytes, needs at least {need}")]
    ShortPayload { package: char, len: usize, need: usize },
    #[error("RTDE: package size field {size} is invalid (must be 3..=65535 and fit the buffer)")]
    BadPackageSize { size: usize },
    #[error("RTDE: recipe variable #{index} '{name}' is not known to the controller")]
    VariableNotFound { index: usize, name: String },
    #[error("RTDE: input variable #{index} '{name}' is already in use by another client")]
    InputInUse { index: usize, name: String },
    #[error("RTDE: recipe variable #{index} '{name}' has type {got}, the driver expects {expected}")]
    TypeMismatch { index: usize, name: String, expected: &'static str, got: String },
    #[error("RTDE: recipe reply lists {got} types for {expected} variables")]
    RecipeLength { expected: usize, got: usize },
    #[error("RTDE: the controller refused to {what}")]
    Refused { what: &'static str },
    #[error("RTDE: data package for recipe {got}, expected recipe {expected}")]
    WrongRecipe { expected: u8, got: u8 },
    #[error("invalid configuration: {field}: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    #[error("calibration table: {reason} (at point {index})")]
    BadCalibrationTable { index: usize, reason: &'static str },
    #[error("pad calibration: cell [{row}][{col}]: {reason}")]
    BadPadCalibration { row: usize, col: usize, reason: &'static str },
    #[error("pad calibration: {reason}")]
    BadPadCalibrationFile { reason: String },
    #[error("calibration file {path}: {reason}")]
    BadCalibrationFile { path: String, reason: String },
    #[error("serial device {path}: {reason}")]
    Serial { path: String, reason: String },
}

impl DriverError {
    pub(crate) fn io(context: &'static str, e: &std::io::Error) -> Self {
        DriverError::Io { context, kind: e.kind(), message: e.to_string() }
    }
}

/// Nanoseconds since a process-wide origin + 1 (0 stays free for "never"): simulators record when they
/// last wrote so a test can tell a device that is behind its schedule from one that is silent.
pub(crate) fn epoch_stamp() -> u64 {
    static ORIGIN: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed().as_nanos() as u64 + 1
}

/// Time since an [`epoch_stamp`] (`None` for 0, "never").
pub(crate) fn since_epoch_stamp(stamp: u64) -> Option<std::time::Duration> {
    (stamp != 0).then(|| std::time::Duration::from_nanos(epoch_stamp().saturating_sub(stamp)))
}

/// The latest value published by an I/O thread, read without blocking.
///
/// The writer holds the lock only for a copy. The reader uses `try_lock`; when the writer holds it at that
/// instant the reader gets the previous value it saw (at most one publication old), so it never waits.
pub struct Latest<T: Copy> {
    slot: Mutex<Option<T>>,
    version: AtomicU64,
}

impl<T: Copy> Default for Latest<T> {
    fn default() -> Self {
        Self { slot: Mutex::new(None), version: AtomicU64::new(0) }
    }
}

impl<T: Copy> Latest<T> {
    /// Publishes a new value (I/O thread side).
    pub fn publish(&self, value: T) {
        let mut guard = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        *guard = Some(value);
        self.version.fetch_add(1, Ordering::Release);
    }

    /// Forgets the value (e.g. on reconnection).
    pub fn clear(&self) {
        let mut guard = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        *guard = None;
        self.version.fetch_add(1, Ordering::Release);
    }

    /// Number of publications so far.
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::Acquire)
    }

    /// Reads the latest value into `cache` without blocking; returns the value (possibly `cache`'s previous
    /// content when the writer is mid-copy).
    pub fn read(&self, cache: &mut Option<T>) -> Option<T> {
        match self.slot.try_lock() {
            Ok(guard) => *cache = *guard,
            Err(TryLockError::Poisoned(p)) => *cache = *p.into_inner(),
            Err(TryLockError::WouldBlock) => {}
        }
        *cache
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latest_reads_what_was_published_and_forgets_on_clear() {
        let l = Latest::<u32>::default();
        let mut cache = None;
        assert_eq!(l.read(&mut cache), None);
        l.publish(7);
        l.publish(9);
        assert_eq!(l.read(&mut cache), Some(9));
        assert_eq!(l.version(), 2);
        l.clear();
        assert_eq!(l.read(&mut cache), None);
    }

    #[test]
    fn latest_falls_back_to_cache_while_writer_holds_lock() {
        let l = Latest::<u32>::default();
        let mut cache = None;
        l.publish(1);
        assert_eq!(l.read(&mut cache), Some(1));
        let _held = l.slot.lock().unwrap();
        // The writer "holds" the slot: the read must not block and must return the cached value.
        assert_eq!(l.read(&mut cache), Some(1));
    }
}
