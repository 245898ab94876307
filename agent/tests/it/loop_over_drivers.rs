//! The cell loop over the real transports: the same `cell::rt::spawn` + `SwabTask` that swabs the
//! simulated cell swabs it through the RTDE driver (a TCP socket on 127.0.0.1) and the FSR and pad drivers
//! (two pseudo-terminals), against [`EmulatedCell`]: one simulated cell's physics on the wall clock behind the
//! protocol-level simulators. Faults on the wire fault the loop, retract or stop, latch, and are reported.
//!
//! Wall-clock tests on a shared 2-core machine: they run one at a time (each holds `wall_clock_guard()`),
//! wait with generous deadlines, and never assert on elapsed time. Staleness is measured in the loop's own
//! control cycles (see [`Watch`]), so a late cycle (counted as an overrun) cannot make a bound fail.
//!
//! Scheduling jitter, explicitly: on the loaded 2-core VM these tests run on, pty bytes reach the reader
//! through a normal-priority kernel worker (the tty flip buffer), and gaps of 10..25 ms between FSR
//! frames were measured even with the data threads at `SCHED_FIFO`. The default limits (3 cycles for the
//! arm and FSR, 15 for the pad) would then fault a healthy swab on the test machine, not on a cell. So
//! each test keeps the default limit for the device whose silence it tests and widens the others to
//! [`TOLERANT_CYCLES`] (with the drivers' backstops above them; the arm, the FSR and the pad each have
//! their own limit), and the staleness tests silence their device soon after the loop starts to keep the
//! exposure to false faults short.
//!
//! No test thread (normal priority) holds a lock that a device or plant thread (`SCHED_FIFO`) needs:
//! ground truth is a lock-free snapshot, a protective stop is a request flag the plant applies, and
//! injected frame faults go through a lock-free ring (docs/protocols.md, "Why the wire tests flaked").

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use swab_host::settings::BinarySettings;

use swab_agent::cell::rt::{self, RtHandle};
use swab_agent::cell::safety::{Fault, SafetyConfig, Source};
use swab_agent::cell::swab::{ForceReference, Motion, Phase, SwabConfig, SwabOutcome, SwabTask};
use swab_agent::drivers::calibration::PadCalibration;
use swab_agent::drivers::doctor::{Doctor, DoctorOverrides, Probe};
use swab_agent::drivers::hardware::UrCell;
use swab_agent::drivers::rig::{EmulatedCell, EmulatedCellConfig, RigTruth};
use swab_agent::drivers::rtde::RtdeSimProbe;
use swab_agent::drivers::serial::{Injection, SimProbe};
use swab_agent::experiments::tracking::law;
use swab_agent::hal::{
    Arm, ArmError, ArmState, Clock, ForceCell, ForceSample, Nanos, PadFrame, Pose, PressurePad, RobotMode,
    SafetyMode, SensorError,
};
use swab_agent::settings::Settings;
use swab_agent::sim::SimConfig;
use swab_common::plan::{Axis, ZigzagPlan, ZigzagSpec};
use swab_test_support::wall_clock_guard;

use crate::common::ident;

fn wait_until(secs: f64, what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Per-cycle bookkeeping around the real hardware, in loop cycles (one `sleep_until` per cycle): for each
/// device, the cycle that last delivered a new sample and the first cycle at which the newest sample was
/// older than the envelope's limit by its stamp. No allocation: plain counters.
struct Watch<H> {
    hw: H,
    period: Nanos,
    cycle: u64,
    lock_step: LockStep,
    fsr: DeviceWatch,
    pad: DeviceWatch,
    arm: DeviceWatch,
}

#[derive(Default, Clone, Copy, Debug)]
struct DeviceWatch {
    limit: u64,
    last_key: Option<u64>,
    last_new_cycle: u64,
    first_stale_cycle: Option<u64>,
    age_at_first_stale: u64,
}

impl DeviceWatch {
    fn new(limit: u32) -> Self {
        Self { limit: limit as u64, ..Self::default() }
    }
    /// `key` identifies a sample (sequence number or stamp); `age` is its age in cycles now.
    fn see(&mut self, cycle: u64, key: u64, age: u64) {
        if self.last_key != Some(key) {
            self.last_key = Some(key);
            self.last_new_cycle = cycle;
        }
        if age > self.limit && self.first_stale_cycle.is_none() {
            self.first_stale_cycle = Some(cycle);
            self.age_at_first_stale = age;
        }
    }
    /// Loop cycles from the last cycle that saw a new sample to the first cycle that saw a stale one.
    fn cycles_to_stale(&self) -> Option<u64> {
        self.first_stale_cycle.map(|c| c - self.last_new_cycle)
    }
}

/// The most loop cycles a staleness limit of `limit` periods can take to fault, counted from the cycle that
/// saw the last fresh sample. The envelope's limit is an age in wall-clock periods (the sample's stamp against
/// the loop's clock): the cycle after `limit` tolerated ones faults when every cycle wakes on its deadline.
/// A cycle woken late (a loaded machine) can read a sample stamped after its own deadline; the cycles after it
/// still wake on the period grid (`cell::rt` skips missed deadlines, it never bursts, and no wake is early), so
/// the sample's age at the k-th cycle after it is at least k - 1 periods: one cycle more, never two.
fn stale_bound(limit: u32) -> u64 {
    limit as u64 + 2
}

impl<H: Clock> Watch<H> {
    fn new(hw: H, period: Nanos, safety: &SafetyConfig, lock_step: LockStep) -> Self {
        Self {
            hw,
            period,
            cycle: 0,
            lock_step,
            fsr: DeviceWatch::new(safety.max_fsr_staleness_cycles),
            pad: DeviceWatch::new(safety.max_pad_staleness_cycles),
            arm: DeviceWatch::new(safety.max_arm_staleness_cycles),
        }
    }
    fn age(&self, stamp: Nanos) -> u64 {
        self.hw.now().saturating_sub(stamp) / self.period
    }
}

impl<H: Arm + Clock> Arm for Watch<H> {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        let r = self.hw.read_state();
        if let Ok(s) = &r {
            let age = self.age(s.stamp);
            self.arm.see(self.cycle, s.stamp, age);
        }
        r
    }
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        self.hw.servo(target)
    }
    fn protective_stop(&mut self) -> Result<(), ArmError> {
        self.hw.protective_stop()
    }
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        self.hw.clear_stop()
    }
}
impl<H: ForceCell + Clock> ForceCell for Watch<H> {
    fn read_force(&mut self) -> Result<ForceSample, SensorError> {
        let r = self.hw.read_force();
        if let Ok(s) = &r {
            let age = self.age(s.stamp);
            self.fsr.see(self.cycle, s.seq as u64, age);
        }
        r
    }
}
impl<H: PressurePad + Clock> PressurePad for Watch<H> {
    fn read_frame(&mut self) -> Result<PadFrame, SensorError> {
        let r = self.hw.read_frame();
        if let Ok(f) = &r {
            let age = self.age(f.stamp);
            self.pad.see(self.cycle, f.seq as u64, age);
        }
        r
    }
}
impl Clock for Watch<UrCell> {
    fn now(&self) -> Nanos {
        self.hw.now()
    }
    fn sleep_until(&mut self, t: Nanos) {
        self.cycle += 1;
        self.hw.sleep_until(t);
        self.lock_step.wait_for_delivery(&self.hw);
    }
}

/// Keeps the loop in lock-step with what the simulated devices have written, so that the simulator's
/// side of this one machine (its threads and the pty's normal-priority kernel worker, both stalled by
/// the load and by the VM's vCPU being descheduled) cannot pass for a silent device.
///
/// At each wake-up, before the cycle reads anything, it waits (bounded by [`LOCK_STEP_MAX_WAIT`]) until
/// every frame and package the simulators had written by then has been accounted for by the drivers
/// (good, corrupt, truncated or rejected), and until the FSR and the RTDE stream, unless silenced by the
/// test, are not behind their own schedule. A device silenced by the test has nothing in flight and is
/// not due, so it is never waited for: its staleness is judged on the loop's clock as before. A cell's
/// devices are outside the host and keep sending through its stalls; this gives the rig that property.
struct LockStep {
    fsr: SimProbe,
    pad: SimProbe,
    rtde: RtdeSimProbe,
    /// Frames (packages) given up on after a timed-out wait, per device (fsr, pad, arm): lost for good
    /// (e.g. in a dropped connection's socket), never waited for again.
    lost: [u64; 3],
    /// The written count at which waiting for a device to catch up its schedule was given up (it is
    /// not waited for again until it writes something).
    gave_up_due: [Option<u64>; 3],
    waits: u64,
    timeouts: u64,
    max_wait: Duration,
}

/// The longest lock-step wait: measured lags of the reader behind the simulator's writes on the loaded
/// 2-core VM reach ~25 ms (reader max rx gap minus the device's max write gap); 40 ms covers them and
/// stays well under the script's 100 ms watchdog.
const LOCK_STEP_MAX_WAIT: Duration = Duration::from_millis(40);

impl LockStep {
    fn new(rig: &EmulatedCell) -> Self {
        Self {
            fsr: rig.fsr().probe(),
            pad: rig.pad().probe(),
            rtde: rig.rtde().probe(),
            lost: [0; 3],
            gave_up_due: [None; 3],
            waits: 0,
            timeouts: 0,
            max_wait: Duration::ZERO,
        }
    }

    /// What the drivers have accounted for, per device.
    fn received(hw: &UrCell) -> [u64; 3] {
        let st = hw.stats();
        let serial =
            |s: &swab_agent::drivers::serial::SerialStats| s.frames_ok + s.corrupt + s.truncated + s.rejected;
        [serial(&st.force), serial(&st.pad), st.arm.packages + st.arm.bad_packages]
    }

    /// Written counts and whether each device is behind its schedule (FSR 1 ms, arm 2 ms, plus 1 ms of
    /// slack; the pad sends only new scans, so only what it wrote is awaited).
    fn written_and_due(&self) -> ([u64; 3], [bool; 3]) {
        let written = [self.fsr.frames_written(), self.pad.frames_written(), self.rtde.outputs_sent()];
        let late = |since: Option<Duration>, period_ms: u64| {
            since.is_some_and(|d| d > Duration::from_millis(period_ms + 1))
        };
        let due = [
            !self.fsr.paused() && late(self.fsr.since_last_write(), 1),
            false,
            !self.rtde.stalled() && late(self.rtde.since_last_output(), 2),
        ];
        (written, due)
    }

    fn wait_for_delivery(&mut self, hw: &UrCell) {
        let start = Instant::now();
        let (target, _) = self.written_and_due();
        let mut waited = false;
        loop {
            let received = Self::received(hw);
            let (written, due) = self.written_and_due();
            let mut pending = [false; 3];
            for i in 0..3 {
                let in_flight = received[i] + self.lost[i] < target[i];
                let behind = due[i] && self.gave_up_due[i] != Some(written[i]);
                pending[i] = in_flight || behind;
            }
            if !pending.iter().any(|p| *p) {
                break;
            }
            if start.elapsed() > LOCK_STEP_MAX_WAIT {
                self.timeouts += 1;
                for i in 0..3 {
                    if pending[i] {
                        self.lost[i] = target[i].saturating_sub(received[i]).max(self.lost[i]);
                        if due[i] {
                            self.gave_up_due[i] = Some(written[i]);
                        }
                    }
                }
                break;
            }
            waited = true;
            std::thread::sleep(Duration::from_micros(50));
        }
        if waited {
            self.waits += 1;
            self.max_wait = self.max_wait.max(start.elapsed());
        }
    }
}

/// A small pulling zigzag on the pad: two 20 mm strokes along y, 20 mm apart (about 6 s of tracking).
fn short_plan() -> ZigzagPlan {
    let mut spec = ZigzagSpec::default();
    spec.site_origin = [0.375, -0.025];
    spec.width = 0.045;
    spec.height = 0.045;
    spec.stroke_axis = Axis::Y;
    spec.second_pass = false;
    ZigzagPlan::new(spec).expect("a valid short plan")
}

fn hold(f: f64, secs: f64) -> Motion {
    Motion::Hold { duration_s: secs, reference: ForceReference::Constant(f) }
}

struct Running {
    rig: EmulatedCell,
    handle: RtHandle<Watch<UrCell>, Result<SwabOutcome, swab_agent::cell::swab::SwabError>>,
}

/// The widened staleness limit for devices a test is not about: 200 ms, about twice the longest stall of
/// a single simulator thread measured on the shared VM (the plant 100 ms, the pad 110 ms without a
/// scan: the thread running when the host deschedules a vCPU stays stuck while the others move to the
/// other one). The drivers' backstops (twice this) stay below the RTDE client's 500 ms silence drop.
const TOLERANT_CYCLES: u32 = 100;

/// Which devices keep the default staleness limit.
#[derive(Clone, Copy, PartialEq)]
enum Strict {
    None,
    Arm,
    Fsr,
    Pad,
}

fn start(motion: Motion, cfg: SwabConfig, strict: Strict) -> Running {
    let id = ident();
    let sim = SimConfig::default();
    let rig = EmulatedCell::spawn(EmulatedCellConfig::new(sim.clone())).expect("the simulated rig starts");
    let mut hc = rig.hardware_config();
    let mut safety = SafetyConfig::default();
    // Backstops above the loop's limits, so the loop's own stamp check decides (see the module doc).
    let backstop = Duration::from_millis(2 * TOLERANT_CYCLES as u64 * 2);
    hc.rtde.stale_after = backstop;
    hc.fsr.stale_after = backstop;
    hc.pad.stale_after = backstop;
    if strict != Strict::Arm {
        safety.max_arm_staleness_cycles = TOLERANT_CYCLES;
    }
    if strict != Strict::Fsr {
        safety.max_fsr_staleness_cycles = TOLERANT_CYCLES;
    }
    if strict != Strict::Pad {
        safety.max_pad_staleness_cycles = TOLERANT_CYCLES;
    }
    let hw = UrCell::open(&hc).expect("the drivers connect to the rig");
    let period = rig.control_period();
    let task = SwabTask::new(
        cfg,
        motion,
        law(id, "sa-klqr").expect("the SA-KLQR law"),
        id.calibration.clone(),
        *rig.geometry(),
        safety.clone(),
        period,
    )
    .expect("a valid swab configuration")
    .with_pad_origin(sim.site.pad_origin_m);
    let watch = Watch::new(hw, period, &safety, LockStep::new(&rig));
    let handle = rt::spawn("wire", watch, task, period).expect("the RT thread");
    Running { rig, handle }
}

impl Running {
    /// Waits for the swab to end (bounded), then gives back the hardware and the outcome.
    fn finish(self, secs: f64) -> (EmulatedCell, Watch<UrCell>, SwabOutcome, (u64, u64)) {
        let deadline = Instant::now() + Duration::from_secs_f64(secs);
        while !self.handle.is_finished() {
            if Instant::now() > deadline {
                self.handle.abort();
                let (_, o) = self.handle.join().expect("the RT thread");
                let o = o.expect("the swab started");
                panic!("the swab did not end in {secs} s (aborted: {:?} in {:?})", o.fault, o.last_phase);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let st = self.handle.stats();
        let counts = (
            st.cycles.load(std::sync::atomic::Ordering::Relaxed),
            st.overruns.load(std::sync::atomic::Ordering::Relaxed),
        );
        let (hw, out) = self.handle.join().expect("the RT thread");
        let out = out.expect("the swab started");
        (self.rig, hw, out, counts)
    }

    /// Waits until the sponge presses (ground truth) and then `settle` seconds more: alignment takes
    /// ~1.5 s (0.8 s ramp + 0.3 s dwell + convergence), so 2.5 s puts a hold well into tracking.
    /// Waits until the loop is commanding the arm over the socket.
    fn wait_for_commands(self) -> Self {
        self.wait_or_explain(10.0, "the first servo targets", |r| r.rig.rtde().stats().inputs_applied > 20)
    }

    /// Waits until the sponge presses (ground truth) and then `settle` seconds more: alignment takes
    /// ~1.5 s (0.8 s ramp + 0.3 s dwell + convergence), so 2.5 s puts a hold well into tracking.
    fn wait_for_tracking(self, settle: f64) -> Self {
        let run = self.wait_or_explain(15.0, "contact", |r| contact_force(&r.rig) > 2.0);
        std::thread::sleep(Duration::from_secs_f64(settle));
        run.wait_or_explain(0.0, "the swab to run on", |_| true)
    }

    /// Waits for `f`; if the swab ends first, fails with the fault that ended it.
    fn wait_or_explain(self, secs: f64, what: &str, f: impl Fn(&Self) -> bool) -> Self {
        let deadline = Instant::now() + Duration::from_secs_f64(secs);
        loop {
            if self.handle.is_finished() {
                let (rig, hw, out, counts) = self.finish(1.0);
                panic!(
                    "the swab ended while waiting for {what}: {:?} in {:?}\n{}",
                    out.fault,
                    out.last_phase,
                    diagnostics(&rig, &hw, counts)
                );
            }
            if f(&self) {
                return self;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// The link and scheduling figures behind a run, for the log (and a failure's message): where a gap
/// between samples arose, on the simulator's side (plant, device writes) or in transport and reader.
fn diagnostics(rig: &EmulatedCell, hw: &Watch<UrCell>, (cycles, overruns): (u64, u64)) -> String {
    let st = hw.hw.stats();
    let ms = |ns: u64| ns as f64 * 1e-6;
    format!(
        "loop: {cycles} cycles, {overruns} overruns, {} late wake-ups ({} catch-up timeouts), priority {:?}\n\
         lock-step: {} waits, max {:.1} ms, {} timeouts, given up on {:?}\n\
         rig: max plant step gap {:.1} ms, max plant lock wait {:.1} ms\n\
         fsr: sim max write gap {:.1} ms, reader max rx gap {:.1} ms, {:?}\n\
         pad: sim max write gap {:.1} ms, reader max rx gap {:.1} ms, {:?}\n\
         arm: {:?}\nrtde sim: {:?}",
        st.late_wakeups,
        st.catch_up_timeouts,
        hw.hw.loop_priority(),
        hw.lock_step.waits,
        hw.lock_step.max_wait.as_secs_f64() * 1e3,
        hw.lock_step.timeouts,
        hw.lock_step.lost,
        ms(rig.stats().max_step_gap),
        ms(rig.stats().max_lock_wait),
        ms(rig.fsr().stats().max_write_gap),
        ms(st.force.max_rx_gap),
        st.force,
        ms(rig.pad().stats().max_write_gap),
        ms(st.pad.max_rx_gap),
        st.pad,
        st.arm,
        rig.rtde().stats(),
    )
}

// Polled through the plant's lock-free snapshot: this thread runs at normal priority, and holding the
// cell's lock while descheduled would stall the physics and every device behind it.
fn truth(rig: &EmulatedCell) -> RigTruth {
    rig.truth().expect("the plant has stepped")
}

fn contact_force(rig: &EmulatedCell) -> f64 {
    truth(rig).truth.contact_force_n
}

fn robot_safety(rig: &EmulatedCell) -> SafetyMode {
    truth(rig).safety_mode
}

#[test]
fn a_short_zigzag_completes_over_the_socket_and_two_ptys() {
    let _g = wall_clock_guard();
    let plan = short_plan();
    let plan_s = plan.duration();
    let run = start(Motion::Zigzag(plan), SwabConfig::default(), Strict::None);
    // Damage frames on both serial lines while the loop runs: counted and skipped, never passed on
    // (a damaged FSR frame passed on would read as a force jump the loop reacts to).
    // One damaged frame at a time, 50 ms apart: a burst would be a silence the loop rightly faults on
    // (six pad frames in a row are 60 ms without a scan).
    let run = run.wait_for_tracking(2.0);
    for _ in 0..3 {
        for inj in [Injection::Corrupt, Injection::Truncate] {
            run.rig.fsr().inject(inj);
            std::thread::sleep(Duration::from_millis(50));
            run.rig.pad().inject(inj);
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let (rig, hw, out, counts) = run.finish(40.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    let (cycles, overruns) = counts;
    // Read at once: 100 ms after the agent's last update the script's watchdog stops the robot (by
    // design: the agent has gone quiet), which is checked last.
    let (end_force, end_safety, end_trips) =
        (contact_force(&rig), robot_safety(&rig), rig.rtde().stats().watchdog_trips);
    let m = out.metrics;
    // The same swab on the simulated cell in virtual time, without the wire: the reference.
    let id = ident();
    let (reference, _) = swab_agent::experiments::run_swab(
        &SimConfig::default(),
        id,
        law(id, "sa-klqr").unwrap(),
        SwabConfig::default(),
        Motion::Zigzag(short_plan()),
    )
    .expect("the virtual swab runs");
    eprintln!("virtual: {:?} {:?}", reference.fault, reference.metrics);
    let st = hw.hw.stats();
    eprintln!(
        "wire swab: {cycles} cycles, {overruns} overruns, loop priority {:?}, plan {plan_s:.2} s, {m:?}\narm {:?}\nfsr {:?}\npad {:?}\nrtde sim {:?}\nrig {:?}",
        hw.hw.loop_priority(),
        st.arm,
        st.force,
        st.pad,
        rig.rtde().stats(),
        rig.stats()
    );
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    assert!(m.tracking_s >= plan_s - 0.01, "tracking {} s of a {plan_s} s plan", m.tracking_s);
    // Over the wire the loop sees the devices' own sampling phases and up to a cycle more latency, yet
    // it must swab like the loop on the simulated cell. Measured: MAE 1.48 vs 1.45 N, D 10.8 vs 10.7 mm,
    // coverage equal (the force error is the centroid regulation's modulation of the force on this small
    // site, the same in both). Tolerances: 0.3 N of MAE (~6 FSR noise SDs after calibration), 2 mm of D
    // (a third of a pad cell), 5 coverage points, and a third of the roll corrections; a loop broken by
    // the transport (stale or mangled samples, lost targets) is off by newtons or faults.
    let r = reference.metrics;
    assert!(reference.complete(), "the virtual reference swab faulted: {:?}", reference.fault);
    assert!((m.force_mae_n - r.force_mae_n).abs() < 0.3, "MAE {} vs {} N", m.force_mae_n, r.force_mae_n);
    assert!(m.force_max_ae_n < r.force_max_ae_n + 1.0, "max {} vs {} N", m.force_max_ae_n, r.force_max_ae_n);
    assert!(
        (m.centroid_error_m - r.centroid_error_m).abs() < 0.002,
        "D {} vs {} m",
        m.centroid_error_m,
        r.centroid_error_m
    );
    assert!(
        (m.coverage_pct - r.coverage_pct).abs() < 5.0,
        "coverage {} vs {} %",
        m.coverage_pct,
        r.coverage_pct
    );
    // The regulator's discrete corrections are few on this short site (single digits) and fire on pad frames,
    // whose arrival relative to the loop differs between wall and virtual time: compare them loosely; the
    // continuous measures above (force error, D, coverage) carry the comparison.
    let (wc, rc) = (m.roll_corrections as f64, r.roll_corrections as f64);
    assert!((wc - rc).abs() <= (rc / 2.0).max(5.0), "roll corrections {wc} vs {rc}");
    // Coverage is over the 10x10 cm grid: the 45 mm site is 20 % of it; the sponge wipes all of it.
    assert!(m.coverage_pct > 0.8 * 20.25, "coverage {} %", m.coverage_pct);
    // Every injected fault was seen and skipped.
    assert!(rig.fsr().injections_done() && rig.pad().injections_done());
    assert_eq!(st.force.corrupt, 3, "FSR corrupt frames");
    assert_eq!(st.force.truncated, 3, "FSR truncated frames");
    assert_eq!(st.pad.corrupt, 3, "pad corrupt frames");
    assert_eq!(st.pad.truncated, 3, "pad truncated frames");
    assert_eq!(st.force.rejected + st.pad.rejected, 0);
    // The arm was driven over the socket: one servo package per commanded cycle, applied by the script.
    let applied = rig.rtde().stats().inputs_applied;
    assert!(
        applied as f64 > 0.9 * st.arm.servo_packages as f64,
        "{applied} of {} applied",
        st.arm.servo_packages
    );
    // Retracted: the sponge is off the surface, and the arm allowed motion throughout.
    assert!(end_force < 0.5, "still pressing {end_force} N");
    assert_eq!((end_safety, end_trips), (SafetyMode::Normal, 0));
    wait_until(5.0, "the watchdog once the agent is quiet", || rig.rtde().stats().watchdog_trips == 1);
    // The snapshot follows at the plant's next step.
    wait_until(1.0, "the stop to show", || robot_safety(&rig) == SafetyMode::ProtectiveStop);
}

#[test]
fn a_dropped_rtde_connection_faults_stops_and_latches() {
    let _g = wall_clock_guard();
    let run = start(hold(8.0, 6.0), SwabConfig::default(), Strict::None);
    let run = run.wait_for_tracking(2.5);
    run.rig.rtde().drop_client();
    let (rig, mut hw, out, counts) = run.finish(15.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    // The reader sees the end of stream at once (Disconnected -> Device); on a starved machine the
    // envelope's stamp check (Stale) may fire first: both name the arm and both are correct.
    assert!(
        matches!(
            out.fault,
            Some(Fault::Device { sensor: Source::Arm }) | Some(Fault::Stale { sensor: Source::Arm, .. })
        ),
        "{:?}",
        out.fault
    );
    assert!(!out.complete());
    assert_eq!(out.last_phase, Phase::Track);
    // With the link gone the retract cannot be sent: the loop stops the robot, and the script's watchdog
    // (no counter update for 100 ms) stops it on the controller's side.
    wait_until(5.0, "the watchdog to stop the robot", || rig.rtde().stats().watchdog_trips >= 1);
    // The snapshot follows at the plant's next step.
    wait_until(1.0, "the stop to show", || robot_safety(&rig) == SafetyMode::ProtectiveStop);
    // The driver reconnects, but its stop latch holds: no target leaves it until the operator clears it.
    wait_until(5.0, "the driver to reconnect", || hw.hw.arm().is_connected());
    let here = truth(&rig).truth.tcp;
    assert_eq!(hw.servo(&here), Err(ArmError::Stopped));
}

#[test]
fn a_stalled_rtde_stream_faults_once_three_periods_stale_and_retracts_or_stops() {
    let _g = wall_clock_guard();
    // Only the arm keeps the default limit; stall early anyway to keep the exposure short.
    let run = start(hold(8.0, 6.0), SwabConfig::default(), Strict::Arm);
    let run = run.wait_for_commands();
    run.rig.rtde().set_stalled(true);
    let (rig, hw, out, counts) = run.finish(15.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    let (_, overruns) = counts;
    let limit = SafetyConfig::default().max_arm_staleness_cycles;
    assert!(
        matches!(out.fault, Some(Fault::Stale { sensor: Source::Arm, limit: l, .. }) if l == limit),
        "{:?}",
        out.fault
    );
    // In the loop's own cycles (see `stale_bound`).
    let n = hw.arm.cycles_to_stale().expect("the watch saw the stale state");
    eprintln!("stall: fault {n} cycles after the last package ({overruns} overruns): {:?}", out.fault);
    assert!(n <= stale_bound(limit), "{n} cycles");
    if let Some(Fault::Stale { age_cycles, .. }) = out.fault {
        assert_eq!(age_cycles as u64, hw.arm.age_at_first_stale, "the fault is the first stale cycle");
    }
    // The stream is stalled but inputs still arrive: the loop retracts over the socket until the driver
    // gives up on the silent connection (500 ms), then stops; either way the sponge is no longer driven
    // into the surface and nothing moves it afterwards.
    let applied = rig.rtde().stats().inputs_applied;
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(rig.rtde().stats().inputs_applied, applied, "targets applied after the swab ended");
    let stopped = robot_safety(&rig) == SafetyMode::ProtectiveStop;
    assert!(stopped || contact_force(&rig) < 0.5, "neither stopped nor lifted: {} N", contact_force(&rig));
}

#[test]
fn a_protective_stop_faults_the_loop_which_stops_and_latches() {
    let _g = wall_clock_guard();
    let run = start(hold(8.0, 6.0), SwabConfig::default(), Strict::None);
    let run = run.wait_for_tracking(2.5);
    // The robot's safety system stops the arm (a bumped cell, a force limit on the controller). Through
    // the rig's request flag, applied by the plant's own thread: this test thread, at normal priority,
    // must not hold the cell's lock (see `EmulatedCell::protective_stop`).
    run.rig.protective_stop();
    let (rig, mut hw, out, counts) = run.finish(15.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    assert_eq!(out.fault, Some(Fault::RobotSafety { mode: SafetyMode::ProtectiveStop }));
    assert!(!out.complete());
    assert_eq!(out.last_phase, Phase::Track);
    // The arm refuses targets; the loop asks the script for a stop of its own, which latches in the driver.
    wait_until(5.0, "the stop request to reach the script", || rig.rtde().stats().stops_requested == 1);
    let here = truth(&rig).truth.tcp;
    assert_eq!(hw.servo(&here), Err(ArmError::Stopped));
    let snap = hw.hw.arm().snapshot().expect("the stream still runs");
    assert_eq!(snap.state.safety_mode, SafetyMode::ProtectiveStop);
    assert_eq!(snap.state.robot_mode, RobotMode::Running);
}

#[test]
fn a_silent_fsr_raises_a_staleness_fault_once_three_periods_stale() {
    let _g = wall_clock_guard();
    let run = start(hold(8.0, 6.0), SwabConfig::default(), Strict::Fsr);
    let run = run.wait_for_commands();
    run.rig.fsr().set_paused(true);
    let (rig, hw, out, counts) = run.finish(15.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    let (_, overruns) = counts;
    let limit = SafetyConfig::default().max_fsr_staleness_cycles;
    assert!(
        matches!(out.fault, Some(Fault::Stale { sensor: Source::ForceCell, limit: l, .. }) if l == limit),
        "{:?}",
        out.fault
    );
    let n = hw.fsr.cycles_to_stale().expect("the watch saw the stale sample");
    eprintln!("fsr silent: fault {n} cycles after the last sample ({overruns} overruns): {:?}", out.fault);
    assert!(n <= stale_bound(limit), "{n} cycles");
    if let Some(Fault::Stale { age_cycles, .. }) = out.fault {
        assert_eq!(age_cycles as u64, hw.fsr.age_at_first_stale, "the fault is the first stale cycle");
    }
    // The arm link is healthy: the loop retracted from the last trusted pose, over the socket (it faulted
    // early in the swab, so the sponge may not have touched yet; it must not press now).
    wait_until(5.0, "the sponge to lift", || contact_force(&rig) < 0.5);
    assert_eq!(robot_safety(&rig), SafetyMode::Normal);
    // The driver's backstop: a read now fails as stale rather than handing out the old sample.
    let mut hw = hw;
    wait_until(2.0, "the driver's backstop", || hw.read_force() == Err(SensorError::Stale));
}

#[test]
fn a_silent_pad_raises_a_staleness_fault() {
    let _g = wall_clock_guard();
    let run = start(hold(8.0, 6.0), SwabConfig::default(), Strict::Pad);
    let run = run.wait_for_commands();
    run.rig.pad().set_paused(true);
    let (rig, hw, out, counts) = run.finish(15.0);
    eprintln!("{}", diagnostics(&rig, &hw, counts));
    let (_, overruns) = counts;
    // The pad scans once per 5 cycles; the envelope allows three frame periods (15 cycles).
    let limit = SafetyConfig::default().max_pad_staleness_cycles;
    assert!(
        matches!(out.fault, Some(Fault::Stale { sensor: Source::Pad, limit: l, .. }) if l == limit),
        "{:?}",
        out.fault
    );
    let n = hw.pad.cycles_to_stale().expect("the watch saw the stale frame");
    eprintln!("pad silent: fault {n} cycles after the last frame ({overruns} overruns): {:?}", out.fault);
    assert!(n <= stale_bound(limit), "{n} cycles");
    wait_until(5.0, "the sponge to lift", || contact_force(&rig) < 0.5);
}

/// An agent settings file for the rig, as a commissioning engineer writes `/etc/swabfleet/swab-agent.toml`
/// (identity and key as `swab-agent run` needs them; `[hardware]` naming the rig's endpoints and the
/// calibration files).
fn agent_settings_for(dir: &Path, rig: &EmulatedCell, fsr_csv: &Path, pad_json: &Path) -> PathBuf {
    let key = dir.join("bundle.pub");
    let signer = ed25519_dalek::SigningKey::from_bytes(&[7; 32]);
    std::fs::write(&key, swab_common::bundle::verifying_key_file_text(&signer.verifying_key())).unwrap();
    let identity = dir.join("cell.key");
    let cell_key = ed25519_dalek::SigningKey::from_bytes(&[8; 32]);
    std::fs::write(&identity, swab_common::bundle::signing_key_file_text(&cell_key)).unwrap();
    let hw = rig.hardware_config();
    let text = format!(
        "[agent]\nplant = \"p1\"\ncell = \"c1\"\ntool_type = \"sponge-std\"\npinned_key = {key:?}\nidentity_key = {identity:?}\n\n\
         [hardware]\nmode = \"rtde\"\nrtde_address = \"{}\"\nfsr_device = {:?}\npad_device = {:?}\n\
         fsr_calibration = {fsr_csv:?}\npad_calibration = {pad_json:?}\n",
        hw.rtde.addr, hw.fsr.path, hw.pad.path
    );
    let file = dir.join("swab-agent.toml");
    std::fs::write(&file, text).unwrap();
    file
}

#[test]
fn doctor_reads_the_physics_driven_rig_with_the_agents_settings() {
    let _g = wall_clock_guard();
    let id = ident();
    let rig =
        EmulatedCell::spawn(EmulatedCellConfig::new(SimConfig::default())).expect("the simulated rig starts");
    let dir = tempfile::tempdir().unwrap();
    // The sponge's characterisation table (the identified cell's) and a per-cell pad calibration.
    let fsr_csv = dir.path().join("fsr-sponge-7.csv");
    let mut table = String::from("adc,newtons\n");
    for (adc, n) in id.calibration.points() {
        table.push_str(&format!("{adc},{n}\n"));
    }
    std::fs::write(&fsr_csv, table).unwrap();
    let pad_json = dir.path().join("pad-7.json");
    let pad_cal = PadCalibration::uniform(0.012, 18.0).unwrap();
    std::fs::write(&pad_json, serde_json::to_string(&pad_cal).unwrap()).unwrap();
    let file = agent_settings_for(dir.path(), &rig, &fsr_csv, &pad_json);

    let settings = Settings::load_from(Some(&file), Vec::new()).expect("the agent's settings");
    let cfg = swab_agent::settings::doctor_config(
        Some(&settings),
        &DoctorOverrides::default(),
        Duration::from_millis(800),
    )
    .expect("the doctor's config from the settings");
    let hw = rig.hardware_config();
    assert_eq!(cfg.arm.as_ref().map(|a| a.addr), Some(hw.rtde.addr));
    assert_eq!(cfg.force.as_ref().map(|f| f.path.clone()), Some(hw.fsr.path.clone()));
    assert_eq!(cfg.pad.as_ref().map(|p| p.path.clone()), Some(hw.pad.path.clone()));
    // The table read back is the identified calibration itself (the CSV keeps every digit).
    assert_eq!(cfg.force_calibration.as_ref(), Some(&id.calibration));
    assert_eq!(cfg.pad_calibration.as_ref(), Some(&pad_cal));

    // Silence the FSR for 150 ms (7.5x its 20 ms backstop) and damage two pad frames, 150 ms into the
    // 800 ms window: the injecting thread runs at normal priority and may start late on a loaded machine;
    // the window leaves it 500 ms.
    let doctor = Doctor::open(&cfg);
    let report = std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(150));
            rig.fsr().set_paused(true);
            rig.pad().inject(Injection::Corrupt);
            rig.pad().inject(Injection::Truncate);
            std::thread::sleep(Duration::from_millis(150));
            rig.fsr().set_paused(false);
        });
        doctor.observe()
    });
    let text = report.to_string();
    eprintln!("{text}");
    let Probe::Seen(arm) = &report.arm else { panic!("arm: {:?}", report.arm) };
    assert_eq!(arm.robot_mode, Some(RobotMode::Running));
    assert_eq!(arm.safety_mode, Some(SafetyMode::Normal));
    assert!(arm.stats.packages > 0 && arm.rate_hz > 0.0);
    assert!(text.contains("robot mode Running, safety Normal"), "{text}");
    let Probe::Seen(fsr) = &report.force else { panic!("fsr: {:?}", report.force) };
    // The doctor reads at the loop's priority every 0.5 ms: a 150 ms silence is seen as stale, and as
    // a gap of at least 100 ms between samples (150 ms less the pty's worst measured delivery lag of
    // ~25 ms for the last frame before it, with margin).
    assert!(fsr.stats.stale_faults >= 1, "the 150 ms silence was not seen as stale: {text}");
    assert!(fsr.max_gap >= Duration::from_millis(100), "{text}");
    assert!(report.problems().iter().any(|p| p.contains("fsr") && p.contains("staleness")), "{text}");
    // The sponge hangs in the air at the home pose: the calibrated force reads near zero.
    assert!(fsr.last_value.contains(" N"), "{}", fsr.last_value);
    let Probe::Seen(pad) = &report.pad else { panic!("pad: {:?}", report.pad) };
    assert_eq!(pad.stats.corrupt, 1, "{text}");
    assert_eq!(pad.stats.truncated, 1, "{text}");
    assert!(pad.stats.frames_ok > 0);
    // The calibration in use: its file, its points and range, for both sensors.
    let fsr_line = format!("calibration: {}: {}", fsr_csv.display(), id.calibration.describe());
    assert!(text.contains(&fsr_line), "{fsr_line}\n{text}");
    assert!(id.calibration.describe().contains(&format!("{}-point table", id.calibration.points().count())));
    let pad_line = format!("calibration: {}: {}", pad_json.display(), pad_cal.describe());
    assert!(text.contains(&pad_line), "{pad_line}\n{text}");
    assert!(!report.problems().iter().any(|p| p.contains("no calibration")), "{text}");
}
