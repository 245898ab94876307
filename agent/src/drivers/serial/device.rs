//! Serial device drivers: one reader thread per device decodes frames, accounts for every rejected or
//! missing one, and publishes the latest good sample; the trait reads never block. A read returns the
//! latest sample with the host time it arrived as its stamp (the HAL convention: the control loop judges
//! freshness in its own cycles), and fails with [`SensorError::Stale`] once the device has been quiet for
//! longer than `stale_after`, a backstop for callers that do not look at stamps.

use std::io::Read;
use std::os::fd::AsFd;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::frame::{self, Decoded, FrameDecoder};
use super::port;
use crate::drivers::{DriverError, Latest};
use crate::hal::WallClock;
use crate::hal::{Clock, ForceCell, ForceSample, Nanos, PadFrame, PressurePad, SensorError, PAD_CELLS};

/// Settings of one serial device.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct SerialConfig {
    /// Device path (`/dev/ttyACM0`, a pty slave ...).
    pub path: String,
    /// Line rate (the pad needs >= 460800 on a real UART: 395-byte frames at 100 Hz).
    pub baud: u32,
    /// Reads fail with [`SensorError::Stale`] once the newest good frame is older than this. The cell loop
    /// faults earlier, at 3 control cycles, from the stamps; this backstop sits above it so the loop's
    /// report names the staleness instead of a generic device error.
    pub stale_after: Duration,
    /// A partial frame with no new byte for this long is dropped as truncated.
    pub idle_flush: Duration,
    /// Delay between attempts to reopen a lost device.
    pub reopen_every: Duration,
}

impl SerialConfig {
    /// The FSR (~1 kHz): the backstop is 20 ms, 10 control cycles at 500 Hz (the loop faults at 3).
    pub fn fsr(path: impl Into<String>) -> Self {
        Self {
            path: path.into(),
            baud: 921600,
            stale_after: Duration::from_millis(20),
            idle_flush: Duration::from_millis(50),
            reopen_every: Duration::from_millis(200),
        }
    }

    /// The pad (100 Hz): the backstop is 50 ms, five frame periods (the loop faults at 15 cycles, 30 ms).
    pub fn pad(path: impl Into<String>) -> Self {
        Self { stale_after: Duration::from_millis(50), ..Self::fsr(path) }
    }

    fn validate(&self) -> Result<(), DriverError> {
        for (field, d) in [
            ("stale_after", self.stale_after),
            ("idle_flush", self.idle_flush),
            ("reopen_every", self.reopen_every),
        ] {
            if d.is_zero() {
                return Err(DriverError::InvalidConfig { field, reason: "must be > 0".into() });
            }
        }
        if self.path.is_empty() {
            return Err(DriverError::InvalidConfig { field: "path", reason: "empty device path".into() });
        }
        Ok(())
    }
}

/// What a device's link has seen since it was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SerialStats {
    /// Frames with a valid header, CRC and values, passed on.
    pub frames_ok: u64,
    /// Frames with a bad CRC or an impossible header, skipped.
    pub corrupt: u64,
    /// Frames cut short, skipped.
    pub truncated: u64,
    /// Frames missing by sequence gaps (sent by the device, never received).
    pub dropped: u64,
    /// Frames with a valid CRC but impossible values (ADC > 4095) or another device's kind, skipped.
    pub rejected: u64,
    /// Backward sequence jumps (the device restarted).
    pub seq_resets: u64,
    /// Noise bytes discarded while hunting for sync.
    pub bytes_skipped: u64,
    /// Transitions into the staleness fault seen by this handle's reads.
    pub stale_faults: u64,
    /// Times the device was lost and reopened.
    pub reopens: u64,
    /// Latest sequence number.
    pub last_seq: Option<u32>,
    /// Local time of the newest good frame.
    pub last_rx: Option<Nanos>,
    /// The device is currently unreachable.
    pub link_lost: bool,
    /// Longest time between two good frames as the reader received them, ns (device, transport and
    /// reader jitter together; silences included).
    pub max_rx_gap: u64,
}

/// A sample type carried by the framing.
pub trait Sample: Copy + Send + 'static {
    /// The frame kind carrying it.
    const KIND: u8;
    /// Builds a sample from a CRC-checked payload; `None` when its values are impossible.
    fn decode(payload: &[u8], seq: u32, stamp: Nanos) -> Option<Self>;
}

impl Sample for ForceSample {
    const KIND: u8 = frame::KIND_FSR;
    fn decode(payload: &[u8], seq: u32, stamp: Nanos) -> Option<Self> {
        let adc = u16::from_le_bytes([*payload.first()?, *payload.get(1)?]);
        // A 12-bit converter cannot produce more than 4095.
        (adc <= 4095).then_some(ForceSample { stamp, adc, seq })
    }
}

impl Sample for PadFrame {
    const KIND: u8 = frame::KIND_PAD;
    fn decode(payload: &[u8], seq: u32, stamp: Nanos) -> Option<Self> {
        if payload.len() != frame::PAD_PAYLOAD {
            return None;
        }
        let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
        frame::unpack12(payload, &mut cells);
        Some(PadFrame { stamp, cells, seq })
    }
}

#[derive(Default)]
struct Counters {
    frames_ok: AtomicU64,
    corrupt: AtomicU64,
    truncated: AtomicU64,
    dropped: AtomicU64,
    rejected: AtomicU64,
    seq_resets: AtomicU64,
    bytes_skipped: AtomicU64,
    reopens: AtomicU64,
    last_seq: AtomicU64,
    /// Local time of the newest good frame + 1 (0: none yet).
    last_rx: AtomicU64,
    max_rx_gap: AtomicU64,
    link_lost: AtomicBool,
    shutdown: AtomicBool,
}

/// A framed serial device: [`FsrSerial`] or [`PadSerial`].
pub struct SerialDevice<T: Sample> {
    cfg: SerialConfig,
    clock: WallClock,
    latest: Arc<Latest<T>>,
    counters: Arc<Counters>,
    thread: Option<JoinHandle<()>>,
    cache: Option<T>,
    in_fault: bool,
    stale_faults: u64,
}

/// The embedded FSR over serial.
pub type FsrSerial = SerialDevice<ForceSample>;
/// The 16x16 pad over serial.
pub type PadSerial = SerialDevice<PadFrame>;

impl<T: Sample> SerialDevice<T> {
    /// Opens the device in raw mode and starts its reader thread.
    pub fn open(cfg: SerialConfig, clock: WallClock) -> Result<Self, DriverError> {
        cfg.validate()?;
        let file = port::open_raw(&cfg.path, cfg.baud)?;
        let latest = Arc::new(Latest::default());
        let counters = Arc::new(Counters::default());
        let (c2, l2, k2) = (cfg.clone(), latest.clone(), counters.clone());
        let thread = std::thread::Builder::new()
            .name(format!("serial-{}", cfg.path.rsplit('/').next().unwrap_or("dev")))
            .spawn(move || read_loop::<T>(file, c2, clock, l2, k2))
            .map_err(|e| DriverError::io("spawning a serial reader", &e))?;
        Ok(Self {
            cfg,
            clock,
            latest,
            counters,
            thread: Some(thread),
            cache: None,
            in_fault: false,
            stale_faults: 0,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &SerialConfig {
        &self.cfg
    }

    /// Local time of the newest good frame (`None`: none yet); two atomic loads, for the control thread.
    pub fn last_rx(&self) -> Option<Nanos> {
        self.counters.last_rx.load(Ordering::Acquire).checked_sub(1)
    }

    /// Link counters.
    pub fn stats(&self) -> SerialStats {
        let c = &self.counters;
        let seq = c.last_seq.load(Ordering::Acquire);
        let rx = c.last_rx.load(Ordering::Acquire);
        SerialStats {
            frames_ok: c.frames_ok.load(Ordering::Relaxed),
            corrupt: c.corrupt.load(Ordering::Relaxed),
            truncated: c.truncated.load(Ordering::Relaxed),
            dropped: c.dropped.load(Ordering::Relaxed),
            rejected: c.rejected.load(Ordering::Relaxed),
            seq_resets: c.seq_resets.load(Ordering::Relaxed),
            bytes_skipped: c.bytes_skipped.load(Ordering::Relaxed),
            stale_faults: self.stale_faults,
            reopens: c.reopens.load(Ordering::Relaxed),
            // Stored as seq + 1 so that 0 means "none".
            last_seq: seq.checked_sub(1).map(|s| s as u32),
            last_rx: rx.checked_sub(1),
            link_lost: c.link_lost.load(Ordering::Acquire),
            max_rx_gap: c.max_rx_gap.load(Ordering::Relaxed),
        }
    }

    /// The latest sample if the link is up and it is fresh; staleness is judged here, at read time, so it
    /// is raised within `stale_after` of the last good frame whatever the reader thread is doing.
    fn read_latest(&mut self) -> Result<T, SensorError> {
        if self.counters.link_lost.load(Ordering::Acquire) {
            return Err(SensorError::Disconnected);
        }
        let Some(sample) = self.latest.read(&mut self.cache) else { return Err(SensorError::NoData) };
        let last_rx = self.counters.last_rx.load(Ordering::Acquire).saturating_sub(1);
        if is_stale(last_rx, self.clock.now(), self.cfg.stale_after) {
            if !self.in_fault {
                self.in_fault = true;
                self.stale_faults += 1;
            }
            return Err(SensorError::Stale);
        }
        self.in_fault = false;
        Ok(sample)
    }
}

/// The staleness rule: a sample received at `last_rx` is stale at `now` when older than `stale_after`.
pub fn is_stale(last_rx: Nanos, now: Nanos, stale_after: Duration) -> bool {
    now.saturating_sub(last_rx) > stale_after.as_nanos() as Nanos
}

impl ForceCell for SerialDevice<ForceSample> {
    fn read_force(&mut self) -> Result<ForceSample, SensorError> {
        self.read_latest()
    }
}

impl PressurePad for SerialDevice<PadFrame> {
    fn read_frame(&mut self) -> Result<PadFrame, SensorError> {
        self.read_latest()
    }
}

impl<T: Sample> Drop for SerialDevice<T> {
    fn drop(&mut self) {
        self.counters.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn handle_event<T: Sample>(
    ev: Decoded,
    dec: &FrameDecoder,
    clock: &WallClock,
    latest: &Latest<T>,
    c: &Counters,
    last_seq: &mut Option<u32>,
) {
    match ev {
        Decoded::Corrupt => {
            c.corrupt.fetch_add(1, Ordering::Relaxed);
        }
        Decoded::Truncated => {
            c.truncated.fetch_add(1, Ordering::Relaxed);
        }
        Decoded::Frame { kind, seq } => {
            let now = clock.now();
            let sample = if kind == T::KIND { T::decode(dec.payload(), seq, now) } else { None };
            let Some(sample) = sample else {
                c.rejected.fetch_add(1, Ordering::Relaxed);
                return;
            };
            if let Some(last) = *last_seq {
                let gap = seq.wrapping_sub(last);
                if gap == 0 || gap >= 1 << 31 {
                    c.seq_resets.fetch_add(1, Ordering::Relaxed);
                } else {
                    c.dropped.fetch_add(u64::from(gap - 1), Ordering::Relaxed);
                }
            }
            *last_seq = Some(seq);
            latest.publish(sample);
            if let Some(prev) = c.last_rx.load(Ordering::Relaxed).checked_sub(1) {
                c.max_rx_gap.fetch_max(now.saturating_sub(prev), Ordering::Relaxed);
            }
            c.last_seq.store(u64::from(seq) + 1, Ordering::Release);
            c.last_rx.store(now + 1, Ordering::Release);
            c.frames_ok.fetch_add(1, Ordering::Relaxed);
        }
    }
}

fn read_loop<T: Sample>(
    file: std::fs::File,
    cfg: SerialConfig,
    clock: WallClock,
    latest: Arc<Latest<T>>,
    c: Arc<Counters>,
) {
    crate::drivers::realtime::elevate_current_thread(crate::drivers::realtime::DATA_THREAD_FIFO);
    let mut dec = FrameDecoder::default();
    let mut last_seq = None;
    let mut file = Some(file);
    let mut last_byte = Instant::now();
    while !c.shutdown.load(Ordering::Acquire) {
        let Some(f) = file.as_mut() else {
            std::thread::sleep(cfg.reopen_every);
            if let Ok(f) = port::open_raw(&cfg.path, cfg.baud) {
                file = Some(f);
                dec = FrameDecoder::default();
                c.reopens.fetch_add(1, Ordering::Relaxed);
                c.link_lost.store(false, Ordering::Release);
            }
            continue;
        };
        let lost = match port::wait_readable(f.as_fd(), Duration::from_millis(2)) {
            Ok(true) => match f.read(dec.spare()) {
                // Readable yet nothing to read: the line hung up (a tty's end of file).
                Ok(0) => true,
                Ok(n) => {
                    dec.commit(n);
                    last_byte = Instant::now();
                    while let Some(ev) = dec.next_event() {
                        handle_event(ev, &dec, &clock, &latest, &c, &mut last_seq);
                    }
                    false
                }
                Err(e) => {
                    !matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted)
                }
            },
            Ok(false) => {
                if dec.has_partial() && last_byte.elapsed() > cfg.idle_flush {
                    if let Some(ev) = dec.flush_partial() {
                        handle_event(ev, &dec, &clock, &latest, &c, &mut last_seq);
                    }
                }
                false
            }
            Err(_) => true,
        };
        c.bytes_skipped.store(dec.skipped_bytes, Ordering::Relaxed);
        if lost {
            tracing::warn!(path = %cfg.path, "serial device lost; reopening");
            c.link_lost.store(true, Ordering::Release);
            file = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staleness_rule_is_strictly_older_than_the_window() {
        let w = Duration::from_millis(6);
        assert!(!is_stale(1_000_000, 7_000_000, w), "exactly 6 ms old is still fresh");
        assert!(is_stale(1_000_000, 7_000_001, w));
        assert!(!is_stale(5_000_000, 1_000_000, w), "a clock read before the stamp is not stale");
    }

    #[test]
    fn fsr_decode_rejects_impossible_counts() {
        assert_eq!(
            ForceSample::decode(&4095u16.to_le_bytes(), 3, 9),
            Some(ForceSample { stamp: 9, adc: 4095, seq: 3 })
        );
        assert_eq!(ForceSample::decode(&4096u16.to_le_bytes(), 3, 9), None);
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = SerialConfig::fsr("/dev/null");
        c.stale_after = Duration::ZERO;
        assert!(matches!(c.validate(), Err(DriverError::InvalidConfig { field: "stale_after", .. })));
    }
}
