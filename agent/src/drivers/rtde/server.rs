//! [`RtdeSimServer`]: an RTDE v2 controller on loopback, driven by any [`Arm`] standing for the robot's
//! physics, so the driver (and the whole loop) is tested over a real socket.
//!
//! It answers the handshake, streams the requested outputs at the requested rate, applies input packages
//! with the semantics of `agent/urscript/swab_servo.script` (mode/counter/target registers), and runs the
//! script's `rtde_set_watchdog`: once armed, no counter update within the window trips the robot into a
//! protective stop (the real script's action stops the program; a latched protective stop is the
//! conservative stand-in the loop must handle in both cases). Test hooks: stall the stream, drop the
//! client, count what happened.

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::proto::{self, FieldType, PackageStream, Reader};
use super::{MODE_SERVO, MODE_STOP, OUT_REG_APPLIED, OUT_REG_STATE, REG_COUNTER, REG_MODE, REG_TARGET};
use super::{SCRIPT_RUNNING, SCRIPT_STOP_REQUESTED, SCRIPT_WAITING};
use crate::drivers::DriverError;
use crate::hal::{Arm, ArmState, Nanos};

/// Simulator settings.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct RtdeSimConfig {
    /// Port on 127.0.0.1 (0: any free port).
    pub port: u16,
    /// The script's watchdog window (`rtde_set_watchdog(..., 10)` in the shipped script: 100 ms).
    pub watchdog_window: Duration,
    /// Controller version reported to `v`.
    pub version: (u32, u32, u32, u32),
}

impl Default for RtdeSimConfig {
    fn default() -> Self {
        Self { port: 0, watchdog_window: Duration::from_millis(100), version: (5, 15, 0, 0) }
    }
}

/// Simulator counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RtdeSimStats {
    pub clients: u64,
    pub outputs_sent: u64,
    pub inputs_applied: u64,
    pub watchdog_trips: u64,
    pub stops_requested: u64,
}

#[derive(Default)]
struct Control {
    shutdown: AtomicBool,
    stalled: AtomicBool,
    drop_client: AtomicBool,
    restart_program: AtomicBool,
    clients: AtomicU64,
    outputs_sent: AtomicU64,
    inputs_applied: AtomicU64,
    watchdog_trips: AtomicU64,
    stops_requested: AtomicU64,
    /// [`epoch_stamp`](crate::drivers::epoch_stamp) of the last output package sent (0: none yet).
    last_output: AtomicU64,
}

/// A cloneable, thread-safe view of the controller simulator's output stream, for a test that keeps the
/// loop in lock-step with what the simulator has sent.
#[derive(Clone)]
pub struct RtdeSimProbe {
    control: Arc<Control>,
}

impl RtdeSimProbe {
    /// Output data packages sent so far (over every client connection).
    pub fn outputs_sent(&self) -> u64 {
        self.control.outputs_sent.load(Ordering::Acquire)
    }
    /// True while the stream is stalled by [`RtdeSimServer::set_stalled`].
    pub fn stalled(&self) -> bool {
        self.control.stalled.load(Ordering::Acquire)
    }
    /// Time since the last output package (`None`: none yet).
    pub fn since_last_output(&self) -> Option<Duration> {
        crate::drivers::since_epoch_stamp(self.control.last_output.load(Ordering::Acquire))
    }
}

/// A hook run every output period with the elapsed simulated-controller time (e.g. to advance a
/// simulated cell's physics with its clock).
pub type TickHook<A> = Box<dyn FnMut(&mut A, Nanos) + Send>;

/// The loopback RTDE controller.
pub struct RtdeSimServer<A: Arm + Send + 'static> {
    addr: SocketAddr,
    arm: Arc<Mutex<A>>,
    control: Arc<Control>,
    thread: Option<JoinHandle<()>>,
}

impl<A: Arm + Send + 'static> RtdeSimServer<A> {
    /// Binds 127.0.0.1 and serves clients one at a time.
    pub fn spawn(arm: A, cfg: RtdeSimConfig) -> Result<Self, DriverError> {
        Self::spawn_with_tick(arm, cfg, None)
    }

    /// As [`spawn`](Self::spawn), with a physics hook run every output period.
    pub fn spawn_with_tick(
        arm: A,
        cfg: RtdeSimConfig,
        tick: Option<TickHook<A>>,
    ) -> Result<Self, DriverError> {
        if cfg.watchdog_window.is_zero() {
            return Err(DriverError::InvalidConfig {
                field: "watchdog_window",
                reason: "must be > 0".into(),
            });
        }
        // Loopback only, by construction.
        let listener = TcpListener::bind(("127.0.0.1", cfg.port))
            .map_err(|e| DriverError::io("binding the RTDE simulator on 127.0.0.1", &e))?;
        listener.set_nonblocking(true).map_err(|e| DriverError::io("configuring the RTDE simulator", &e))?;
        let addr = listener.local_addr().map_err(|e| DriverError::io("RTDE simulator address", &e))?;
        let arm = Arc::new(Mutex::new(arm));
        let control = Arc::new(Control::default());
        let (a2, c2) = (arm.clone(), control.clone());
        let thread = std::thread::Builder::new()
            .name("rtde-sim".into())
            .spawn(move || serve(listener, a2, c2, cfg, tick))
            .map_err(|e| DriverError::io("spawning the RTDE simulator", &e))?;
        Ok(Self { addr, arm, control, thread: Some(thread) })
    }

    /// Where clients connect (127.0.0.1:port).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Runs `f` on the simulated arm (e.g. to inspect it or clear a stop as the operator would).
    pub fn with_arm<R>(&self, f: impl FnOnce(&mut A) -> R) -> R {
        f(&mut self.arm.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// A view of the output stream's progress that other threads can hold.
    pub fn probe(&self) -> RtdeSimProbe {
        RtdeSimProbe { control: self.control.clone() }
    }

    /// Stops (true) or resumes (false) the output stream while keeping the connection open.
    pub fn set_stalled(&self, stalled: bool) {
        self.control.stalled.store(stalled, Ordering::Release);
    }

    /// Closes the current client connection (the next client is accepted as usual).
    pub fn drop_client(&self) {
        self.control.drop_client.store(true, Ordering::Release);
    }

    /// Restarts the script as the operator would after a stop: the watchdog disarms until the next update.
    pub fn restart_program(&self) {
        self.control.restart_program.store(true, Ordering::Release);
    }

    /// Counters.
    pub fn stats(&self) -> RtdeSimStats {
        let c = &self.control;
        RtdeSimStats {
            clients: c.clients.load(Ordering::Relaxed),
            outputs_sent: c.outputs_sent.load(Ordering::Relaxed),
            inputs_applied: c.inputs_applied.load(Ordering::Relaxed),
            watchdog_trips: c.watchdog_trips.load(Ordering::Relaxed),
            stops_requested: c.stops_requested.load(Ordering::Relaxed),
        }
    }
}

impl<A: Arm + Send + 'static> Drop for RtdeSimServer<A> {
    fn drop(&mut self) {
        self.control.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[derive(Clone, Copy)]
enum OutVar {
    Timestamp,
    TcpPose,
    Joints,
    RobotMode,
    SafetyStatus,
    RuntimeState,
    IntReg(usize),
    DoubleReg,
}

impl OutVar {
    fn parse(name: &str) -> Option<(Self, FieldType)> {
        let reg = |prefix: &str| {
            name.strip_prefix(prefix).and_then(|n| n.parse::<usize>().ok()).filter(|n| *n < 48)
        };
        Some(match name {
            "timestamp" => (OutVar::Timestamp, FieldType::Double),
            "actual_TCP_pose" => (OutVar::TcpPose, FieldType::Vector6d),
            "actual_q" => (OutVar::Joints, FieldType::Vector6d),
            "robot_mode" => (OutVar::RobotMode, FieldType::Int32),
            "safety_status" | "safety_mode" => (OutVar::SafetyStatus, FieldType::Int32),
            "runtime_state" => (OutVar::RuntimeState, FieldType::Uint32),
            _ => {
                if let Some(n) = reg("output_int_register_") {
                    (OutVar::IntReg(n), FieldType::Int32)
                } else if reg("output_double_register_").is_some() {
                    (OutVar::DoubleReg, FieldType::Double)
                } else {
                    return None;
                }
            }
        })
    }
}

#[derive(Clone, Copy)]
enum InVar {
    Int(usize),
    Double(usize),
}

/// The emulated URScript program's state.
struct Script {
    ints: [i32; 48],
    doubles: [f64; 48],
    last_counter: i32,
    armed: bool,
    last_update: Instant,
    tripped: bool,
    state: i32,
}

impl Script {
    fn new() -> Self {
        Self {
            ints: [0; 48],
            doubles: [0.0; 48],
            last_counter: 0,
            armed: false,
            last_update: Instant::now(),
            tripped: false,
            state: SCRIPT_WAITING,
        }
    }

    /// The simulator's own thread was not running for `gap` (the host stalled it): a real controller
    /// would have kept running and seen the agent's updates sent meanwhile, so the watchdog does not
    /// count that time against the agent (the agent's packages queued in the socket are read first).
    fn exclude_own_stall(&mut self, gap: Duration) {
        self.last_update += gap;
    }

    /// One update from the agent, as the script's loop would act on it.
    fn apply<A: Arm>(&mut self, arm: &mut A, control: &Control) {
        let counter = self.ints[REG_COUNTER];
        if counter == self.last_counter || counter == 0 {
            return;
        }
        self.last_counter = counter;
        self.last_update = Instant::now();
        if self.tripped {
            return;
        }
        // The script arms its watchdog on the first agent update.
        self.armed = true;
        match self.ints[REG_MODE] {
            MODE_SERVO => {
                self.state = SCRIPT_RUNNING;
                let mut v = [0.0; 6];
                v.copy_from_slice(&self.doubles[REG_TARGET..REG_TARGET + 6]);
                let target = proto::pose_from_ur(&v);
                if target.is_finite() {
                    let _ = arm.servo(&target);
                }
            }
            MODE_STOP => {
                if self.state != SCRIPT_STOP_REQUESTED {
                    control.stops_requested.fetch_add(1, Ordering::Relaxed);
                    let _ = arm.protective_stop();
                }
                self.state = SCRIPT_STOP_REQUESTED;
            }
            _ => self.state = SCRIPT_RUNNING,
        }
        control.inputs_applied.fetch_add(1, Ordering::Relaxed);
    }

    fn check_watchdog<A: Arm>(&mut self, arm: &mut A, control: &Control, window: Duration) {
        if self.armed && !self.tripped && self.last_update.elapsed() > window {
            self.tripped = true;
            control.watchdog_trips.fetch_add(1, Ordering::Relaxed);
            let _ = arm.protective_stop();
        }
    }
}

fn serve<A: Arm + Send>(
    listener: TcpListener,
    arm: Arc<Mutex<A>>,
    control: Arc<Control>,
    cfg: RtdeSimConfig,
    mut tick: Option<TickHook<A>>,
) {
    crate::drivers::realtime::elevate_current_thread(crate::drivers::realtime::SIM_DEVICE_FIFO);
    let start = Instant::now();
    // The program's state outlives client connections, as on a real controller.
    let mut script = Script::new();
    let mut ps = PackageStream::default();
    while !control.shutdown.load(Ordering::Acquire) {
        match listener.accept() {
            Ok((stream, _)) => {
                control.clients.fetch_add(1, Ordering::Relaxed);
                control.drop_client.store(false, Ordering::Release);
                ps.reset();
                serve_client(stream, &arm, &control, &cfg, &mut tick, &mut script, &mut ps, start);
            }
            Err(_) => {
                let mut a = arm.lock().unwrap_or_else(|p| p.into_inner());
                script_housekeeping(&mut script, &mut *a, &control, &cfg);
                drop(a);
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
}

fn script_housekeeping<A: Arm>(script: &mut Script, arm: &mut A, control: &Control, cfg: &RtdeSimConfig) {
    if control.restart_program.swap(false, Ordering::AcqRel) {
        let ints = script.ints;
        *script = Script::new();
        script.ints = ints;
        script.last_counter = ints[REG_COUNTER];
    }
    script.check_watchdog(arm, control, cfg.watchdog_window);
}

#[allow(clippy::too_many_arguments)]
fn serve_client<A: Arm + Send>(
    mut stream: TcpStream,
    arm: &Mutex<A>,
    control: &Control,
    cfg: &RtdeSimConfig,
    tick: &mut Option<TickHook<A>>,
    script: &mut Script,
    ps: &mut PackageStream,
    start: Instant,
) {
    if stream.set_nonblocking(true).is_err() || stream.set_nodelay(true).is_err() {
        return;
    }
    let mut out = Vec::with_capacity(1024);
    let mut outputs: Vec<(OutVar, FieldType)> = Vec::new();
    let mut inputs: Vec<InVar> = Vec::new();
    let mut period = Duration::from_millis(2);
    let mut streaming = false;
    let mut next_output = Instant::now();
    let mut last_state: Option<ArmState> = None;
    const OUT_RECIPE: u8 = 1;
    const IN_RECIPE: u8 = 1;
    // This thread wakes at least every 1 ms; a longer gap is the host stalling the simulator itself.
    const OWN_STALL: Duration = Duration::from_millis(5);
    let mut last_iteration = Instant::now();
    loop {
        let gap = last_iteration.elapsed();
        last_iteration = Instant::now();
        if gap > OWN_STALL {
            script.exclude_own_stall(gap);
        }
        if control.shutdown.load(Ordering::Acquire) || control.drop_client.swap(false, Ordering::AcqRel) {
            break;
        }
        match ps.fill(&mut stream) {
            Ok(0) => break,
            Ok(_) => {}
            Err(e)
                if e.kind() == std::io::ErrorKind::WouldBlock
                    || e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => break,
        }
        let before_lock = Instant::now();
        let mut a = arm.lock().unwrap_or_else(|p| p.into_inner());
        let lock_wait = before_lock.elapsed();
        if lock_wait > OWN_STALL {
            // Blocked behind the physics (its thread stalled holding the arm): the agent's updates sent
            // meanwhile are still unread in the socket, so that time is not the agent's silence either.
            script.exclude_own_stall(lock_wait);
        }
        loop {
            let (kind, r) = match ps.next_package() {
                Ok(Some(p)) => p,
                Ok(None) => break,
                Err(_) => return,
            };
            let payload = &ps.bytes()[r];
            out.clear();
            match kind {
                proto::REQUEST_PROTOCOL_VERSION => {
                    let v = Reader::new(payload, kind).u16().unwrap_or(0);
                    let ok = (v == proto::PROTOCOL_VERSION) as u8;
                    proto::encode_package(&mut out, kind, |b| b.push(ok));
                }
                proto::GET_URCONTROL_VERSION => {
                    let (ma, mi, bf, bu) = cfg.version;
                    proto::encode_package(&mut out, kind, |b| {
                        for x in [ma, mi, bf, bu] {
                            b.extend_from_slice(&x.to_be_bytes());
                        }
                    });
                }
                proto::SETUP_OUTPUTS => {
                    let mut rd = Reader::new(payload, kind);
                    let freq = rd.f64().unwrap_or(0.0);
                    let names = String::from_utf8_lossy(rd.rest()).into_owned();
                    let parsed: Vec<_> = names.split(',').map(|n| OutVar::parse(n.trim())).collect();
                    let types: Vec<&str> =
                        parsed.iter().map(|p| p.map_or("NOT_FOUND", |(_, t)| t.name())).collect();
                    let valid = freq.is_finite() && freq > 0.0 && freq <= 500.0;
                    // Recipe id 0 is the controller's "setup failed".
                    let id = if valid && parsed.iter().all(Option::is_some) { OUT_RECIPE } else { 0 };
                    if id != 0 {
                        outputs = parsed.into_iter().flatten().collect();
                        period = Duration::from_secs_f64(1.0 / freq);
                    }
                    let list = types.join(",");
                    proto::encode_package(&mut out, kind, |b| {
                        b.push(id);
                        b.extend_from_slice(list.as_bytes());
                    });
                }
                proto::SETUP_INPUTS => {
                    let names = String::from_utf8_lossy(payload).into_owned();
                    let parsed: Vec<Option<(InVar, FieldType)>> = names
                        .split(',')
                        .map(|n| {
                            let n = n.trim();
                            let reg = |p: &str| {
                                n.strip_prefix(p).and_then(|s| s.parse::<usize>().ok()).filter(|i| *i < 48)
                            };
                            if let Some(i) = reg("input_int_register_") {
                                Some((InVar::Int(i), FieldType::Int32))
                            } else {
                                reg("input_double_register_").map(|i| (InVar::Double(i), FieldType::Double))
                            }
                        })
                        .collect();
                    let types: Vec<&str> =
                        parsed.iter().map(|p| p.map_or("NOT_FOUND", |(_, t)| t.name())).collect();
                    let id = if parsed.iter().all(Option::is_some) { IN_RECIPE } else { 0 };
                    if id != 0 {
                        inputs = parsed.into_iter().flatten().map(|(v, _)| v).collect();
                    }
                    let list = types.join(",");
                    proto::encode_package(&mut out, kind, |b| {
                        b.push(id);
                        b.extend_from_slice(list.as_bytes());
                    });
                }
                proto::START => {
                    let ok = !outputs.is_empty();
                    streaming = ok;
                    next_output = Instant::now();
                    proto::encode_package(&mut out, kind, |b| b.push(ok as u8));
                }
                proto::PAUSE => {
                    streaming = false;
                    proto::encode_package(&mut out, kind, |b| b.push(1));
                }
                proto::DATA_PACKAGE => {
                    let mut rd = Reader::new(payload, kind);
                    if rd.u8().ok() == Some(IN_RECIPE) && !inputs.is_empty() {
                        let mut ok = true;
                        for v in &inputs {
                            match *v {
                                InVar::Int(i) => match rd.i32() {
                                    Ok(x) => script.ints[i] = x,
                                    Err(_) => ok = false,
                                },
                                InVar::Double(i) => match rd.f64() {
                                    Ok(x) => script.doubles[i] = x,
                                    Err(_) => ok = false,
                                },
                            }
                        }
                        if ok {
                            script.apply(&mut *a, control);
                        }
                    }
                }
                // Text messages from the client and unknown types: nothing to answer.
                _ => {}
            }
            if !out.is_empty() && stream_write(&mut stream, &out).is_err() {
                return;
            }
        }
        script_housekeeping(script, &mut *a, control, cfg);
        let now = Instant::now();
        if now >= next_output {
            next_output += period;
            if now > next_output + period * 10 {
                // Far behind (loaded machine): skip the backlog instead of bursting.
                next_output = now + period;
            }
            let t = now.duration_since(start);
            if let Some(h) = tick.as_mut() {
                h(&mut *a, t.as_nanos() as Nanos);
            }
            if let Ok(s) = a.read_state() {
                last_state = Some(s);
            }
            if streaming && !control.stalled.load(Ordering::Acquire) {
                if let Some(s) = last_state {
                    encode_outputs(&mut out, OUT_RECIPE, &outputs, &s, t.as_secs_f64(), script);
                    if stream_write(&mut stream, &out).is_err() {
                        return;
                    }
                    control.last_output.store(crate::drivers::epoch_stamp(), Ordering::Release);
                    control.outputs_sent.fetch_add(1, Ordering::Release);
                }
            }
        }
        drop(a);
        let wait = next_output.saturating_duration_since(Instant::now()).min(Duration::from_millis(1));
        std::thread::sleep(wait.max(Duration::from_micros(200)));
    }
    let _ = stream.shutdown(Shutdown::Both);
}

/// Writes a whole package to a non-blocking socket (loopback: the kernel buffer absorbs it; retry briefly).
fn stream_write(stream: &mut TcpStream, mut buf: &[u8]) -> std::io::Result<()> {
    let deadline = Instant::now() + Duration::from_millis(200);
    while !buf.is_empty() {
        match stream.write(buf) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => buf = &buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_micros(200))
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn encode_outputs(
    out: &mut Vec<u8>,
    recipe: u8,
    vars: &[(OutVar, FieldType)],
    s: &ArmState,
    t: f64,
    script: &Script,
) {
    let runtime = if script.tripped {
        proto::RUNTIME_STOPPED
    } else if !s.safety_mode.allows_motion() {
        4 // paused: a protective stop pauses the running program
    } else {
        proto::RUNTIME_PLAYING
    };
    proto::encode_package(out, proto::DATA_PACKAGE, |b| {
        b.push(recipe);
        for (v, _) in vars {
            match *v {
                OutVar::Timestamp => b.extend_from_slice(&t.to_be_bytes()),
                OutVar::TcpPose => {
                    for x in proto::pose_to_ur(&s.tcp) {
                        b.extend_from_slice(&x.to_be_bytes());
                    }
                }
                OutVar::Joints => {
                    for x in s.joints {
                        b.extend_from_slice(&x.to_be_bytes());
                    }
                }
                OutVar::RobotMode => b.extend_from_slice(&proto::robot_mode_code(s.robot_mode).to_be_bytes()),
                OutVar::SafetyStatus => {
                    b.extend_from_slice(&proto::safety_mode_code(s.safety_mode).to_be_bytes())
                }
                OutVar::RuntimeState => b.extend_from_slice(&runtime.to_be_bytes()),
                OutVar::IntReg(OUT_REG_APPLIED) => b.extend_from_slice(&script.last_counter.to_be_bytes()),
                OutVar::IntReg(OUT_REG_STATE) => b.extend_from_slice(&script.state.to_be_bytes()),
                OutVar::IntReg(_) => b.extend_from_slice(&0i32.to_be_bytes()),
                OutVar::DoubleReg => b.extend_from_slice(&0f64.to_be_bytes()),
            }
        }
    });
}
