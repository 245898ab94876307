//! Where identification runs ([`Bench`]): the simulated cell ([`SimBench`], a fresh cell per run with the
//! sponge wetted to the operating point) or a real cell through the same drivers as `swab-agent run`
//! ([`DriverBench`]: the UR arm over RTDE and the FSR over serial, [`UrCell`]), every command passed through
//! the same [`SafetyEnvelope`] as a swab's, with an abort flag (Ctrl-C) that retracts.
//!
//! On a real cell the sponge's wetness is whatever the operator put on the tool: each wetness level of the
//! settings is one pass over the force levels, and the operator wets the sponge between passes (the plan
//! printed before the arm moves says so).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use super::*;
use crate::cell::safety::{SafetyConfig, SafetyEnvelope};
use crate::drivers::hardware::{HardwareConfig, UrCell};

/// Which operating point a run is for: `None` is the cell as configured (the relay experiment).
pub type RunPoint = Option<(f64, u64)>;

/// The cell identification runs on.
pub trait Bench {
    type Hw: Arm + ForceCell + Clock;
    /// The control period, s.
    fn control_period_s(&self) -> f64;
    /// Hardware for one run at `point` (sponge wetness 0..1, noise seed). A simulated bench builds a fresh
    /// cell with that sponge; a real cell is the same cell every run.
    fn hardware(&mut self, point: RunPoint) -> Result<Self::Hw, IdentifyError>;
    /// The hardware back after a run.
    fn give_back(&mut self, hw: Self::Hw);
    /// The tool's nominal kinematics.
    fn geometry(&self) -> ToolGeometry;
    /// Where the sponge presses: x, y of the site point in the base frame, metres.
    fn press_xy(&self) -> [f64; 2];
    /// The guard every command of a run passes; `None` on the simulated bench, whose runs are the paper's
    /// open excitation (its PRBS edges are faster than the envelope's roll-rate limit).
    fn guard(&self) -> Option<Guard>;
    /// Where the models come from, for their provenance.
    fn describe(&self) -> String;
    /// The wetness levels the simulated bench can set; on a real cell, the operator's passes.
    fn sets_wetness(&self) -> bool;
}

/// The safety envelope of one run and the abort flag it watches.
pub struct Guard {
    pub envelope: SafetyEnvelope,
    pub abort: Arc<AtomicBool>,
    /// The cell's names, for the log.
    pub plant: String,
    pub cell: String,
}

impl Guard {
    pub(super) fn aborted(&self) -> bool {
        self.abort.load(Ordering::Relaxed)
    }
}

/// The simulated cell, in-process, on virtual time.
pub struct SimBench {
    pub sim: SimConfig,
}

impl Bench for SimBench {
    type Hw = SimCell;
    fn control_period_s(&self) -> f64 {
        self.sim.control_period_s
    }
    fn hardware(&mut self, point: RunPoint) -> Result<SimCell, IdentifyError> {
        let mut sc = self.sim.clone();
        if let Some((wetness, seed)) = point {
            sc.tool.initial_wetness = wetness;
            sc.seed = seed;
        }
        Ok(SimCell::new(sc)?)
    }
    fn give_back(&mut self, _hw: SimCell) {}
    fn geometry(&self) -> ToolGeometry {
        ToolGeometry::from_config(&self.sim.tool, &self.sim.site)
    }
    fn press_xy(&self) -> [f64; 2] {
        [self.sim.site.pad_origin_m[0] + 0.05, self.sim.site.pad_origin_m[1] + 0.05]
    }
    fn guard(&self) -> Option<Guard> {
        None
    }
    fn describe(&self) -> String {
        "the simulated cell".into()
    }
    fn sets_wetness(&self) -> bool {
        true
    }
}

/// A real cell through its drivers (or the emulated cell behind the same protocols).
pub struct DriverBench {
    hw: HardwareConfig,
    cell: Option<UrCell>,
    geometry: ToolGeometry,
    press_xy: [f64; 2],
    control_period_s: f64,
    safety: SafetyConfig,
    abort: Arc<AtomicBool>,
    plant: String,
    cell_id: String,
}

impl DriverBench {
    /// `press_xy`: the site point the sponge presses on (the centre of the pad); `safety`: the cell's
    /// envelope (`[safety]` of the agent's settings); `abort`: set it (Ctrl-C) to retract and stop.
    pub fn new(
        hw: HardwareConfig,
        geometry: ToolGeometry,
        press_xy: [f64; 2],
        control_period_s: f64,
        safety: SafetyConfig,
        abort: Arc<AtomicBool>,
    ) -> Result<Self, IdentifyError> {
        safety.validate().map_err(|e| IdentifyError::Config(format!("[safety]: {e}")))?;
        if !(control_period_s.is_finite() && control_period_s > 0.0) {
            return Err(IdentifyError::Config(format!(
                "control period {control_period_s} s must be positive"
            )));
        }
        let (plant, cell_id) = (String::new(), String::new());
        Ok(Self { hw, cell: None, geometry, press_xy, control_period_s, safety, abort, plant, cell_id })
    }

    /// The cell's plant and cell ids, for the log lines of its runs.
    pub fn with_names(mut self, plant: &str, cell: &str) -> Self {
        self.plant = plant.into();
        self.cell_id = cell.into();
        self
    }
}

impl Bench for DriverBench {
    type Hw = UrCell;
    fn control_period_s(&self) -> f64 {
        self.control_period_s
    }
    fn hardware(&mut self, _point: RunPoint) -> Result<UrCell, IdentifyError> {
        match self.cell.take() {
            Some(c) => Ok(c),
            None => UrCell::open(&self.hw).map_err(|e| IdentifyError::Hardware(e.to_string())),
        }
    }
    fn give_back(&mut self, hw: UrCell) {
        self.cell = Some(hw);
    }
    fn geometry(&self) -> ToolGeometry {
        self.geometry
    }
    fn press_xy(&self) -> [f64; 2] {
        self.press_xy
    }
    fn guard(&self) -> Option<Guard> {
        let nominal = self.geometry.tcp_pose_for_sponge(self.press_xy, 0.0, 0.0).orientation;
        let period = secs_to_nanos(self.control_period_s);
        // Validated in `new`: building the envelope cannot fail here.
        SafetyEnvelope::new(self.safety.clone(), period, nominal).ok().map(|envelope| Guard {
            envelope,
            abort: self.abort.clone(),
            plant: self.plant.clone(),
            cell: self.cell_id.clone(),
        })
    }
    fn describe(&self) -> String {
        format!("the cell at RTDE {} (FSR {})", self.hw.rtde.addr, self.hw.fsr.path)
    }
    fn sets_wetness(&self) -> bool {
        false
    }
}
