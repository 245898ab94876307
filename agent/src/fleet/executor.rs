//! The executor a real agent runs: a fleet task turned into a swab on the cell.
//!
//! [`CellExecutor`] builds the swab from the task (its zigzag plan, its target force) and the verified model
//! bundle ([`CellModelSet`]: the SA-KLQR regions and the FSR calibration), runs it on the real-time thread
//! ([`crate::cell::rt::spawn`]) over the hardware a [`CellRig`] hands out, and turns the outcome into the
//! fleet's result, the swab's learning statistics ([`swab_common::region_stats`]) and decimated telemetry.
//! Without a bundle, or with a plan or bundle it cannot build, the robot does not move: the task is reported
//! incomplete with the reason. The simulated cell's rig lives with the simulator
//! (`sim::rig::SimCellRig`); only the binary's hardware selection and the harnesses build one.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use swab_common::bundle::VerifiedBundle;
use swab_common::models::CellModelSet;
use swab_common::plan::{PlanError, ZigzagPlan};
use swab_common::proto::{self, Outcome, TaskAssignment};
use swab_common::region_stats::{lifting_digest, LearningError, SwabLearning};

use super::telemetry::TelemetryFeed;
use super::{Live, SwabExecutor, TaskOutcome};
use crate::cell::estimate::PadForceCalibration;
use crate::cell::force::saklqr_law;
use crate::cell::force::{ForceState, NX};
use crate::cell::rt;
use crate::cell::safety::{Fault, SafetyConfig, SafetyConfigError};
use crate::cell::swab::{Motion, Phase, SwabConfig, SwabError, SwabOutcome, SwabTask, TraceRow};
use crate::drivers::calibration::ForceCalibration;
use crate::drivers::hardware::{HardwareConfig, UrCell};
use crate::drivers::DriverError;
use crate::hal::ToolGeometry;
use crate::hal::{secs_to_nanos, CellHardware, Nanos};
use crate::record::RecordError;

/// How often the worker looks for a retract request while the real-time thread runs a swab.
const RETRACT_POLL: std::time::Duration = std::time::Duration::from_millis(5);

/// Why a swab could not be built or run; the task is reported incomplete with this as the reason.
#[derive(Debug, thiserror::Error)]
pub enum ExecutorError {
    #[error("safety config: {0}")]
    Safety(#[source] SafetyConfigError),
    #[error("recordings directory {}: {source}", path.display())]
    RecordingsDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("plan: {0}")]
    Plan(#[source] PlanError),
    #[error("model bundle: {0}")]
    Law(#[source] swab_common::models::ModelSetError),
    #[error("FSR calibration: {0}")]
    Calibration(#[source] DriverError),
    #[error("{0}")]
    Rig(#[source] Box<dyn std::error::Error + Send + Sync>),
    #[error("{0}")]
    RecordingPath(#[source] RecordError),
    #[error("recording: {0}")]
    Recording(#[source] RecordError),
    #[error("swab settings: {0}")]
    Swab(#[source] crate::cell::swab::SwabError),
    #[error("real-time thread: {0}")]
    RtSpawn(#[source] std::io::Error),
    #[error("the real-time thread panicked")]
    RtPanicked,
}

/// The real cell's hardware could not be opened.
#[derive(Debug, thiserror::Error)]
#[error("hardware: {0}")]
pub struct HardwareError(#[source] pub DriverError);

/// Where the executor gets its hardware for one swab.
pub trait CellRig: Send + 'static {
    type Hw: CellHardware + Send + 'static;
    /// Why the rig could not hand out hardware; its message is the task's incomplete reason.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Hardware ready to swab `task`'s site.
    fn hardware(&mut self, task: &TaskAssignment) -> Result<Self::Hw, Self::Error>;
    /// Hardware back after the swab.
    fn give_back(&mut self, hw: Self::Hw);
    /// The tool's nominal kinematics.
    fn geometry(&self) -> ToolGeometry;
    /// Name for the real-time thread.
    fn name(&self) -> &str;
    /// The pad under `task`'s site as a force sensor, when the rig knows it (the simulated cell commissions
    /// each task's pad); otherwise the executor's own (`[hardware] pad_force_calibration`).
    fn pad_force_calibration(&self, _task: &TaskAssignment) -> Option<PadForceCalibration> {
        None
    }
}

/// Runs fleet tasks as SA-KLQR swabs on a rig.
pub struct CellExecutor<R: CellRig> {
    rig: R,
    swab: SwabConfig,
    safety: SafetyConfig,
    /// Telemetry decimation: one sample every this many control cycles (500 Hz / 10 = 50 Hz).
    telemetry_every: usize,
    /// Where each swab's MCAP recording goes (`<dir>/<task id>.mcap`), when recording.
    recordings: Option<PathBuf>,
    /// The rig runs on virtual time (the simulated cell): the whole swab is queued for the recorder.
    virtual_time: bool,
    /// The pad's per-cell calibration (`[hardware] pad_calibration`); the loop's uniform gain without it.
    pad_calibration: Option<crate::drivers::calibration::PadCalibration>,
    /// The cell's own FSR curve (`[hardware] fsr_calibration`) and where it came from: when set, the one
    /// in use (docs/configuration.md, "One FSR curve"); the bundle's curve otherwise (the simulated cell).
    fsr_calibration: Option<(ForceCalibration, String)>,
    /// The bundle version whose differing FSR curve was last warned about (once per bundle).
    fsr_warned: Option<u64>,
    /// The pad as a force sensor for the force estimate (`[hardware] pad_force_calibration`).
    pad_force_calibration: Option<PadForceCalibration>,
    /// Canary guard state (see [`Trial`]).
    trial: Trial,
}

/// Two FSR curves closer than this everywhere are the same curve, N: about the FSR's noise at rest.
pub const FSR_CURVE_TOLERANCE_N: f64 = 0.1;

/// The largest difference between two FSR curves over every ADC count either table covers, N.
pub fn max_curve_difference_n(a: &ForceCalibration, b: &ForceCalibration) -> f64 {
    let top = a.points().chain(b.points()).map(|(adc, _)| adc).fold(0.0, f64::max);
    let top = top.min(f64::from(u16::MAX)) as u16;
    (0..=top).map(|adc| (a.newtons(adc) - b.newtons(adc)).abs()).fold(0.0, f64::max)
}

/// The canary guard's state: a new bundle runs its first [`Trial::SWABS`] swabs on this cell under
/// [`SafetyConfig::canary_guard`], with the last bundle that passed its trial here (`trusted`) to fall back
/// to. A guard stop retracts (the envelope's own retract), redoes the swab on `trusted` under the cell's
/// envelope, and keeps the new bundle off this cell (`refused`) until a newer one arrives; nothing
/// latches. Without a trusted bundle (the cell's first, or after a restart: the state is not kept on disk)
/// there is nothing to fall back to and the bundle runs under the cell's envelope alone.
#[derive(Default)]
struct Trial {
    trusted: Option<Held>,
    /// The bundle on trial and its clean swabs so far.
    on_trial: Option<(u64, String, usize)>,
    /// A bundle the guard stopped here, and why.
    refused: Option<(u64, String, String)>,
}

/// A bundle's version, payload digest and model set.
struct Held {
    version: u64,
    sha: String,
    set: CellModelSet,
}

impl Trial {
    /// Clean swabs a bundle needs on a cell before it is trusted there (the coordinator decides a canary
    /// after two by default).
    const SWABS: usize = 3;
}

impl<R: CellRig> CellExecutor<R> {
    /// `swab` and `safety` are the cell's commissioning settings; each task sets the target force.
    pub fn new(rig: R, swab: SwabConfig, safety: SafetyConfig) -> Result<Self, ExecutorError> {
        safety.validate().map_err(ExecutorError::Safety)?;
        Ok(Self {
            rig,
            swab,
            safety,
            telemetry_every: 10,
            recordings: None,
            virtual_time: false,
            pad_calibration: None,
            fsr_calibration: None,
            fsr_warned: None,
            pad_force_calibration: None,
            trial: Trial::default(),
        })
    }

    /// Every swab converts the pad's raw counts with this per-cell calibration.
    pub fn with_pad_calibration(mut self, cal: crate::drivers::calibration::PadCalibration) -> Self {
        self.pad_calibration = Some(cal);
        self
    }

    /// Every swab converts the FSR's counts with this curve (the cell's characterisation, from `source`)
    /// rather than the bundle's; a bundle whose curve differs is warned about, once.
    pub fn with_fsr_calibration(mut self, cal: ForceCalibration, source: impl Into<String>) -> Self {
        self.fsr_calibration = Some((cal, source.into()));
        self
    }

    /// The FSR curve a swab with `set` uses: the cell's when configured (warning, once per bundle, when
    /// the bundle's differs by more than [`FSR_CURVE_TOLERANCE_N`]), else the bundle's.
    /// A bundle whose own table is invalid is refused either way: the robot does not move on bad data.
    fn fsr_curve(
        &mut self,
        task: &TaskAssignment,
        bundle_table: &[(f64, f64)],
        bundle_version: u64,
    ) -> Result<ForceCalibration, ExecutorError> {
        let bundle = ForceCalibration::new(bundle_table).map_err(ExecutorError::Calibration)?;
        let Some((cell, source)) = &self.fsr_calibration else { return Ok(bundle) };
        let worst = max_curve_difference_n(cell, &bundle);
        if worst > FSR_CURVE_TOLERANCE_N && self.fsr_warned != Some(bundle_version) {
            tracing::warn!(
                plant = %task.plant, cell = %task.cell, task = %task.task_id, bundle_version,
                difference_n = worst,
                "the FSR curve of bundle {bundle_version} differs from this cell's ({source}) by up to \
                 {worst:.2} N: swabbing with the cell's; if the sensor was replaced, characterise it again and \
                 re-identify (the bundle's models were fitted through the other curve)"
            );
            self.fsr_warned = Some(bundle_version);
        }
        Ok(cell.clone())
    }

    /// Every swab's force estimate learns the FSR's wetness bias from the pad through this calibration
    /// (unless the rig has its own for the task: [`CellRig::pad_force_calibration`]).
    pub fn with_pad_force_calibration(mut self, cal: PadForceCalibration) -> Self {
        self.pad_force_calibration = Some(cal);
        self
    }

    /// Records every swab as MCAP into `dir` (created). `virtual_time`: the rig outruns the wall clock, so
    /// the recorder's queue must hold the whole swab rather than a few seconds of it.
    pub fn with_recordings(mut self, dir: PathBuf, virtual_time: bool) -> Result<Self, ExecutorError> {
        if let Err(source) = std::fs::create_dir_all(&dir) {
            return Err(ExecutorError::RecordingsDir { path: dir, source });
        }
        self.recordings = Some(dir);
        self.virtual_time = virtual_time;
        Ok(self)
    }

    /// Telemetry rate in Hz for a control period `period_s` (0 turns telemetry off).
    pub fn with_telemetry_hz(mut self, hz: f64, period_s: f64) -> Self {
        self.telemetry_every =
            if hz > 0.0 && period_s > 0.0 { ((1.0 / (hz * period_s)).round() as usize).max(1) } else { 0 };
        self
    }

    /// Waits for the swab on the real-time thread, asking it to retract when the agent is stopping.
    fn wait(
        &self,
        task: &TaskAssignment,
        handle: rt::TaskHandle<R::Hw, SwabTask>,
        live: &Live,
    ) -> Result<(R::Hw, Result<SwabOutcome, SwabError>), ExecutorError> {
        // A stop whose time ran out asks the swab to retract: the real-time task's abort (it retracts from
        // the last trusted pose and ends with `Fault::Aborted`).
        let mut retracting = false;
        while !handle.is_finished() {
            if !retracting && live.retract_requested() {
                tracing::warn!(
                    plant = %task.plant, cell = %task.cell, task = %task.task_id, attempt = task.attempt,
                    "retracting the swab in flight: the agent is stopping"
                );
                handle.abort();
                retracting = true;
            }
            std::thread::sleep(RETRACT_POLL);
        }
        handle.join().map_err(|_| ExecutorError::RtPanicked)
    }

    fn run(
        &mut self,
        task: &TaskAssignment,
        set: &CellModelSet,
        bundle_version: u64,
        safety: &SafetyConfig,
        live: &Live,
    ) -> Result<(crate::cell::swab::SwabOutcome, f64), ExecutorError> {
        let plan = ZigzagPlan::new(task.plan.clone()).map_err(ExecutorError::Plan)?;
        let plan_s = plan.duration();
        let law = saklqr_law(set).map_err(ExecutorError::Law)?;
        let calib = self.fsr_curve(task, &set.fsr_calibration, bundle_version)?;
        let mut cfg = self.swab.clone();
        cfg.target_force_n = task.target_force_n;
        let period: Nanos = secs_to_nanos(set.control_period_s);
        let hw = self.rig.hardware(task).map_err(|e| ExecutorError::Rig(Box::new(e)))?;
        let swab =
            SwabTask::new(cfg, Motion::Zigzag(plan), law, calib, self.rig.geometry(), safety.clone(), period)
                .map_err(ExecutorError::Swab)?
                .with_pad_origin(task.plan.site_origin);
        let mut swab = match &self.pad_calibration {
            Some(cal) => swab.with_pad_calibration(cal.clone()),
            None => swab,
        };
        if let Some(cal) = self.rig.pad_force_calibration(task).or_else(|| self.pad_force_calibration.clone())
        {
            swab = swab.with_pad_force_calibration(cal).map_err(ExecutorError::Swab)?;
        }
        tracing::debug!(
            plant = %task.plant, cell = %task.cell, task = %task.task_id,
            "force estimate {}", if swab.estimates_force() { "on: the FSR corrected from the pad" } else { "off: the FSR as calibrated" }
        );
        // The tap feeds the recording and the live telemetry, drained on a thread of ours (below), never
        // the real-time one's.
        let recording = match &self.recordings {
            Some(dir) => {
                let meta = crate::record::RecordingMeta {
                    task_id: task.task_id.clone(),
                    attempt: task.attempt,
                    plant: task.plant.clone(),
                    cell: task.cell.clone(),
                    site: task.site.id.clone(),
                    bundle_version: Some(bundle_version),
                    start_unix_ns: super::now_ms() * 1_000_000,
                    site_origin_m: {
                        let [x, y] = task.plan.site_origin;
                        [x, y, self.rig.geometry().surface_z()]
                    },
                    pad_cell_m: crate::hal::PAD_PITCH_M,
                };
                let path = crate::record::recording_path(dir, &task.task_id)
                    .map_err(ExecutorError::RecordingPath)?;
                let cfg = crate::record::RecorderConfig::default();
                Some(
                    crate::record::RecordingWriter::create(&path, &meta, &cfg)
                        .map_err(ExecutorError::Recording)?,
                )
            }
            None => None,
        };
        let mut feed = (self.telemetry_every > 0).then(|| TelemetryFeed::new(task, self.telemetry_every));
        let mut rx = if recording.is_some() || feed.is_some() {
            // Virtual time with a recording: the whole swab (cycles plus 100 Hz pad frames, 1.3x margin),
            // the rig outruns the drain; otherwise the default few seconds, drained live (telemetry alone
            // may lose samples to a full queue, which its sequence numbers show).
            let capacity = if self.virtual_time && recording.is_some() {
                let cycles = (plan_s + 60.0) / set.control_period_s;
                (cycles * 1.25 * 1.3) as usize
            } else {
                crate::record::DEFAULT_TAP_CAPACITY
            };
            let (tap, rx) = crate::record::tap(capacity);
            swab = swab.with_tap(tap);
            Some(rx)
        } else {
            None
        };
        let started = Instant::now();
        let handle = rt::spawn(self.rig.name(), hw, swab, period).map_err(ExecutorError::RtSpawn)?;
        let drained = AtomicBool::new(false);
        let (joined, recording) = std::thread::scope(|s| {
            let drain = rx.as_mut().map(|rx| {
                let (drained, mut recording, feed) = (&drained, recording, feed.as_mut());
                s.spawn(move || {
                    let r = drain_tap(rx, drained, recording.as_mut(), feed, live);
                    (r, recording)
                })
            });
            let joined = self.wait(task, handle, live);
            drained.store(true, Ordering::Release);
            let recording = drain.and_then(|d| match d.join() {
                Ok((Ok(()), w)) => w,
                Ok((Err(e), _)) => {
                    tracing::warn!(
                        plant = %task.plant, cell = %task.cell, task = %task.task_id, "recording failed: {e}"
                    );
                    None
                }
                Err(_) => None,
            });
            (joined, recording)
        });
        let (hw, out) = joined?;
        self.rig.give_back(hw);
        let out = out.map_err(ExecutorError::Swab)?;
        if let (Some(f), Some(rx)) = (&feed, &rx) {
            tracing::debug!(
                plant = %task.plant, cell = %task.cell, task = %task.task_id,
                "{} telemetry samples handed to the publisher ({} dropped by the publisher queue, {} tap                  events dropped)",
                f.published(), live.dropped(), rx.dropped()
            );
        }
        if let (Some(rec), Some(rx)) = (recording, &rx) {
            // A recording that fails is reported in the log; the swab's result stands on its own.
            if let Err(e) = rec.finish(rx.dropped(), Some(&out)) {
                tracing::warn!(
                    plant = %task.plant, cell = %task.cell, task = %task.task_id, "recording failed: {e}"
                );
            }
        }
        Ok((out, started.elapsed().as_secs_f64()))
    }
}

/// The fleet's numbers from the cell's, `None` when any is not finite (the coordinator refuses such a result).
pub fn proto_metrics(m: &crate::cell::swab::SwabMetrics) -> Option<proto::ResultMetrics> {
    let p = proto::ResultMetrics {
        coverage_pct: m.coverage_pct.clamp(0.0, 100.0),
        force_rmse_n: m.force_rmse_n,
        centroid_error_mm: m.centroid_error_m * 1000.0,
        fuzzy_en: m.fuzzy_en,
        duration_s: m.total_s,
    };
    p.validate().is_ok().then_some(p)
}

/// The swab's learning statistics: every transition of the tracking phase, filed under the region that was
/// in charge. States are the cell's delay vector ([`ForceState`]): row k of the trace holds the force
/// measured at k and the roll commanded after it, so `x_k = [F_k, F_k-1, F_k-2, th_k, th_k-1, th_k-2]` with
/// `th_k` = row k-1's roll, and `u_k = th_k+1 - th_k` (the roll increment actually sent, regulation included).
pub fn learning_from_trace(set: &CellModelSet, trace: &[TraceRow]) -> Result<SwabLearning, LearningError> {
    let mut out = SwabLearning::new(set);
    let mut run: Vec<&TraceRow> = Vec::new();
    let flush = |run: &mut Vec<&TraceRow>, out: &mut SwabLearning| -> Result<(), LearningError> {
        // States need three rows of history; each transition needs the next row too.
        if run.len() >= 5 {
            let state = |k: usize| {
                let mut s = ForceState::at_rest(run[k - 2].force_n, run[k - 3].roll_rad);
                s.push(run[k - 1].force_n, run[k - 2].roll_rad);
                s.push(run[k].force_n, run[k - 1].roll_rad);
                *s.x()
            };
            for k in 3..run.len() - 1 {
                let (x, x_next): ([f64; NX], [f64; NX]) = (state(k), state(k + 1));
                let u = [run[k].roll_rad - run[k - 1].roll_rad];
                if x.iter().chain(&x_next).chain(&u).all(|v| v.is_finite()) {
                    out.push(set, run[k].region, &x, &u, &x_next)?;
                }
            }
        }
        run.clear();
        Ok(())
    };
    for row in trace {
        if row.phase == Phase::Track {
            run.push(row);
        } else {
            flush(&mut run, &mut out)?;
        }
    }
    flush(&mut run, &mut out)?;
    Ok(out)
}

/// Drains the swab's tap until `drained` is set: every event into the recording, the decimated ones to
/// the live feed as they come (the swab is still running), stamped with the wall clock.
fn drain_tap(
    rx: &mut crate::record::TapReceiver,
    drained: &AtomicBool,
    mut recording: Option<&mut crate::record::RecordingWriter>,
    mut feed: Option<&mut TelemetryFeed>,
    live: &Live,
) -> Result<(), RecordError> {
    let poll = crate::record::RecorderConfig::default().poll;
    rx.drain_until(drained, poll, |ev| {
        if let Some(sample) = feed.as_mut().and_then(|f| f.on_event(ev, super::now_ms())) {
            live.telemetry(sample);
        }
        match recording.as_mut() {
            Some(w) => w.write(ev),
            None => Ok(()),
        }
    })
}

fn incomplete(reason: String) -> TaskOutcome {
    TaskOutcome {
        outcome: Outcome::Incomplete { reason },
        metrics: None,
        learning: None,
        fault: None,
        canary_guard: None,
    }
}

impl<R: CellRig> CellExecutor<R> {
    /// One swab on `set` under `safety`: the fleet's outcome, and the fault (if any) that ended it.
    fn swab(
        &mut self,
        task: &TaskAssignment,
        set: &CellModelSet,
        version: u64,
        safety: &SafetyConfig,
        live: &Live,
    ) -> (TaskOutcome, Option<crate::cell::safety::Fault>) {
        let (out, wall_s) = match self.run(task, set, version, safety, live) {
            Ok(v) => v,
            Err(e) => return (incomplete(e.to_string()), None),
        };
        super::oplog::swab_story(task, &out);
        let learning = match learning_from_trace(set, &out.trace) {
            Ok(l) if l.samples() > 0 => match l.to_compact(&lifting_digest(set)) {
                Ok(bytes) => Some(bytes),
                Err(e) => {
                    tracing::warn!(
                        plant = %task.plant, cell = %task.cell, task = %task.task_id,
                        "task {}: learning statistics not encoded, dropped: {e}", task.task_id
                    );
                    None
                }
            },
            Ok(_) => None,
            Err(e) => {
                tracing::warn!("task {}: learning statistics dropped: {e}", task.task_id);
                None
            }
        };
        tracing::debug!("task {} swabbed in {wall_s:.3} s wall", task.task_id);
        let metrics = proto_metrics(&out.metrics);
        let outcome = match out.fault {
            None => {
                TaskOutcome { outcome: Outcome::Complete, metrics, learning, fault: None, canary_guard: None }
            }
            // Retracted because the agent is stopping: the swab is cut short, the cell is sound.
            Some(Fault::Aborted) => TaskOutcome {
                outcome: Outcome::Incomplete {
                    reason: format!("retracted in {:?}: the agent was stopping", out.last_phase),
                },
                metrics,
                learning: None,
                fault: None,
                canary_guard: None,
            },
            Some(f) => {
                let reason = format!("{f} (in {:?})", out.last_phase);
                TaskOutcome {
                    outcome: Outcome::Incomplete { reason: reason.clone() },
                    metrics,
                    learning,
                    // A safety fault latches the cell: it takes no task until an operator restarts it.
                    fault: Some(reason),
                    canary_guard: None,
                }
            }
        };
        (outcome, out.fault)
    }
}

impl<R: CellRig> SwabExecutor<CellModelSet> for CellExecutor<R> {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<CellModelSet>>,
        live: &Live,
    ) -> TaskOutcome {
        let Some(bundle) = bundle else {
            return incomplete("no verified model bundle: the robot does not move".into());
        };
        let (version, sha) = (bundle.manifest.version, bundle.manifest.payload_sha256.as_str());
        let t = &mut self.trial;
        // A payload this cell trusts needs no trial (a rollback re-issues one under a new version).
        if let Some(h) = t.trusted.as_mut().filter(|h| h.sha == sha) {
            h.version = version;
            t.on_trial = None;
            t.refused = None;
        }
        let refused = t.refused.as_ref().filter(|(v, s, _)| (*v, s.as_str()) == (version, sha));
        if let (Some((_, _, why)), Some(h)) = (refused, &t.trusted) {
            let note = format!(
                "bundle v{version} was stopped by the canary guard on this cell earlier ({why}): swabbed on v{}",
                h.version
            );
            let (set, trusted_version, safety) = (h.set.clone(), h.version, self.safety.clone());
            let (mut out, _) = self.swab(task, &set, trusted_version, &safety, live);
            out.canary_guard = Some(note);
            return out;
        }
        let guarded = t.trusted.as_ref().is_some_and(|h| h.sha != sha);
        if guarded && t.on_trial.as_ref().is_none_or(|(v, s, _)| (*v, s.as_str()) != (version, sha)) {
            t.on_trial = Some((version, sha.to_string(), 0));
        }
        let safety = if guarded { self.safety.canary_guard() } else { self.safety.clone() };
        let (out, fault) = self.swab(task, &bundle.payload, version, &safety, live);
        let t = &mut self.trial;
        match (guarded, fault) {
            (true, Some(f)) if f.may_come_from_the_model() => {
                let Some(h) = t.trusted.as_ref() else { return out };
                let why = out.fault.clone().unwrap_or_else(|| f.to_string());
                tracing::warn!(
                    plant = %task.plant, cell = %task.cell, task = %task.task_id, attempt = task.attempt,
                    "canary guard stopped bundle v{version}: {why}; retracted, swabbing again on v{} and \
                     keeping v{version} off this cell",
                    h.version
                );
                t.refused = Some((version, sha.to_string(), why.clone()));
                t.on_trial = None;
                let (set, trusted_version, safety) = (h.set.clone(), h.version, self.safety.clone());
                let (mut redo, _) = self.swab(task, &set, trusted_version, &safety, live);
                redo.canary_guard = Some(format!(
                    "{why} under the canary guard on v{version}: retracted and swabbed again on v{trusted_version}"
                ));
                redo
            }
            (true, None) => {
                if let Some((_, _, clean)) = t.on_trial.as_mut() {
                    *clean += 1;
                    if *clean >= Trial::SWABS {
                        tracing::info!(
                            plant = %task.plant, cell = %task.cell, task = %task.task_id,
                            "bundle v{version} passed its trial on this cell ({} clean swabs)", Trial::SWABS
                        );
                        t.trusted = Some(Held { version, sha: sha.to_string(), set: bundle.payload.clone() });
                        t.on_trial = None;
                    }
                }
                out
            }
            (false, None) if t.trusted.is_none() => {
                t.trusted = Some(Held { version, sha: sha.to_string(), set: bundle.payload.clone() });
                out
            }
            _ => out,
        }
    }
}

/// The real cell as a rig: the UR arm over RTDE and the FSR and pad over serial ([`UrCell`]), opened at the
/// first swab and kept open between swabs (reopened after a swab that lost it).
///
/// [`UrCell`]: crate::drivers::hardware::UrCell
pub struct DriverRig {
    cfg: HardwareConfig,
    cell: Option<UrCell>,
    geometry: ToolGeometry,
    name: String,
}

impl DriverRig {
    /// `geometry`: the tool's nominal kinematics from commissioning.
    pub fn new(cfg: HardwareConfig, geometry: ToolGeometry, name: &str) -> Self {
        Self { cfg, cell: None, geometry, name: name.into() }
    }
}

impl CellRig for DriverRig {
    type Hw = UrCell;
    type Error = HardwareError;
    fn hardware(&mut self, _task: &TaskAssignment) -> Result<UrCell, HardwareError> {
        match self.cell.take() {
            Some(c) => Ok(c),
            None => UrCell::open(&self.cfg).map_err(HardwareError),
        }
    }
    fn give_back(&mut self, hw: Self::Hw) {
        self.cell = Some(hw);
    }
    fn geometry(&self) -> ToolGeometry {
        self.geometry
    }
    fn name(&self) -> &str {
        &self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{SimCellRig, SimConfig};

    fn curve(points: &[(f64, f64)]) -> ForceCalibration {
        ForceCalibration::new(points).unwrap()
    }

    #[test]
    fn two_curves_differ_by_their_largest_gap_over_every_count_either_covers() {
        let line = curve(&[(0.0, 0.0), (4095.0, 20.0)]);
        // The same line through another point: the monotone cubic through collinear points is the line.
        let same = curve(&[(0.0, 0.0), (1000.0, 1000.0 * 20.0 / 4095.0), (4095.0, 20.0)]);
        assert!(max_curve_difference_n(&line, &same) < 1e-9);
        // One and a half times as steep: the gap is largest at the top count, 10 N.
        let steeper = curve(&[(0.0, 0.0), (4095.0, 30.0)]);
        assert!((max_curve_difference_n(&line, &steeper) - 10.0).abs() < 1e-9);
        // A table that stops at 2000 counts saturates there: compared up to the other's 4095.
        let short = curve(&[(0.0, 0.0), (2000.0, 2000.0 * 20.0 / 4095.0)]);
        let gap = 20.0 - 2000.0 * 20.0 / 4095.0;
        assert!((max_curve_difference_n(&short, &line) - gap).abs() < 1e-9, "{gap}");
    }

    #[test]
    fn the_cells_curve_is_the_one_in_use_and_a_bundle_that_differs_is_warned_about_once() {
        let rig = SimCellRig::new(SimConfig::default(), "c1").unwrap();
        let mut exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default()).unwrap();
        let task = crate::fleet::durable::tests::task(1);
        let bundle = [(0.0, 0.0), (4095.0, 20.0)];
        // The simulated cell without a file: the bundle's curve.
        assert_eq!(exec.fsr_curve(&task, &bundle, 1).unwrap(), curve(&bundle));
        assert_eq!(exec.fsr_warned, None);

        let cell = curve(&[(0.0, 0.0), (4095.0, 25.0)]);
        let mut exec = exec.with_fsr_calibration(cell.clone(), "fsr.csv");
        assert_eq!(exec.fsr_curve(&task, &bundle, 1).unwrap(), cell, "the cell's file wins");
        assert_eq!(exec.fsr_warned, Some(1), "5 N apart: warned");
        assert_eq!(exec.fsr_curve(&task, &bundle, 1).unwrap(), cell);
        // Within the tolerance of the cell's curve: the same curve, no warning for bundle 2.
        let close = [(0.0, 0.0), (4095.0, 25.0 + FSR_CURVE_TOLERANCE_N / 2.0)];
        assert_eq!(exec.fsr_curve(&task, &close, 2).unwrap(), cell);
        assert_eq!(exec.fsr_warned, Some(1));
        assert_eq!(exec.fsr_curve(&task, &bundle, 3).unwrap(), cell);
        assert_eq!(exec.fsr_warned, Some(3), "a new bundle that differs is warned about");
        // A bundle whose table is no curve is refused even though the cell's would be used.
        let e = exec.fsr_curve(&task, &[(0.0, 5.0), (4095.0, 1.0)], 4).unwrap_err();
        assert!(matches!(e, ExecutorError::Calibration(_)), "{e:?}");
    }
}
