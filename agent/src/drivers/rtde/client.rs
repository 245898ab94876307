//! [`RtdeArm`]: the UR e-Series [`Arm`] over RTDE v2.
//!
//! `connect` performs the first handshake synchronously (so a wrong recipe or a refused version is an
//! error to the caller), then a supervisor thread owns the connection: it parses data packages as they
//! arrive (500 Hz), publishes the latest state through [`Latest`], and on a lost or silent connection
//! reconnects with exponential back-off. `read_state` and `servo` never wait on the network thread.

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, TryLockError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::proto::{self, FieldType, PackageStream, Reader};
use super::{INPUT_RECIPE, MODE_IDLE, MODE_SERVO, MODE_STOP, OUTPUT_RECIPE};
use crate::drivers::{DriverError, Latest};
use crate::hal::WallClock;
use crate::hal::{secs_to_nanos, Arm, ArmError, ArmState, Clock, Nanos, Pose};

/// Client settings.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct RtdeConfig {
    /// The controller's RTDE endpoint (port 30004 on a real robot).
    pub addr: SocketAddr,
    /// Output rate asked of the controller, Hz (e-Series: at most 500).
    pub frequency: f64,
    /// TCP connect timeout.
    pub connect_timeout: Duration,
    /// Time allowed for each handshake reply.
    pub handshake_timeout: Duration,
    /// `read_state` answers `Timeout` when the newest package arrived longer ago than this.
    pub stale_after: Duration,
    /// A connection silent for this long is dropped and re-established.
    pub reconnect_after_silence: Duration,
    /// First reconnection delay; doubles per failure up to `backoff_max`.
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// Write timeout for handshake-time packages; servo packages never wait (non-blocking send).
    pub write_timeout: Duration,
}

impl RtdeConfig {
    /// Defaults for a controller at `addr`: 500 Hz, stale after 20 ms (10 cycles), reconnect after 500 ms
    /// of silence, back-off 50 ms .. 2 s.
    pub fn new(addr: SocketAddr) -> Self {
        Self {
            addr,
            frequency: 500.0,
            connect_timeout: Duration::from_millis(1000),
            handshake_timeout: Duration::from_millis(1000),
            stale_after: Duration::from_millis(20),
            reconnect_after_silence: Duration::from_millis(500),
            backoff_initial: Duration::from_millis(50),
            backoff_max: Duration::from_secs(2),
            write_timeout: Duration::from_millis(2),
        }
    }

    fn validate(&self) -> Result<(), DriverError> {
        if !(self.frequency.is_finite() && self.frequency > 0.0 && self.frequency <= 500.0) {
            return Err(DriverError::InvalidConfig {
                field: "frequency",
                reason: format!("{} Hz is outside (0, 500]", self.frequency),
            });
        }
        let durations = [
            ("connect_timeout", self.connect_timeout),
            ("handshake_timeout", self.handshake_timeout),
            ("stale_after", self.stale_after),
            ("reconnect_after_silence", self.reconnect_after_silence),
            ("backoff_initial", self.backoff_initial),
            ("backoff_max", self.backoff_max),
            ("write_timeout", self.write_timeout),
        ];
        for (field, d) in durations {
            if d.is_zero() {
                return Err(DriverError::InvalidConfig { field, reason: "must be > 0".into() });
            }
        }
        if self.backoff_max < self.backoff_initial {
            return Err(DriverError::InvalidConfig {
                field: "backoff_max",
                reason: format!("{:?} is below backoff_initial {:?}", self.backoff_max, self.backoff_initial),
            });
        }
        Ok(())
    }
}

/// The controller's software version (`v` reply).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControllerVersion {
    pub major: u32,
    pub minor: u32,
    pub bugfix: u32,
    pub build: u32,
}

/// The latest decoded data package with its bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtdeSnapshot {
    /// The arm state; `stamp` is the controller's `timestamp` mapped onto the local clock.
    pub state: ArmState,
    /// Local clock when the package arrived.
    pub received: Nanos,
    /// The controller's `timestamp`, seconds since its start.
    pub controller_time: f64,
    /// UR `runtime_state` (2 = playing).
    pub runtime_state: u32,
    /// `output_int_register_24`: last counter the script applied.
    pub script_applied: i32,
    /// `output_int_register_25`: script state.
    pub script_state: i32,
    /// Which connection (1 = first) delivered this package.
    pub connection: u64,
}

/// Counters of the client, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RtdeStats {
    pub packages: u64,
    pub bad_packages: u64,
    pub text_messages: u64,
    pub connections: u64,
    pub failed_connects: u64,
    pub silence_reconnects: u64,
    pub servo_packages: u64,
    /// Servo packages not sent because the socket buffer was full (the cycle's target was skipped).
    pub servo_full: u64,
}

struct Conn {
    stream: TcpStream,
    input_recipe: u8,
}

#[derive(Default)]
struct Shared {
    latest: Latest<RtdeSnapshot>,
    version: Latest<ControllerVersion>,
    connected: AtomicBool,
    shutdown: AtomicBool,
    packages: AtomicU64,
    bad_packages: AtomicU64,
    text_messages: AtomicU64,
    connections: AtomicU64,
    failed_connects: AtomicU64,
    silence_reconnects: AtomicU64,
    servo_packages: AtomicU64,
    servo_full: AtomicU64,
    last_error: Mutex<Option<DriverError>>,
}

struct Session {
    stream: TcpStream,
    output_recipe: u8,
}

/// The UR e-Series arm over RTDE.
pub struct RtdeArm {
    cfg: RtdeConfig,
    clock: WallClock,
    shared: Arc<Shared>,
    writer: Arc<Mutex<Option<Conn>>>,
    thread: Option<JoinHandle<()>>,
    cache: Option<RtdeSnapshot>,
    out: Vec<u8>,
    counter: i32,
    stop_latched: bool,
}

impl RtdeArm {
    /// Connects, negotiates protocol v2, sets up both recipes, starts streaming and spawns the reader.
    pub fn connect(cfg: RtdeConfig, clock: WallClock) -> Result<Self, DriverError> {
        cfg.validate()?;
        let shared = Arc::new(Shared::default());
        let writer = Arc::new(Mutex::new(None));
        let mut ps = PackageStream::default();
        let session = handshake(&cfg, &shared, &writer, &mut ps)?;
        let (c2, s2, w2) = (cfg.clone(), shared.clone(), writer.clone());
        let thread = std::thread::Builder::new()
            .name("rtde-reader".into())
            .spawn(move || supervise(c2, clock, s2, w2, ps, session))
            .map_err(|e| DriverError::io("spawning the RTDE reader", &e))?;
        Ok(Self {
            cfg,
            clock,
            shared,
            writer,
            thread: Some(thread),
            cache: None,
            out: Vec::with_capacity(128),
            counter: 0,
            stop_latched: false,
        })
    }

    /// The latest package with bookkeeping (stale or not), without blocking.
    pub fn snapshot(&mut self) -> Option<RtdeSnapshot> {
        self.shared.latest.read(&mut self.cache)
    }

    /// The controller version reported at the last handshake.
    pub fn controller_version(&self) -> Option<ControllerVersion> {
        let mut c = None;
        self.shared.version.read(&mut c)
    }

    /// True while a session is established.
    pub fn is_connected(&self) -> bool {
        self.shared.connected.load(Ordering::Acquire)
    }

    /// The most recent connection or protocol error, if any.
    pub fn last_error(&self) -> Option<DriverError> {
        self.shared.last_error.lock().map(|g| g.clone()).unwrap_or(None)
    }

    /// Client counters.
    pub fn stats(&self) -> RtdeStats {
        let s = &self.shared;
        RtdeStats {
            packages: s.packages.load(Ordering::Relaxed),
            bad_packages: s.bad_packages.load(Ordering::Relaxed),
            text_messages: s.text_messages.load(Ordering::Relaxed),
            connections: s.connections.load(Ordering::Relaxed),
            failed_connects: s.failed_connects.load(Ordering::Relaxed),
            silence_reconnects: s.silence_reconnects.load(Ordering::Relaxed),
            servo_packages: s.servo_packages.load(Ordering::Relaxed),
            servo_full: s.servo_full.load(Ordering::Relaxed),
        }
    }

    /// Sends one input package (mode, fresh counter, target) without blocking on the network thread.
    fn send_inputs(&mut self, mode: i32, target: &[f64; 6]) -> Result<(), ArmError> {
        // The counter is the watchdog's "agent alive" signal: it changes on every update and skips 0,
        // which the script reads as "no agent yet".
        self.counter = self.counter.wrapping_add(1);
        if self.counter == 0 {
            self.counter = 1;
        }
        let mut guard = match self.writer.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            // The supervisor is swapping the connection right now.
            Err(TryLockError::WouldBlock) => return Err(ArmError::Disconnected),
        };
        let Some(conn) = guard.as_mut() else { return Err(ArmError::Disconnected) };
        let (recipe, counter) = (conn.input_recipe, self.counter);
        proto::encode_package(&mut self.out, proto::DATA_PACKAGE, |b| {
            b.push(recipe);
            b.extend_from_slice(&mode.to_be_bytes());
            b.extend_from_slice(&counter.to_be_bytes());
            for v in target {
                b.extend_from_slice(&v.to_be_bytes());
            }
        });
        match send_now(&conn.stream, &self.out) {
            SendOutcome::Sent => {
                self.shared.servo_packages.fetch_add(1, Ordering::Relaxed);
                Ok(())
            }
            // Nothing left: the stream is still in sync; this cycle's target is lost, the next one goes.
            SendOutcome::Full => {
                self.shared.servo_full.fetch_add(1, Ordering::Relaxed);
                Err(ArmError::Timeout)
            }
            SendOutcome::Partial | SendOutcome::Failed => {
                // A partial write desynchronises the stream: hand the connection back to the supervisor.
                let _ = conn.stream.shutdown(Shutdown::Both);
                *guard = None;
                Err(ArmError::Disconnected)
            }
        }
    }
}

impl Arm for RtdeArm {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        if !self.shared.connected.load(Ordering::Acquire) {
            return Err(ArmError::Disconnected);
        }
        let Some(snap) = self.shared.latest.read(&mut self.cache) else { return Err(ArmError::Timeout) };
        if self.clock.now().saturating_sub(snap.received) > self.cfg.stale_after.as_nanos() as Nanos {
            return Err(ArmError::Timeout);
        }
        Ok(snap.state)
    }

    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        if !target.is_finite() {
            return Err(ArmError::Rejected);
        }
        if self.stop_latched {
            return Err(ArmError::Stopped);
        }
        if !self.shared.connected.load(Ordering::Acquire) {
            return Err(ArmError::Disconnected);
        }
        let Some(snap) = self.shared.latest.read(&mut self.cache) else { return Err(ArmError::Timeout) };
        if !snap.state.safety_mode.allows_motion() {
            return Err(ArmError::Stopped);
        }
        if snap.runtime_state != proto::RUNTIME_PLAYING {
            // The servo script is not running: nobody would execute the target.
            return Err(ArmError::Rejected);
        }
        self.send_inputs(MODE_SERVO, &proto::pose_to_ur(target))
    }

    fn protective_stop(&mut self) -> Result<(), ArmError> {
        // Latch first: even if the link is down, no further target leaves this driver (and the script's
        // watchdog stops the robot when our updates cease).
        self.stop_latched = true;
        let hold = self.cache.map(|s| proto::pose_to_ur(&s.state.tcp)).unwrap_or([0.0; 6]);
        self.send_inputs(MODE_STOP, &hold)
    }

    fn clear_stop(&mut self) -> Result<(), ArmError> {
        // RTDE cannot unlock a protective stop: the operator does it on the pendant. We release our latch
        // only once the controller reports that motion is allowed again.
        let Some(snap) = self.snapshot() else { return Err(ArmError::Stopped) };
        if !self.is_connected() || !snap.state.safety_mode.allows_motion() {
            return Err(ArmError::Stopped);
        }
        self.stop_latched = false;
        self.send_inputs(MODE_IDLE, &proto::pose_to_ur(&snap.state.tcp))
    }
}

impl Drop for RtdeArm {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Release);
        if let Ok(mut g) = self.writer.lock() {
            if let Some(conn) = g.as_mut() {
                let mut buf = Vec::new();
                proto::encode_package(&mut buf, proto::PAUSE, |_| {});
                let _ = conn.stream.write_all(&buf);
                let _ = conn.stream.shutdown(Shutdown::Both);
            }
            *g = None;
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

enum SendOutcome {
    Sent,
    /// The socket buffer had no room: nothing was sent.
    Full,
    Partial,
    Failed,
}

/// One non-blocking `send` (MSG_DONTWAIT): the control thread never waits on the network, even when the
/// socket's buffer is full, and a dead peer gives an error instead of SIGPIPE (MSG_NOSIGNAL).
fn send_now(stream: &TcpStream, buf: &[u8]) -> SendOutcome {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid socket fd and a live buffer of `buf.len()` bytes.
    let n = unsafe {
        libc::send(
            stream.as_raw_fd(),
            buf.as_ptr().cast(),
            buf.len(),
            libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL,
        )
    };
    if n == buf.len() as isize {
        SendOutcome::Sent
    } else if n > 0 {
        SendOutcome::Partial
    } else {
        let e = std::io::Error::last_os_error();
        match e.kind() {
            std::io::ErrorKind::WouldBlock => SendOutcome::Full,
            std::io::ErrorKind::Interrupted => SendOutcome::Full,
            _ => SendOutcome::Failed,
        }
    }
}

fn record_error(shared: &Shared, e: DriverError) {
    tracing::warn!(error = %e, "RTDE");
    if let Ok(mut g) = shared.last_error.lock() {
        *g = Some(e);
    }
}

/// Connects and runs the RTDE v2 handshake; installs the writer half on success.
fn handshake(
    cfg: &RtdeConfig,
    shared: &Shared,
    writer: &Mutex<Option<Conn>>,
    ps: &mut PackageStream,
) -> Result<Session, DriverError> {
    let mut stream = TcpStream::connect_timeout(&cfg.addr, cfg.connect_timeout)
        .map_err(|e| DriverError::io("connecting to the RTDE server", &e))?;
    let setup = |e: std::io::Error| DriverError::io("configuring the RTDE socket", &e);
    stream.set_nodelay(true).map_err(setup)?;
    stream.set_read_timeout(Some(Duration::from_millis(10))).map_err(setup)?;
    stream.set_write_timeout(Some(cfg.handshake_timeout)).map_err(setup)?;
    ps.reset();
    let mut out = Vec::with_capacity(512);
    let t = cfg.handshake_timeout;
    let send = |stream: &mut TcpStream, out: &[u8], ctx: &'static str| {
        stream.write_all(out).map_err(|e| DriverError::io(ctx, &e))
    };

    // 'V': protocol version 2.
    proto::encode_package(&mut out, proto::REQUEST_PROTOCOL_VERSION, |b| {
        b.extend_from_slice(&proto::PROTOCOL_VERSION.to_be_bytes())
    });
    send(&mut stream, &out, "requesting the RTDE protocol version")?;
    let r = ps.expect(&mut stream, proto::REQUEST_PROTOCOL_VERSION, t, "protocol version reply")?;
    if Reader::new(&ps.bytes()[r], b'V').u8()? != 1 {
        return Err(DriverError::VersionRefused { version: proto::PROTOCOL_VERSION });
    }

    // 'v': controller version.
    proto::encode_package(&mut out, proto::GET_URCONTROL_VERSION, |_| {});
    send(&mut stream, &out, "requesting the controller version")?;
    let r = ps.expect(&mut stream, proto::GET_URCONTROL_VERSION, t, "controller version reply")?;
    let mut rd = Reader::new(&ps.bytes()[r], b'v');
    let version =
        ControllerVersion { major: rd.u32()?, minor: rd.u32()?, bugfix: rd.u32()?, build: rd.u32()? };
    shared.version.publish(version);

    // 'O': output recipe at the configured frequency.
    let names = OUTPUT_RECIPE.join(",");
    proto::encode_package(&mut out, proto::SETUP_OUTPUTS, |b| {
        b.extend_from_slice(&cfg.frequency.to_be_bytes());
        b.extend_from_slice(names.as_bytes());
    });
    send(&mut stream, &out, "setting up the RTDE outputs")?;
    let r = ps.expect(&mut stream, proto::SETUP_OUTPUTS, t, "output setup reply")?;
    let mut rd = Reader::new(&ps.bytes()[r], b'O');
    let output_recipe = rd.u8()?;
    let types = proto::parse_recipe_types(&OUTPUT_RECIPE, rd.rest())?;
    check_types(&OUTPUT_RECIPE, &types, &OUTPUT_TYPES)?;

    // 'I': input recipe (registers the script reads).
    let names = INPUT_RECIPE.join(",");
    proto::encode_package(&mut out, proto::SETUP_INPUTS, |b| b.extend_from_slice(names.as_bytes()));
    send(&mut stream, &out, "setting up the RTDE inputs")?;
    let r = ps.expect(&mut stream, proto::SETUP_INPUTS, t, "input setup reply")?;
    let mut rd = Reader::new(&ps.bytes()[r], b'I');
    let input_recipe = rd.u8()?;
    let types = proto::parse_recipe_types(&INPUT_RECIPE, rd.rest())?;
    check_types(&INPUT_RECIPE, &types, &INPUT_TYPES)?;

    // 'S': start.
    proto::encode_package(&mut out, proto::START, |_| {});
    send(&mut stream, &out, "starting RTDE streaming")?;
    let r = ps.expect(&mut stream, proto::START, t, "start reply")?;
    if Reader::new(&ps.bytes()[r], b'S').u8()? != 1 {
        return Err(DriverError::Refused { what: "start streaming" });
    }

    stream
        .set_write_timeout(Some(cfg.write_timeout))
        .map_err(|e| DriverError::io("configuring the RTDE socket", &e))?;
    let write_half = stream.try_clone().map_err(|e| DriverError::io("cloning the RTDE socket", &e))?;
    *writer.lock().unwrap_or_else(|p| p.into_inner()) = Some(Conn { stream: write_half, input_recipe });
    shared.connections.fetch_add(1, Ordering::Relaxed);
    shared.connected.store(true, Ordering::Release);
    Ok(Session { stream, output_recipe })
}

const OUTPUT_TYPES: [FieldType; 8] = [
    FieldType::Double,
    FieldType::Vector6d,
    FieldType::Vector6d,
    FieldType::Int32,
    FieldType::Int32,
    FieldType::Uint32,
    FieldType::Int32,
    FieldType::Int32,
];

const INPUT_TYPES: [FieldType; 8] = [
    FieldType::Int32,
    FieldType::Int32,
    FieldType::Double,
    FieldType::Double,
    FieldType::Double,
    FieldType::Double,
    FieldType::Double,
    FieldType::Double,
];

fn check_types(names: &[&str], got: &[FieldType], expected: &[FieldType]) -> Result<(), DriverError> {
    for (index, ((n, g), e)) in names.iter().zip(got).zip(expected).enumerate() {
        if g != e {
            return Err(DriverError::TypeMismatch {
                index,
                name: n.to_string(),
                expected: e.name(),
                got: g.name().to_string(),
            });
        }
    }
    Ok(())
}

/// Maps controller timestamps onto the local clock: the offset is the smallest `arrival - controller
/// time` seen on this connection (the least-delayed package), so stamps are measurement times, never
/// later than arrival, and monotonic across reconnections.
struct StampMapper {
    offset: Option<i128>,
    last: Nanos,
}

impl StampMapper {
    fn map(&mut self, controller_secs: f64, arrival: Nanos) -> Nanos {
        let ts = secs_to_nanos(controller_secs) as i128;
        let d = arrival as i128 - ts;
        let off = self.offset.map_or(d, |o| o.min(d));
        self.offset = Some(off);
        let stamp = (ts + off).clamp(0, arrival as i128) as Nanos;
        self.last = self.last.max(stamp);
        self.last
    }
}

fn decode_data(payload: &[u8], recipe: u8) -> Result<(f64, ArmState, u32, i32, i32), DriverError> {
    let mut r = Reader::new(payload, proto::DATA_PACKAGE);
    let id = r.u8()?;
    if id != recipe {
        return Err(DriverError::WrongRecipe { expected: recipe, got: id });
    }
    let ts = r.f64()?;
    let tcp = r.vec6()?;
    let joints = r.vec6()?;
    let robot_mode = proto::robot_mode_from_code(r.i32()?);
    let safety_mode = proto::safety_mode_from_code(r.i32()?);
    let runtime = r.u32()?;
    let applied = r.i32()?;
    let script_state = r.i32()?;
    let state = ArmState { stamp: 0, tcp: proto::pose_from_ur(&tcp), joints, robot_mode, safety_mode };
    Ok((ts, state, runtime, applied, script_state))
}

/// The reader/supervisor thread: stream packages, reconnect on loss or silence.
fn supervise(
    cfg: RtdeConfig,
    clock: WallClock,
    shared: Arc<Shared>,
    writer: Arc<Mutex<Option<Conn>>>,
    mut ps: PackageStream,
    first: Session,
) {
    crate::drivers::realtime::elevate_current_thread(crate::drivers::realtime::DATA_THREAD_FIFO);
    let mut session = Some(first);
    let mut backoff = cfg.backoff_initial;
    let mut mapper = StampMapper { offset: None, last: 0 };
    while !shared.shutdown.load(Ordering::Acquire) {
        let Some(Session { mut stream, output_recipe }) = session.take() else {
            std::thread::sleep(backoff);
            match handshake(&cfg, &shared, &writer, &mut ps) {
                Ok(s) => {
                    session = Some(s);
                    backoff = cfg.backoff_initial;
                }
                Err(e) => {
                    shared.failed_connects.fetch_add(1, Ordering::Relaxed);
                    record_error(&shared, e);
                    backoff = (backoff * 2).min(cfg.backoff_max);
                }
            }
            continue;
        };
        mapper.offset = None;
        let connection = shared.connections.load(Ordering::Relaxed);
        let mut last_rx = Instant::now();
        let lost = loop {
            if shared.shutdown.load(Ordering::Acquire) {
                break None;
            }
            match ps.next_package() {
                Ok(Some((proto::DATA_PACKAGE, r))) => {
                    let arrival = clock.now();
                    last_rx = Instant::now();
                    match decode_data(&ps.bytes()[r], output_recipe) {
                        Ok((ts, mut state, runtime_state, script_applied, script_state)) => {
                            state.stamp = mapper.map(ts, arrival);
                            shared.latest.publish(RtdeSnapshot {
                                state,
                                received: arrival,
                                controller_time: ts,
                                runtime_state,
                                script_applied,
                                script_state,
                                connection,
                            });
                            shared.packages.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => {
                            shared.bad_packages.fetch_add(1, Ordering::Relaxed);
                            record_error(&shared, e);
                        }
                    }
                    continue;
                }
                Ok(Some((proto::TEXT_MESSAGE, r))) => {
                    shared.text_messages.fetch_add(1, Ordering::Relaxed);
                    let mut rd = Reader::new(&ps.bytes()[r], proto::TEXT_MESSAGE);
                    if let Ok(msg) = rd.short_str() {
                        tracing::info!(message = %String::from_utf8_lossy(msg), "RTDE controller message");
                    }
                    continue;
                }
                // Replies to our pause on shutdown, or anything else: not state, ignore.
                Ok(Some(_)) => continue,
                Ok(None) => {}
                Err(e) => break Some(e),
            }
            if last_rx.elapsed() > cfg.reconnect_after_silence {
                shared.silence_reconnects.fetch_add(1, Ordering::Relaxed);
                break Some(DriverError::Timeout {
                    context: "RTDE data stream silent",
                    millis: cfg.reconnect_after_silence.as_millis() as u64,
                });
            }
            match ps.fill(&mut stream) {
                Ok(0) => {
                    break Some(DriverError::Io {
                        context: "reading RTDE data",
                        kind: std::io::ErrorKind::UnexpectedEof,
                        message: "connection closed by the controller".into(),
                    })
                }
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => break Some(DriverError::io("reading RTDE data", &e)),
            }
        };
        shared.connected.store(false, Ordering::Release);
        *writer.lock().unwrap_or_else(|p| p.into_inner()) = None;
        let _ = stream.shutdown(Shutdown::Both);
        if let Some(e) = lost {
            record_error(&shared, e);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_use_least_delayed_offset_and_stay_monotonic() {
        let mut m = StampMapper { offset: None, last: 0 };
        // Controller at 1.000 s arrives at local 5.003 s (3 ms late): offset 4.003 s.
        assert_eq!(m.map(1.000, 5_003_000_000), 5_003_000_000);
        // Next package at 1.002 s arrives after 1 ms: offset shrinks to 4.001 s, stamp 5.003 s (clamped).
        assert_eq!(m.map(1.002, 5_003_000_000), 5_003_000_000);
        // 1.004 s arriving at 5.010 s (delayed): stamped at its measurement time 5.005 s, not at arrival.
        assert_eq!(m.map(1.004, 5_010_000_000), 5_005_000_000);
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = RtdeConfig::new("127.0.0.1:30004".parse().unwrap());
        c.frequency = 501.0;
        assert!(matches!(c.validate(), Err(DriverError::InvalidConfig { field: "frequency", .. })));
        let mut c = RtdeConfig::new("127.0.0.1:30004".parse().unwrap());
        c.stale_after = Duration::ZERO;
        assert!(matches!(c.validate(), Err(DriverError::InvalidConfig { field: "stale_after", .. })));
    }
}
