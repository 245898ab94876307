//! The swab's trace sink: one [`TraceRow`] per recorded cycle into a buffer reserved in `start` (rows past
//! its capacity are not kept, so the step never allocates), and the same row, with the TCP orientation and
//! any new pad frame, into the recorder's [`Tap`] when one is attached.

use super::centroid::PadForces;
use crate::cell::tap::Tap;
use crate::hal::{Nanos, Pose};
use swab_common::trace::TraceRow;

/// Where a swab's rows go.
#[derive(Default)]
pub(super) struct TraceSink {
    rows: Vec<TraceRow>,
    tap: Option<Tap>,
}

impl TraceSink {
    /// Streams every row, new pad frame and fault into `tap` from now on.
    pub fn attach(&mut self, tap: Tap) {
        self.tap = Some(tap);
    }

    /// Empties the buffer and reserves room for `rows` rows (before the first cycle).
    pub fn reserve(&mut self, rows: usize) {
        self.rows = Vec::with_capacity(rows);
    }

    /// One cycle's row, at `t_ns` after the swab's first cycle, with the measured TCP and the pad frame
    /// (`pad_seq` tells the tap whether it is new).
    pub fn push(&mut self, t_ns: Nanos, row: TraceRow, tcp: &Pose, pad_seq: Option<u32>, pad: &PadForces) {
        if let Some(tap) = self.tap.as_mut() {
            tap.cycle(t_ns, &row, tcp, pad_seq, pad);
        }
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        }
    }

    /// A latched fault, for the tap.
    pub fn fault(
        &mut self,
        t_ns: Nanos,
        phase: swab_common::trace::Phase,
        fault: crate::cell::safety::Fault,
    ) {
        if let Some(tap) = self.tap.as_mut() {
            tap.safety(t_ns, phase, fault);
        }
    }

    /// The rows so far, leaving the buffer empty.
    pub fn take(&mut self) -> Vec<TraceRow> {
        std::mem::take(&mut self.rows)
    }
}
