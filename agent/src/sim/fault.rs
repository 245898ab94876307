//! Scriptable fault injection: a list of timed events in [`super::SimConfig::faults`].
//!
//! Windowed faults (dropout, stale, NaN pose, jitter) are active on `[at_s, at_s + duration_s)`;
//! one-shot faults (protective stop, wetness jump) fire once when simulated time reaches `at_s`;
//! spikes replace the next `samples` sensor samples taken at or after `at_s`.
//!
//! NaN: the FSR and pad deliver integers, so a NaN cannot appear in their raw data (a corrupt serial frame is
//! a `SensorError::Corrupt`, modelled by the dropout faults' error choice). The one place a real cell hands the
//! loop floating-point values it did not compute is the arm's state (RTDE sends IEEE doubles):
//! [`FaultKind::ArmPoseNan`] makes the reported TCP position and joints NaN for the window.

use serde::{Deserialize, Serialize};

use super::error::SimError;
use crate::hal::{secs_to_nanos, Nanos, PAD_CELLS};

/// Which sensor a sensor fault hits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sensor {
    /// The embedded FSR.
    Fsr,
    /// The 16x16 pad.
    Pad,
}

/// One kind of fault.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub enum FaultKind {
    /// The sensor does not answer: reads fail with `SensorError::Disconnected` (or `Corrupt` when
    /// `corrupt` is set) for the window.
    Dropout { sensor: Sensor, duration_s: f64, corrupt: bool },
    /// The sensor keeps answering with the last sample taken before the window (same stamp and sequence).
    Stale { sensor: Sensor, duration_s: f64 },
    /// The FSR's next `samples` samples read `adc` instead of the measurement.
    FsrSpike { adc: u16, samples: u32 },
    /// The pad's next `samples` frames have cell (row, col) at `value`.
    PadSpike { row: usize, col: usize, value: u16, samples: u32 },
    /// The arm's reported TCP position and joints are NaN for the window (a corrupt RTDE packet).
    ArmPoseNan { duration_s: f64 },
    /// The safety system latches a protective stop.
    ProtectiveStop,
    /// Each control cycle in the window adds 0..=`extra_cycles` (uniform, seeded) to the servo latency.
    LatencyJitter { duration_s: f64, extra_cycles: u32 },
    /// The sponge suddenly absorbs liquid (a splash): wetness rises by `delta` (clamped to 1).
    WetnessJump { delta: f64 },
}

/// A fault at a simulated time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// Simulated time at which the fault starts, seconds since the cell was created.
    pub at_s: f64,
    pub kind: FaultKind,
}

impl FaultEvent {
    pub fn new(at_s: f64, kind: FaultKind) -> Self {
        Self { at_s, kind }
    }

    pub(crate) fn validate(&self, index: usize) -> Result<(), SimError> {
        let bad = |reason| Err(SimError::BadFault { index, reason });
        if !self.at_s.is_finite() || self.at_s < 0.0 {
            return bad("at_s must be finite and >= 0");
        }
        let duration_ok = |d: f64| d.is_finite() && d > 0.0;
        match self.kind {
            FaultKind::Dropout { duration_s, .. }
            | FaultKind::Stale { duration_s, .. }
            | FaultKind::ArmPoseNan { duration_s }
            | FaultKind::LatencyJitter { duration_s, .. }
                if !duration_ok(duration_s) =>
            {
                bad("duration_s must be finite and > 0")
            }
            FaultKind::LatencyJitter { extra_cycles, .. } if extra_cycles == 0 || extra_cycles > 8 => {
                bad("extra_cycles must be in 1..=8")
            }
            FaultKind::FsrSpike { adc, samples } if adc > 4095 || samples == 0 => {
                bad("FsrSpike needs adc <= 4095 and samples >= 1")
            }
            FaultKind::PadSpike { row, col, value, samples }
                if row >= PAD_CELLS || col >= PAD_CELLS || value > 4095 || samples == 0 =>
            {
                bad("PadSpike needs row, col < 16, value <= 4095 and samples >= 1")
            }
            FaultKind::WetnessJump { delta } if !(delta.is_finite() && delta > 0.0 && delta <= 1.0) => {
                bad("WetnessJump delta must be in (0, 1]")
            }
            _ => Ok(()),
        }
    }

    pub(crate) fn start(&self) -> Nanos {
        secs_to_nanos(self.at_s)
    }

    /// End of a windowed fault (start for one-shot faults).
    pub(crate) fn end(&self) -> Nanos {
        let d = match self.kind {
            FaultKind::Dropout { duration_s, .. }
            | FaultKind::Stale { duration_s, .. }
            | FaultKind::ArmPoseNan { duration_s }
            | FaultKind::LatencyJitter { duration_s, .. } => duration_s,
            _ => 0.0,
        };
        secs_to_nanos(self.at_s + d)
    }

    pub(crate) fn active_at(&self, t: Nanos) -> bool {
        t >= self.start() && t < self.end()
    }
}
