//! The executor a real agent runs: a fleet task turned into a swab on the cell.
//!
//! [`CellExecutor`] builds the swab from the task (its zigzag plan, its target force) and the verified model
//! bundle ([`CellModelSet`]: the SA-KLQR regions and the FSR calibration), runs it on the real-time thread
//! ([`crate::cell::rt::spawn`]) over the hardware a [`CellRig`] hands out, and turns the outcome into the
//! fleet's result, the swab's learning statistics ([`swab_common::learning`]) and decimated telemetry.
//! Without a bundle, or with a plan or bundle it cannot build, the robot does not move: the task is reported
//! incomplete with the reason.

use std::time::Instant;

use swab_common::bundle::VerifiedBundle;
use swab_common::learning::SwabLearning;
use swab_common::models::CellModelSet;
use swab_common::plan::ZigzagPlan;
use swab_common::proto::{self, Outcome, TaskAssignment, TaskRef, TelemetrySample, PROTO_VERSION};

use super::{Live, SwabExecutor, SwabOutcome};
use crate::cell::force::saklqr_law;
use crate::cell::force::{ForceState, NX};
use crate::cell::rt;
use crate::cell::safety::SafetyConfig;
use crate::cell::swab::{Motion, Phase, SwabConfig, SwabTask, TraceRow};
use crate::drivers::calibration::ForceCalibration;
use crate::hal::{secs_to_nanos, CellHardware, Nanos};
use crate::sim::tool::ToolGeometry;
use crate::sim::{SimCell, SimConfig};

/// Where the executor gets its hardware for one swab.
pub trait CellRig: Send + 'static {
    type Hw: CellHardware + Send + 'static;
    /// Hardware ready to swab `task`'s site.
    fn hardware(&mut self, task: &TaskAssignment) -> Result<Self::Hw, String>;
    /// Hardware back after the swab.
    fn give_back(&mut self, hw: Self::Hw);
    /// The tool's nominal kinematics.
    fn geometry(&self) -> ToolGeometry;
    /// Name for the real-time thread.
    fn name(&self) -> &str;
}

/// The simulated cell as a rig: a fresh cell (a new, dry sponge) per swab, with the site's pad where the
/// plan says the site is, and a per-task seed so every swab sees its own noise.
pub struct SimRig {
    base: SimConfig,
    name: String,
}

impl SimRig {
    /// A simulated rig; `base.seed` is mixed with each task's idempotency key.
    pub fn new(base: SimConfig, name: &str) -> Result<Self, String> {
        base.validate().map_err(|e| format!("simulated cell config: {e}"))?;
        Ok(Self { base, name: name.into() })
    }
}

impl CellRig for SimRig {
    type Hw = SimCell;
    fn hardware(&mut self, task: &TaskAssignment) -> Result<SimCell, String> {
        let mut cfg = self.base.clone();
        cfg.seed = self.base.seed ^ proto::stable_hash(&task.idempotency_key);
        cfg.site.pad_origin_m = task.plan.site_origin;
        SimCell::new(cfg).map_err(|e| format!("simulated cell: {e}"))
    }
    fn give_back(&mut self, _hw: SimCell) {}
    fn geometry(&self) -> ToolGeometry {
        ToolGeometry::from_config(&self.base.tool, &self.base.site)
    }
    fn name(&self) -> &str {
        &self.name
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
    recordings: Option<std::path::PathBuf>,
    /// The rig runs on virtual time (the simulated cell): the whole swab is queued for the recorder.
    virtual_time: bool,
    /// The pad's per-cell calibration (`[hardware] pad_calibration`); the loop's uniform gain without it.
    pad_calibration: Option<crate::drivers::calibration::PadCalibration>,
}

impl<R: CellRig> CellExecutor<R> {
    /// `swab` and `safety` are the cell's commissioning settings; each task sets the target force.
    pub fn new(rig: R, swab: SwabConfig, safety: SafetyConfig) -> Result<Self, String> {
        safety.validate().map_err(|e| format!("safety config: {e}"))?;
        Ok(Self {
            rig,
            swab,
            safety,
            telemetry_every: 10,
            recordings: None,
            virtual_time: false,
            pad_calibration: None,
        })
    }

    /// Every swab converts the pad's raw counts with this per-cell calibration.
    pub fn with_pad_calibration(mut self, cal: crate::drivers::calibration::PadCalibration) -> Self {
        self.pad_calibration = Some(cal);
        self
    }

    /// Records every swab as MCAP into `dir` (created). `virtual_time`: the rig outruns the wall clock, so
    /// the recorder's queue must hold the whole swab rather than a few seconds of it.
    pub fn with_recordings(mut self, dir: std::path::PathBuf, virtual_time: bool) -> Result<Self, String> {
        std::fs::create_dir_all(&dir).map_err(|e| format!("recordings directory {}: {e}", dir.display()))?;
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

    fn run(
        &mut self,
        task: &TaskAssignment,
        set: &CellModelSet,
        bundle_version: u64,
    ) -> Result<(crate::cell::swab::SwabOutcome, f64), String> {
        let plan = ZigzagPlan::new(task.plan.clone()).map_err(|e| format!("plan: {e}"))?;
        let plan_s = plan.duration();
        let law = saklqr_law(set).map_err(|e| format!("model bundle: {e}"))?;
        let calib =
            ForceCalibration::new(&set.fsr_calibration).map_err(|e| format!("FSR calibration: {e}"))?;
        let mut cfg = self.swab.clone();
        cfg.target_force_n = task.target_force_n;
        let period: Nanos = secs_to_nanos(set.control_period_s);
        let hw = self.rig.hardware(task)?;
        let swab = SwabTask::new(
            cfg,
            Motion::Zigzag(plan),
            law,
            calib,
            self.rig.geometry(),
            self.safety.clone(),
            period,
        )
        .map_err(|e| format!("swab settings: {e}"))?
        .with_pad_origin(task.plan.site_origin);
        let mut swab = match &self.pad_calibration {
            Some(cal) => swab.with_pad_calibration(cal.clone()),
            None => swab,
        };
        let recorder = match &self.recordings {
            Some(dir) => {
                // Virtual time: the whole swab (cycles plus 100 Hz pad frames, 1.3x margin); wall clock: the
                // default few seconds, drained live.
                let capacity = if self.virtual_time {
                    let cycles = (plan_s + 60.0) / set.control_period_s;
                    (cycles * 1.25 * 1.3) as usize
                } else {
                    crate::record::DEFAULT_TAP_CAPACITY
                };
                let (tap, rx) = crate::record::tap(capacity);
                swab = swab.with_tap(tap);
                let meta = crate::record::RecordingMeta {
                    task_id: task.task_id.clone(),
                    attempt: task.attempt,
                    plant: task.plant.clone(),
                    cell: task.cell.clone(),
                    site: task.site.id.clone(),
                    bundle_version: Some(bundle_version),
                    start_unix_ns: super::now_ms() * 1_000_000,
                };
                let path = crate::record::recording_path(dir, &task.task_id).map_err(|e| e.to_string())?;
                let cfg = crate::record::RecorderConfig::default();
                Some(
                    crate::record::spawn_recorder(&path, &meta, rx, &cfg)
                        .map_err(|e| format!("recording: {e}"))?,
                )
            }
            None => None,
        };
        let started = Instant::now();
        let handle =
            rt::spawn(self.rig.name(), hw, swab, period).map_err(|e| format!("real-time thread: {e}"))?;
        let (hw, out) = handle.join().map_err(|_| "the real-time thread panicked".to_string())?;
        self.rig.give_back(hw);
        let out = out.map_err(|e| format!("swab settings: {e}"))?;
        if let Some(rec) = recorder {
            // A recording that fails is reported in the log; the swab's result stands on its own.
            if let Err(e) = rec.finish(Some(&out)) {
                tracing::warn!("task {}: recording failed: {e}", task.task_id);
            }
        }
        Ok((out, started.elapsed().as_secs_f64()))
    }
}

/// The fleet's numbers from the cell's, `None` when any is not finite (the coordinator refuses such a result).
pub fn proto_metrics(m: &crate::cell::swab::SwabMetrics) -> Option<proto::SwabMetrics> {
    let p = proto::SwabMetrics {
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
pub fn learning_from_trace(set: &CellModelSet, trace: &[TraceRow]) -> Result<SwabLearning, String> {
    let mut out = SwabLearning::new(set);
    let mut run: Vec<&TraceRow> = Vec::new();
    let flush = |run: &mut Vec<&TraceRow>, out: &mut SwabLearning| -> Result<(), String> {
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
                    out.push(set, run[k].region, &x, &u, &x_next).map_err(|e| e.to_string())?;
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

fn telemetry(task: &TaskAssignment, row: &TraceRow) -> TelemetrySample {
    TelemetrySample {
        proto: PROTO_VERSION,
        task: TaskRef { task_id: task.task_id.clone(), attempt: task.attempt },
        t_s: row.t_s,
        phase: format!("{:?}", row.phase).to_lowercase(),
        force_n: row.force_n,
        force_ref_n: row.force_ref_n,
        centroid_mm: row.centroid.map(|c| [c[0] * 1000.0, c[1] * 1000.0]),
        roll_rad: row.roll_rad,
    }
}

fn incomplete(reason: String) -> SwabOutcome {
    SwabOutcome { outcome: Outcome::Incomplete { reason }, metrics: None, learning: None, fault: None }
}

impl<R: CellRig> SwabExecutor<CellModelSet> for CellExecutor<R> {
    fn execute(
        &mut self,
        task: &TaskAssignment,
        bundle: Option<&VerifiedBundle<CellModelSet>>,
        live: &Live,
    ) -> SwabOutcome {
        let Some(bundle) = bundle else {
            return incomplete("no verified model bundle: the robot does not move".into());
        };
        let set = &bundle.payload;
        let (out, wall_s) = match self.run(task, set, bundle.manifest.version) {
            Ok(v) => v,
            Err(reason) => return incomplete(reason),
        };
        if self.telemetry_every > 0 {
            for row in out.trace.iter().step_by(self.telemetry_every) {
                let s = telemetry(task, row);
                if s.t_s.is_finite() && s.force_n.is_finite() && s.roll_rad.is_finite() {
                    live.telemetry(s);
                }
            }
        }
        let learning = match learning_from_trace(set, &out.trace) {
            Ok(l) if l.samples() > 0 => serde_json::to_value(&l).ok(),
            Ok(_) => None,
            Err(e) => {
                tracing::warn!("task {}: learning statistics dropped: {e}", task.task_id);
                None
            }
        };
        tracing::debug!("task {} swabbed in {wall_s:.3} s wall", task.task_id);
        let metrics = proto_metrics(&out.metrics);
        match out.fault {
            None => SwabOutcome { outcome: Outcome::Complete, metrics, learning, fault: None },
            Some(f) => {
                let reason = format!("{f} (in {:?})", out.last_phase);
                SwabOutcome {
                    outcome: Outcome::Incomplete { reason: reason.clone() },
                    metrics,
                    learning,
                    // A safety fault latches the cell: it takes no task until an operator restarts it.
                    fault: Some(reason),
                }
            }
        }
    }
}

/// The real cell as a rig: the UR arm over RTDE and the FSR and pad over serial ([`UrCell`]), opened at the
/// first swab and kept open between swabs (reopened after a swab that lost it).
///
/// [`UrCell`]: crate::drivers::hardware::UrCell
pub struct DriverRig {
    cfg: crate::drivers::hardware::HardwareConfig,
    cell: Option<crate::drivers::hardware::UrCell>,
    geometry: ToolGeometry,
    name: String,
}

impl DriverRig {
    /// `geometry`: the tool's nominal kinematics from commissioning.
    pub fn new(cfg: crate::drivers::hardware::HardwareConfig, geometry: ToolGeometry, name: &str) -> Self {
        Self { cfg, cell: None, geometry, name: name.into() }
    }
}

impl CellRig for DriverRig {
    type Hw = crate::drivers::hardware::UrCell;
    fn hardware(&mut self, _task: &TaskAssignment) -> Result<Self::Hw, String> {
        match self.cell.take() {
            Some(c) => Ok(c),
            None => crate::drivers::hardware::UrCell::open(&self.cfg).map_err(|e| format!("hardware: {e}")),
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
