//! `swab-agent doctor`: probes the configured hardware for a short window and reports what a person
//! commissioning a cell needs at hand — robot mode and safety status, the script's state, stream rates,
//! stale and dropped frames, and the calibration in use — with a verdict per device.
//!
//! What to probe is a [`DoctorConfig`]: the binary builds it from the agent's own settings (`[hardware]`:
//! addresses, devices, calibration files; `crate::settings::doctor_config`) and
//! [`DoctorConfig::with_overrides`] applies the command-line flags, so the report shows the hardware and the
//! calibration the agent would actually use. The doctor itself knows nothing of the settings files.
//!
//! The observation runs on its own thread at the control loop's real-time priority (best effort): the
//! doctor then sees the streams as the loop would, and a probe starved by a busy machine is not reported
//! as gaps and staleness of healthy devices.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::drivers::calibration::{ForceCalibration, PadCalibration};
use crate::drivers::realtime::{elevate_current_thread, LOOP_THREAD_FIFO};
use crate::drivers::rtde::{ControllerVersion, RtdeArm, RtdeConfig, RtdeStats};
use crate::drivers::serial::{FsrSerial, PadSerial, SerialConfig, SerialStats};
use crate::drivers::DriverError;
use crate::hal::WallClock;
use crate::hal::{Arm, ForceCell, Nanos, PressurePad, RobotMode, SafetyMode, PAD_CELLS};

/// Nominal rates below which the doctor flags a device (90% of the design rates: RTDE 500 Hz, FSR
/// 1 kHz, pad 100 Hz).
pub const MIN_ARM_HZ: f64 = 450.0;
pub const MIN_FSR_HZ: f64 = 900.0;
pub const MIN_PAD_HZ: f64 = 90.0;

/// What to probe; devices left `None` are reported as not configured.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct DoctorConfig {
    pub arm: Option<RtdeConfig>,
    pub force: Option<SerialConfig>,
    pub pad: Option<SerialConfig>,
    pub force_calibration: Option<ForceCalibration>,
    pub pad_calibration: Option<PadCalibration>,
    /// The files the calibrations were read from, for the report.
    pub force_calibration_file: Option<PathBuf>,
    pub pad_calibration_file: Option<PathBuf>,
    /// How long to watch the streams.
    pub observe: Duration,
}

/// What the command line gives `swab-agent doctor`: each field that is set overrides the settings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DoctorOverrides {
    pub rtde: Option<SocketAddr>,
    pub fsr: Option<String>,
    pub pad: Option<String>,
    pub fsr_calibration: Option<PathBuf>,
    pub pad_calibration: Option<PathBuf>,
}

/// Why the doctor cannot start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DoctorSetupError {
    #[error(transparent)]
    Settings(#[from] swab_host::settings::SettingsError),
    #[error("{flag}: {source}")]
    Calibration { flag: &'static str, source: DriverError },
    #[error("nothing to probe: the settings name no RTDE hardware (hardware.mode = \"rtde\") and no --rtde, --fsr or --pad was given")]
    NothingToProbe,
}

impl DoctorConfig {
    /// `self` (what the settings name, or nothing) with each override that is set applied. Calibration
    /// files given as flags are read and checked here: a bad one is refused naming the flag and what is
    /// wrong with it. Refused when nothing is left to probe.
    pub fn with_overrides(self, o: &DoctorOverrides) -> Result<Self, DoctorSetupError> {
        let mut cfg = self;
        // A flag replaces the address or the device path; a device's other settings (line rate) stay.
        if let Some(addr) = o.rtde {
            match cfg.arm.as_mut() {
                Some(a) => a.addr = addr,
                None => cfg.arm = Some(RtdeConfig::new(addr)),
            }
        }
        for (path, slot, new) in [
            (&o.fsr, &mut cfg.force, SerialConfig::fsr as fn(String) -> SerialConfig),
            (&o.pad, &mut cfg.pad, SerialConfig::pad as fn(String) -> SerialConfig),
        ] {
            if let Some(p) = path {
                match slot.as_mut() {
                    Some(c) => c.path = p.clone(),
                    None => *slot = Some(new(p.clone())),
                }
            }
        }
        if let Some(file) = &o.fsr_calibration {
            let c = ForceCalibration::load(file)
                .map_err(|source| DoctorSetupError::Calibration { flag: "--fsr-calibration", source })?;
            (cfg.force_calibration_file, cfg.force_calibration) = (Some(file.clone()), Some(c));
        }
        if let Some(file) = &o.pad_calibration {
            let c = PadCalibration::load(file)
                .map_err(|source| DoctorSetupError::Calibration { flag: "--pad-calibration", source })?;
            (cfg.pad_calibration_file, cfg.pad_calibration) = (Some(file.clone()), Some(c));
        }
        if cfg.arm.is_none() && cfg.force.is_none() && cfg.pad.is_none() {
            return Err(DoctorSetupError::NothingToProbe);
        }
        Ok(cfg)
    }
}

impl Default for DoctorConfig {
    fn default() -> Self {
        Self {
            arm: None,
            force: None,
            pad: None,
            force_calibration: None,
            pad_calibration: None,
            force_calibration_file: None,
            pad_calibration_file: None,
            observe: Duration::from_secs(2),
        }
    }
}

/// What the arm showed during the window.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmFindings {
    pub controller: Option<ControllerVersion>,
    pub robot_mode: Option<RobotMode>,
    pub safety_mode: Option<SafetyMode>,
    pub runtime_state: Option<u32>,
    pub script_state: Option<i32>,
    /// Data packages per second.
    pub rate_hz: f64,
    /// Longest interval between consecutive state stamps.
    pub max_gap: Duration,
    /// Reads that failed (stale or disconnected) during the window.
    pub failed_reads: u64,
    pub stats: RtdeStats,
}

/// What a serial sensor showed during the window.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorFindings {
    pub rate_hz: f64,
    pub max_gap: Duration,
    /// Reads that failed during the window (staleness faults, no data, link lost).
    pub failed_reads: u64,
    /// Counters accumulated during the window.
    pub stats: SerialStats,
    /// Last value, human-readable (ADC and newtons; pad peak and loaded cells).
    pub last_value: String,
}

/// One device's outcome.
#[derive(Debug, Clone, PartialEq)]
pub enum Probe<T> {
    NotConfigured,
    Failed(DriverError),
    Seen(T),
}

/// The doctor's report; `Display` prints it.
#[derive(Debug, Clone, PartialEq)]
pub struct DoctorReport {
    pub observed: Duration,
    pub arm: Probe<ArmFindings>,
    pub force: Probe<SensorFindings>,
    pub pad: Probe<SensorFindings>,
    pub force_calibration: Option<String>,
    pub pad_calibration: Option<String>,
}

impl DoctorReport {
    /// Problems found, one line each (empty: the cell is ready).
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        match &self.arm {
            Probe::NotConfigured => {}
            Probe::Failed(e) => p.push(format!("arm: {e}")),
            Probe::Seen(a) => {
                if a.robot_mode != Some(RobotMode::Running) {
                    p.push(format!("arm: robot mode {}, needs Running", opt(a.robot_mode)));
                }
                if !a.safety_mode.is_some_and(|s| s.allows_motion()) {
                    p.push(format!("arm: safety status {} does not allow motion", opt(a.safety_mode)));
                }
                if a.runtime_state != Some(super::rtde::proto::RUNTIME_PLAYING) {
                    p.push(format!(
                        "arm: swab_servo.script not playing (runtime_state {})",
                        opt(a.runtime_state)
                    ));
                }
                if a.rate_hz < MIN_ARM_HZ {
                    p.push(format!("arm: {:.0} Hz RTDE rate, below {MIN_ARM_HZ:.0} Hz", a.rate_hz));
                }
            }
        }
        for (name, probe, min, cal) in [
            ("fsr", &self.force, MIN_FSR_HZ, &self.force_calibration),
            ("pad", &self.pad, MIN_PAD_HZ, &self.pad_calibration),
        ] {
            match probe {
                Probe::NotConfigured => {}
                Probe::Failed(e) => p.push(format!("{name}: {e}")),
                Probe::Seen(s) => {
                    if s.rate_hz < min {
                        p.push(format!("{name}: {:.0} Hz, below {min:.0} Hz", s.rate_hz));
                    }
                    let bad = s.stats.corrupt + s.stats.truncated + s.stats.rejected + s.stats.dropped;
                    if bad > 0 {
                        p.push(format!("{name}: {bad} frames lost or damaged during the probe"));
                    }
                    if s.stats.stale_faults > 0 {
                        p.push(format!("{name}: {} staleness faults", s.stats.stale_faults));
                    }
                    if cal.is_none() {
                        p.push(format!("{name}: no calibration configured"));
                    }
                }
            }
        }
        p
    }
}

fn opt<T: fmt::Debug>(v: Option<T>) -> String {
    v.map_or_else(|| "unknown".into(), |x| format!("{x:?}"))
}

fn fmt_gap(d: Duration) -> String {
    format!("{:.1} ms", d.as_secs_f64() * 1e3)
}

impl fmt::Display for DoctorReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "swab-agent doctor (watched {:.1} s)", self.observed.as_secs_f64())?;
        match &self.arm {
            Probe::NotConfigured => writeln!(f, "arm:  not configured")?,
            Probe::Failed(e) => writeln!(f, "arm:  FAILED: {e}")?,
            Probe::Seen(a) => {
                let v = a.controller.map_or("unknown".into(), |v| {
                    format!("{}.{}.{}.{}", v.major, v.minor, v.bugfix, v.build)
                });
                writeln!(f, "arm:  UR controller {v}")?;
                writeln!(
                    f,
                    "      robot mode {}, safety {}, runtime state {}, script state {}",
                    opt(a.robot_mode),
                    opt(a.safety_mode),
                    opt(a.runtime_state),
                    opt(a.script_state)
                )?;
                writeln!(
                    f,
                    "      {:.0} Hz, max gap {}, {} failed reads, {} packages ({} bad), {} connections",
                    a.rate_hz,
                    fmt_gap(a.max_gap),
                    a.failed_reads,
                    a.stats.packages,
                    a.stats.bad_packages,
                    a.stats.connections
                )?;
            }
        }
        for (name, probe, cal) in
            [("fsr", &self.force, &self.force_calibration), ("pad", &self.pad, &self.pad_calibration)]
        {
            match probe {
                Probe::NotConfigured => writeln!(f, "{name}:  not configured")?,
                Probe::Failed(e) => writeln!(f, "{name}:  FAILED: {e}")?,
                Probe::Seen(s) => {
                    let st = &s.stats;
                    writeln!(
                        f,
                        "{name}:  {:.0} Hz, max gap {}, last {}",
                        s.rate_hz,
                        fmt_gap(s.max_gap),
                        s.last_value
                    )?;
                    writeln!(
                        f,
                        "      frames ok {}, corrupt {}, truncated {}, dropped {}, rejected {}, stale faults {}, failed reads {}",
                        st.frames_ok, st.corrupt, st.truncated, st.dropped, st.rejected, st.stale_faults, s.failed_reads
                    )?;
                }
            }
            if !matches!(probe, Probe::NotConfigured) {
                writeln!(f, "      calibration: {}", cal.as_deref().unwrap_or("none"))?;
            }
        }
        let problems = self.problems();
        if problems.is_empty() {
            writeln!(f, "verdict: ready")
        } else {
            writeln!(f, "verdict: {} problem(s)", problems.len())?;
            for p in problems {
                writeln!(f, "  - {p}")?;
            }
            Ok(())
        }
    }
}

/// A calibration as the report shows it: its file (when it came from one) and what it holds.
fn in_use(file: Option<&PathBuf>, what: String) -> String {
    match file {
        Some(f) => format!("{}: {what}", f.display()),
        None => what,
    }
}

fn delta(a: &SerialStats, b: &SerialStats) -> SerialStats {
    SerialStats {
        frames_ok: b.frames_ok - a.frames_ok,
        corrupt: b.corrupt - a.corrupt,
        truncated: b.truncated - a.truncated,
        dropped: b.dropped - a.dropped,
        rejected: b.rejected - a.rejected,
        seq_resets: b.seq_resets - a.seq_resets,
        bytes_skipped: b.bytes_skipped - a.bytes_skipped,
        stale_faults: b.stale_faults - a.stale_faults,
        reopens: b.reopens - a.reopens,
        last_seq: b.last_seq,
        last_rx: b.last_rx,
        link_lost: b.link_lost,
        // A maximum over the link's life, not a difference.
        max_rx_gap: b.max_rx_gap,
    }
}

/// Tracks the longest interval between distinct sample stamps.
#[derive(Default)]
struct GapTracker {
    last: Option<Nanos>,
    max: Nanos,
}

impl GapTracker {
    fn see(&mut self, stamp: Nanos) {
        if let Some(l) = self.last {
            if stamp > l {
                self.max = self.max.max(stamp - l);
            }
        }
        self.last = Some(stamp);
    }
}

/// Probes every configured device for `cfg.observe`, all in the same window: [`Doctor::open`], then
/// [`Doctor::observe`].
pub fn probe(cfg: &DoctorConfig) -> DoctorReport {
    Doctor::open(cfg).observe()
}

/// The configured devices, opened and warmed up, ready to be watched.
pub struct Doctor {
    cfg: DoctorConfig,
    arm: Option<Result<RtdeArm, DriverError>>,
    force: Option<Result<FsrSerial, DriverError>>,
    pad: Option<Result<PadSerial, DriverError>>,
}

/// What the observation thread gathered.
#[derive(Default)]
struct Watched {
    ga: GapTracker,
    gf: GapTracker,
    gp: GapTracker,
    fa: u64,
    ff: u64,
    fp: u64,
    last_adc: Option<u16>,
    last_pad: Option<crate::hal::PadFrame>,
    secs: f64,
}

impl Doctor {
    /// Connects to every configured device and lets the first samples arrive (200 ms at most), so that
    /// start-up is not counted as a gap or a fault.
    pub fn open(cfg: &DoctorConfig) -> Self {
        let clock = WallClock::default();
        let arm = cfg.arm.as_ref().map(|c| RtdeArm::connect(c.clone(), clock));
        let force = cfg.force.as_ref().map(|c| FsrSerial::open(c.clone(), clock));
        let pad = cfg.pad.as_ref().map(|c| PadSerial::open(c.clone(), clock));
        let warm = Instant::now() + Duration::from_millis(200).min(cfg.observe);
        while Instant::now() < warm {
            std::thread::sleep(Duration::from_millis(1));
        }
        Self { cfg: cfg.clone(), arm, force, pad }
    }

    /// Watches every stream for `observe` and reports. The counters in the report are those of this
    /// window only (what happened while opening is left out).
    pub fn observe(self) -> DoctorReport {
        let Doctor { cfg, mut arm, mut force, mut pad } = self;
        let arm0 = arm.as_ref().and_then(|a| a.as_ref().ok()).map(|a| a.stats());
        let f0 = force.as_ref().and_then(|d| d.as_ref().ok()).map(|d| d.stats());
        let p0 = pad.as_ref().and_then(|d| d.as_ref().ok()).map(|d| d.stats());
        let observe = cfg.observe;
        // On a thread of its own at the loop's priority, so the doctor's reads keep the loop's cadence.
        let w = std::thread::scope(|s| {
            let (arm, force, pad) = (&mut arm, &mut force, &mut pad);
            s.spawn(move || {
                elevate_current_thread(LOOP_THREAD_FIFO);
                watch(observe, arm, force, pad)
            })
            .join()
        });
        let w = match w {
            Ok(w) => w,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        report(&cfg, arm, force, pad, (arm0, f0, p0), w)
    }
}

fn watch(
    observe: Duration,
    arm: &mut Option<Result<RtdeArm, DriverError>>,
    force: &mut Option<Result<FsrSerial, DriverError>>,
    pad: &mut Option<Result<PadSerial, DriverError>>,
) -> Watched {
    let mut w = Watched::default();
    let start = Instant::now();
    while start.elapsed() < observe {
        if let Some(Ok(a)) = arm.as_mut() {
            match a.read_state() {
                Ok(s) => w.ga.see(s.stamp),
                Err(_) => w.fa += 1,
            }
        }
        if let Some(Ok(d)) = force.as_mut() {
            match d.read_force() {
                Ok(s) => {
                    w.gf.see(s.stamp);
                    w.last_adc = Some(s.adc);
                }
                Err(_) => w.ff += 1,
            }
        }
        if let Some(Ok(d)) = pad.as_mut() {
            match d.read_frame() {
                Ok(s) => {
                    w.gp.see(s.stamp);
                    w.last_pad = Some(s);
                }
                Err(_) => w.fp += 1,
            }
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    w.secs = start.elapsed().as_secs_f64();
    w
}

type Baselines = (Option<RtdeStats>, Option<SerialStats>, Option<SerialStats>);

fn report(
    cfg: &DoctorConfig,
    arm: Option<Result<RtdeArm, DriverError>>,
    force: Option<Result<FsrSerial, DriverError>>,
    pad: Option<Result<PadSerial, DriverError>>,
    (arm0, f0, p0): Baselines,
    w: Watched,
) -> DoctorReport {
    let Watched { ga, gf, gp, fa, ff, fp, last_adc, last_pad, secs } = w;

    let arm_probe = match arm {
        None => Probe::NotConfigured,
        Some(Err(e)) => Probe::Failed(e),
        Some(Ok(mut a)) => {
            let s = a.stats();
            let snap = a.snapshot();
            let packages = s.packages - arm0.map_or(0, |b| b.packages);
            Probe::Seen(ArmFindings {
                controller: a.controller_version(),
                robot_mode: snap.map(|x| x.state.robot_mode),
                safety_mode: snap.map(|x| x.state.safety_mode),
                runtime_state: snap.map(|x| x.runtime_state),
                script_state: snap.map(|x| x.script_state),
                rate_hz: packages as f64 / secs,
                max_gap: Duration::from_nanos(ga.max),
                failed_reads: fa,
                stats: s,
            })
        }
    };
    let force_probe = match force {
        None => Probe::NotConfigured,
        Some(Err(e)) => Probe::Failed(e),
        Some(Ok(d)) => {
            let st = delta(&f0.unwrap_or_default(), &d.stats());
            let last_value = match (last_adc, &cfg.force_calibration) {
                (Some(a), Some(c)) => format!("ADC {a} = {:.2} N", c.newtons(a)),
                (Some(a), None) => format!("ADC {a}"),
                (None, _) => "no sample".into(),
            };
            Probe::Seen(SensorFindings {
                rate_hz: st.frames_ok as f64 / secs,
                max_gap: Duration::from_nanos(gf.max),
                failed_reads: ff,
                stats: st,
                last_value,
            })
        }
    };
    let pad_probe = match pad {
        None => Probe::NotConfigured,
        Some(Err(e)) => Probe::Failed(e),
        Some(Ok(d)) => {
            let st = delta(&p0.unwrap_or_default(), &d.stats());
            let last_value = match last_pad {
                Some(fr) => {
                    let peak = fr.cells.iter().flatten().copied().max().unwrap_or(0);
                    let loaded = fr.cells.iter().flatten().filter(|v| **v > 0).count();
                    format!("peak {peak} counts, {loaded}/{} cells loaded", PAD_CELLS * PAD_CELLS)
                }
                None => "no frame".into(),
            };
            Probe::Seen(SensorFindings {
                rate_hz: st.frames_ok as f64 / secs,
                max_gap: Duration::from_nanos(gp.max),
                failed_reads: fp,
                stats: st,
                last_value,
            })
        }
    };
    DoctorReport {
        observed: Duration::from_secs_f64(secs),
        arm: arm_probe,
        force: force_probe,
        pad: pad_probe,
        force_calibration: cfg
            .force_calibration
            .as_ref()
            .map(|c| in_use(cfg.force_calibration_file.as_ref(), c.describe())),
        pad_calibration: cfg
            .pad_calibration
            .as_ref()
            .map(|c| in_use(cfg.pad_calibration_file.as_ref(), c.describe())),
    }
}
