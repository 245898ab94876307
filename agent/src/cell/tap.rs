//! The telemetry tap: what the 500 Hz swab loop hands to the recorder. Samples are fixed-size and `Copy`,
//! pushed into a bounded lock-free queue (`rtrb`) that is allocated once, in [`tap`]. A push never
//! allocates, locks or blocks: when the queue is full the sample is counted as dropped and discarded.

use crate::cell::safety::Fault;
use crate::hal::{Nanos, Pose, PAD_CELLS};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use swab_common::trace::{Phase, TraceRow};

/// One control cycle: the swab's trace row (it already holds force, reference, roll, TCP position, phase,
/// mode, region, beta, centroid, D and FuzzyEn) plus what the row leaves out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleSample {
    /// Time since the swab's first cycle, ns (the row's `t_s` in integer form, for exact timestamps).
    pub t_ns: Nanos,
    pub row: TraceRow,
    /// Measured TCP orientation, quaternion (x, y, z, w).
    pub tcp_orientation: [f64; 4],
}

/// A pad frame, in calibrated units (the ones the centroid and coverage use), pushed when a new frame
/// arrived. f32 halves the slot size; the pad's 12-bit counts times its gain lose nothing at 24 bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadSample {
    pub t_ns: Nanos,
    /// Device sequence number of the frame.
    pub seq: u32,
    pub phase: Phase,
    /// `forces[row][col]`, row along the pad's y axis, col along its x axis.
    pub forces: [[f32; PAD_CELLS]; PAD_CELLS],
}

/// A fault latched by the safety envelope, as it happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetySample {
    pub t_ns: Nanos,
    /// The phase the swab was in when the fault was raised.
    pub phase: Phase,
    pub fault: Fault,
}

/// What travels through the tap's queue. Every slot is pad-frame sized (~1 KB): boxing the frame would
/// allocate in the 500 Hz step, and the slots are allocated once, in [`tap`].
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TapEvent {
    Cycle(CycleSample),
    PadFrame(PadSample),
    Safety(SafetySample),
}

impl TapEvent {
    pub fn t_ns(&self) -> Nanos {
        match self {
            TapEvent::Cycle(c) => c.t_ns,
            TapEvent::PadFrame(p) => p.t_ns,
            TapEvent::Safety(s) => s.t_ns,
        }
    }
}

/// The real-time end of the tap, owned by the swab task.
pub struct Tap {
    producer: rtrb::Producer<TapEvent>,
    dropped: Arc<AtomicU64>,
    last_pad_seq: Option<u32>,
}

/// The recorder's end of the tap.
pub struct TapReceiver {
    consumer: rtrb::Consumer<TapEvent>,
    dropped: Arc<AtomicU64>,
}

/// Default queue length: 2048 events are ~4 s of a 500 Hz swab (a cycle plus a 100 Hz pad frame per five
/// cycles), ample slack for a recorder thread that drains every few milliseconds. ~2 MB.
pub const DEFAULT_TAP_CAPACITY: usize = 2048;

/// A tap and its receiver over a queue of `capacity` events (allocated here, once).
pub fn tap(capacity: usize) -> (Tap, TapReceiver) {
    let (producer, consumer) = rtrb::RingBuffer::new(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    (Tap { producer, dropped: dropped.clone(), last_pad_seq: None }, TapReceiver { consumer, dropped })
}

impl Tap {
    fn push(&mut self, event: TapEvent) {
        if self.producer.push(event).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Records one cycle; pushes the pad frame first when `pad_seq` is new since the last cycle.
    pub fn cycle(
        &mut self,
        t_ns: Nanos,
        row: &TraceRow,
        tcp: &Pose,
        pad_seq: Option<u32>,
        pad: &[[f64; PAD_CELLS]; PAD_CELLS],
    ) {
        if pad_seq.is_some() && pad_seq != self.last_pad_seq {
            self.last_pad_seq = pad_seq;
            let mut forces = [[0.0f32; PAD_CELLS]; PAD_CELLS];
            for (dst, src) in forces.iter_mut().zip(pad.iter()) {
                for (d, s) in dst.iter_mut().zip(src.iter()) {
                    *d = *s as f32;
                }
            }
            let seq = pad_seq.unwrap_or(0);
            self.push(TapEvent::PadFrame(PadSample { t_ns, seq, phase: row.phase, forces }));
        }
        let q = tcp.orientation.coords;
        self.push(TapEvent::Cycle(CycleSample { t_ns, row: *row, tcp_orientation: [q.x, q.y, q.z, q.w] }));
    }

    /// Records a latched fault.
    pub fn safety(&mut self, t_ns: Nanos, phase: Phase, fault: Fault) {
        self.push(TapEvent::Safety(SafetySample { t_ns, phase, fault }));
    }

    /// Events discarded so far because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

impl TapReceiver {
    pub fn pop(&mut self) -> Option<TapEvent> {
        self.consumer.pop().ok()
    }
    /// Events the tap discarded because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
    /// True once the tap (and so the swab task holding it) is gone.
    pub fn is_abandoned(&self) -> bool {
        self.consumer.is_abandoned()
    }
    /// Events waiting in the queue.
    pub fn pending(&self) -> usize {
        self.consumer.slots()
    }

    /// Hands every event to `f` as it arrives, sleeping `poll` while the queue is empty, until `stop` is set
    /// or the tap is dropped; then drains what is left (everything pushed before either is already queued).
    /// Ends at `f`'s first error. Runs on the consumer's thread, never the loop's.
    pub fn drain_until<E>(
        &mut self,
        stop: &AtomicBool,
        poll: Duration,
        mut f: impl FnMut(&TapEvent) -> Result<(), E>,
    ) -> Result<(), E> {
        loop {
            let mut n = 0usize;
            while let Some(ev) = self.pop() {
                f(&ev)?;
                n += 1;
            }
            if n == 0 {
                if stop.load(Ordering::Acquire) || self.is_abandoned() {
                    while let Some(ev) = self.pop() {
                        f(&ev)?;
                    }
                    return Ok(());
                }
                std::thread::sleep(poll);
            }
        }
    }
}
