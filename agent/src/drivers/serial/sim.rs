//! Simulators of the FSR microcontroller (~1 kHz ADC samples) and the pad (100 Hz 16x16 scans), writing
//! the real framing to a pseudo-terminal, with fault injection for tests: corrupt and truncated frames,
//! sequence gaps, line noise, out-of-range values, and silence.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::frame::{self, PAD_PAYLOAD};
use super::port::Pty;
use crate::drivers::DriverError;
use crate::hal::PAD_CELLS;

/// A fault applied to the next frame the simulator sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Injection {
    /// Flip a payload bit after the CRC was computed.
    Corrupt,
    /// Send only the first half of the frame.
    Truncate,
    /// Skip this many sequence numbers (frames "lost" by the device).
    SkipSeq(u32),
    /// Send this many noise bytes (never containing a sync byte) before the frame.
    Noise(usize),
    /// A frame with a valid CRC but impossible content (FSR: ADC count 4096; pad: an FSR frame).
    OutOfRange,
}

/// Simulator counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimStats {
    /// Intact frames written.
    pub sent: u64,
    /// Frames written with an injected fault.
    pub injected: u64,
    /// Frames not written because nobody drained the pty.
    pub overflowed: u64,
    /// Longest time between two frames written while the device was not paused, ns (the simulator's
    /// own scheduling jitter, before the pty's).
    pub max_write_gap: u64,
}

/// Injections queued and not yet applied, at most.
const INJECTION_CAPACITY: usize = 256;

struct Shared {
    /// The producer side of the injection queue. Only callers of [`DeviceSim::inject`] lock it; the
    /// device's thread owns the consumer, so a caller descheduled while holding this lock (a test thread
    /// at normal priority on a loaded machine) can never stall the device.
    injections: Mutex<rtrb::Producer<Injection>>,
    /// Injections queued so far, and applied to a frame so far: equal when all are done.
    queued: AtomicU64,
    applied: AtomicU64,
    paused: AtomicBool,
    shutdown: AtomicBool,
    sent: AtomicU64,
    injected: AtomicU64,
    overflowed: AtomicU64,
    max_write_gap: AtomicU64,
    /// [`epoch_stamp`](crate::drivers::epoch_stamp) of the last frame written (0: none yet).
    last_write: AtomicU64,
}

/// A cloneable, thread-safe view of a device simulator's progress, for a test that keeps the loop in
/// lock-step with what the simulator has written (see `agent/tests/it/loop_over_drivers.rs`).
#[derive(Clone)]
pub struct SimProbe {
    shared: Arc<Shared>,
    period: Duration,
}

impl SimProbe {
    /// Frames written so far, intact or with an injected fault (each one the receiver must account for).
    pub fn frames_written(&self) -> u64 {
        self.shared.sent.load(Ordering::Acquire) + self.shared.injected.load(Ordering::Acquire)
    }
    /// True while silenced by [`DeviceSim::set_paused`].
    pub fn paused(&self) -> bool {
        self.shared.paused.load(Ordering::Acquire)
    }
    /// Time since the last frame was written (`None`: none yet).
    pub fn since_last_write(&self) -> Option<Duration> {
        crate::drivers::since_epoch_stamp(self.shared.last_write.load(Ordering::Acquire))
    }
    /// The device's sampling (or polling) period.
    pub fn period(&self) -> Duration {
        self.period
    }
}

/// Fills one frame's payload for a sequence number; `false`: the device has nothing to send this period
/// (its sensor is silent), and the sequence number is not used up.
type PayloadFn = Box<dyn FnMut(u32, &mut Vec<u8>) -> bool + Send>;

/// A device simulator thread writing frames of one kind to a pty.
pub struct DeviceSim {
    path: String,
    period: Duration,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl DeviceSim {
    fn spawn(kind: u8, period: Duration, payload: PayloadFn) -> Result<Self, DriverError> {
        if period.is_zero() {
            return Err(DriverError::InvalidConfig { field: "period", reason: "must be > 0".into() });
        }
        let pty = Pty::open()?;
        let path = pty.path().to_string();
        let (producer, consumer) = rtrb::RingBuffer::new(INJECTION_CAPACITY);
        let shared = Arc::new(Shared {
            injections: Mutex::new(producer),
            queued: AtomicU64::new(0),
            applied: AtomicU64::new(0),
            paused: AtomicBool::new(false),
            shutdown: AtomicBool::new(false),
            sent: AtomicU64::new(0),
            injected: AtomicU64::new(0),
            overflowed: AtomicU64::new(0),
            max_write_gap: AtomicU64::new(0),
            last_write: AtomicU64::new(0),
        });
        let s2 = shared.clone();
        let thread = std::thread::Builder::new()
            .name("serial-sim".into())
            .spawn(move || run(pty, kind, period, payload, consumer, s2))
            .map_err(|e| DriverError::io("spawning a device simulator", &e))?;
        Ok(Self { path, period, shared, thread: Some(thread) })
    }

    /// The pty slave path a driver opens.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// A view of the simulator's progress that other threads can hold.
    pub fn probe(&self) -> SimProbe {
        SimProbe { shared: self.shared.clone(), period: self.period }
    }

    /// Queues a fault for the next frame (waits while [`INJECTION_CAPACITY`] faults are pending; the
    /// device never waits on this).
    pub fn inject(&self, i: Injection) {
        let mut p = self.shared.injections.lock().unwrap_or_else(|p| p.into_inner());
        while p.push(i).is_err() {
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.shared.queued.fetch_add(1, Ordering::AcqRel);
    }

    /// True once every queued fault has been applied to a frame.
    pub fn injections_done(&self) -> bool {
        self.shared.applied.load(Ordering::Acquire) == self.shared.queued.load(Ordering::Acquire)
    }

    /// Silences (true) or resumes (false) the device; the sequence keeps counting while silent only by
    /// the frames actually sent (a paused device sends nothing and skips nothing).
    pub fn set_paused(&self, paused: bool) {
        self.shared.paused.store(paused, Ordering::Release);
    }

    /// Counters.
    pub fn stats(&self) -> SimStats {
        SimStats {
            sent: self.shared.sent.load(Ordering::Relaxed),
            injected: self.shared.injected.load(Ordering::Relaxed),
            overflowed: self.shared.overflowed.load(Ordering::Relaxed),
            max_write_gap: self.shared.max_write_gap.load(Ordering::Relaxed),
        }
    }
}

impl Drop for DeviceSim {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The FSR microcontroller: one 12-bit ADC sample per period (default 1 ms).
pub struct FsrSimulator;

impl FsrSimulator {
    /// Spawns the device; `adc(seq)` gives the count for each sequence number (masked to 12 bits).
    pub fn spawn(
        period: Duration,
        adc: impl Fn(u32) -> u16 + Send + 'static,
    ) -> Result<DeviceSim, DriverError> {
        DeviceSim::spawn(
            frame::KIND_FSR,
            period,
            Box::new(move |seq, out| {
                out.extend_from_slice(&(adc(seq) & 0x0FFF).to_le_bytes());
                true
            }),
        )
    }

    /// Spawns the device sampling an external source once per period: `sample()` gives the ADC count
    /// (masked to 12 bits), or `None` when the sensor has nothing to give (the device stays silent).
    pub fn spawn_source(
        period: Duration,
        mut sample: impl FnMut() -> Option<u16> + Send + 'static,
    ) -> Result<DeviceSim, DriverError> {
        DeviceSim::spawn(
            frame::KIND_FSR,
            period,
            Box::new(move |_, out| match sample() {
                Some(adc) => {
                    out.extend_from_slice(&(adc & 0x0FFF).to_le_bytes());
                    true
                }
                None => false,
            }),
        )
    }
}

/// The pad: one 16x16 scan of 12-bit values per period (default 10 ms).
pub struct PadSimulator;

impl PadSimulator {
    /// Spawns the device; `scan(seq, cells)` fills each frame (values masked to 12 bits).
    pub fn spawn(
        period: Duration,
        scan: impl Fn(u32, &mut [[u16; PAD_CELLS]; PAD_CELLS]) + Send + 'static,
    ) -> Result<DeviceSim, DriverError> {
        let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
        let mut packed = [0u8; PAD_PAYLOAD];
        DeviceSim::spawn(
            frame::KIND_PAD,
            period,
            Box::new(move |seq, out| {
                scan(seq, &mut cells);
                frame::pack12(&cells, &mut packed);
                out.extend_from_slice(&packed);
                true
            }),
        )
    }

    /// Spawns the pad scanning an external source once per period: `scan(cells)` fills the frame (values
    /// masked to 12 bits) and returns `false` when the pad has nothing to give (the device stays silent).
    pub fn spawn_source(
        period: Duration,
        mut scan: impl FnMut(&mut [[u16; PAD_CELLS]; PAD_CELLS]) -> bool + Send + 'static,
    ) -> Result<DeviceSim, DriverError> {
        let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
        let mut packed = [0u8; PAD_PAYLOAD];
        DeviceSim::spawn(
            frame::KIND_PAD,
            period,
            Box::new(move |_, out| {
                if !scan(&mut cells) {
                    return false;
                }
                frame::pack12(&cells, &mut packed);
                out.extend_from_slice(&packed);
                true
            }),
        )
    }
}

/// Writes all of `buf` to the non-blocking master. `Ok(false)`: the pty was full before the first byte
/// (the frame is dropped, as a device's full USB buffer would); a started frame is always finished.
fn write_frame(w: &mut std::fs::File, mut buf: &[u8], shared: &Shared) -> bool {
    let mut started = false;
    let deadline = Instant::now() + Duration::from_millis(200);
    while !buf.is_empty() {
        match w.write(buf) {
            Ok(n) => {
                started = true;
                buf = &buf[n..];
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if !started || Instant::now() > deadline || shared.shutdown.load(Ordering::Acquire) {
                    return started;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(_) => return started,
        }
    }
    true
}

fn run(
    mut pty: Pty,
    kind: u8,
    period: Duration,
    mut payload: PayloadFn,
    mut injections: rtrb::Consumer<Injection>,
    shared: Arc<Shared>,
) {
    crate::drivers::realtime::elevate_current_thread(crate::drivers::realtime::SIM_DEVICE_FIFO);
    let mut seq: u32 = 0;
    let mut body = Vec::with_capacity(PAD_PAYLOAD);
    let mut out = Vec::with_capacity(PAD_PAYLOAD + 16);
    let mut next = Instant::now();
    // The last frame written since the device last resumed (pauses are not jitter).
    let mut last_write: Option<Instant> = None;
    // A fault taken from the queue that waits for the next frame actually sent.
    let mut pending: Option<Injection> = None;
    while !shared.shutdown.load(Ordering::Acquire) {
        let now = Instant::now();
        if now < next {
            std::thread::sleep((next - now).min(Duration::from_millis(2)));
            continue;
        }
        next += period;
        if now > next + period * 20 {
            // Far behind on a loaded machine: resume the cadence rather than bursting.
            next = now + period;
        }
        if shared.paused.load(Ordering::Acquire) {
            last_write = None;
            continue;
        }
        let inj = pending.take().or_else(|| injections.pop().ok());
        if let Some(Injection::SkipSeq(n)) = inj {
            seq = seq.wrapping_add(n);
        }
        body.clear();
        if !payload(seq, &mut body) {
            // The sensor had nothing: a queued fault waits for the next frame that is sent.
            if let Some(Injection::SkipSeq(n)) = inj {
                seq = seq.wrapping_sub(n);
            }
            pending = inj;
            continue;
        }
        if inj.is_some() {
            shared.applied.fetch_add(1, Ordering::AcqRel);
        }
        let mut frame_kind = kind;
        if inj == Some(Injection::OutOfRange) {
            if kind == frame::KIND_FSR {
                body.clear();
                body.extend_from_slice(&4096u16.to_le_bytes());
            } else {
                // A well-formed frame of the other device's kind: valid CRC, wrong device.
                frame_kind = frame::KIND_FSR;
                body.clear();
                body.extend_from_slice(&100u16.to_le_bytes());
            }
        }
        frame::encode_frame(&mut out, frame_kind, seq, &body);
        match inj {
            Some(Injection::Corrupt) => out[frame::HEADER_LEN] ^= 0x10,
            Some(Injection::Truncate) => out.truncate(out.len() / 2),
            Some(Injection::Noise(n)) => {
                // 0x00..: never the sync byte 0xA5.
                let noise: Vec<u8> = (0..n).map(|i| (i % 0x80) as u8).collect();
                out.splice(0..0, noise);
            }
            _ => {}
        }
        if write_frame(&mut pty.master, &out, &shared) {
            let now = Instant::now();
            if let Some(l) = last_write {
                shared.max_write_gap.fetch_max(now.duration_since(l).as_nanos() as u64, Ordering::Relaxed);
            }
            last_write = Some(now);
            shared.last_write.store(crate::drivers::epoch_stamp(), Ordering::Release);
            match inj {
                Some(Injection::Corrupt | Injection::Truncate | Injection::OutOfRange) => {
                    shared.injected.fetch_add(1, Ordering::Relaxed)
                }
                _ => shared.sent.fetch_add(1, Ordering::Relaxed),
            };
        } else {
            shared.overflowed.fetch_add(1, Ordering::Relaxed);
        }
        seq = seq.wrapping_add(1);
    }
}
