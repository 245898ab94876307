//! The simulated cell as the fleet executor's rig ([`SimCellRig`]): a fresh [`SimCell`] per swab.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use swab_common::proto::{self, TaskAssignment};

use super::tool::ToolGeometry;
use super::{SimCell, SimConfig, SimError};
use crate::cell::estimate::PadForceCalibration;
use crate::fleet::executor::CellRig;

/// Why the simulated rig could not be built or could not hand out a cell.
#[derive(Debug, thiserror::Error)]
pub enum SimCellRigError {
    #[error("simulated cell config: {0}")]
    Config(#[source] SimError),
    #[error("simulated cell: {0}")]
    Cell(#[source] SimError),
}

/// The simulated cell as a rig: a fresh cell (a new, dry sponge) per swab, with the site's pad where the
/// plan says the site is, and a per-task seed so every swab sees its own noise.
pub struct SimCellRig {
    base: SimConfig,
    name: String,
    /// A new sponge batch: once the flag is set, every swab's cell uses this tool.
    batch: Option<(Arc<AtomicBool>, super::ToolConfig)>,
    /// Virtual seconds per wall second ([`SimCell::paced`]); 0: unpaced.
    pace: f64,
}

impl SimCellRig {
    /// A simulated rig; `base.seed` is mixed with each task's idempotency key.
    pub fn new(base: SimConfig, name: &str) -> Result<Self, SimCellRigError> {
        base.validate().map_err(SimCellRigError::Config)?;
        Ok(Self { base, name: name.into(), batch: None, pace: 0.0 })
    }

    /// Every swab's cell runs `factor` times faster than the wall clock (1: real time), so that live views
    /// can follow it; 0 (the default) runs flat out.
    pub fn with_pace(mut self, factor: f64) -> Self {
        self.pace = factor;
        self
    }

    /// Swabs with `tool` (a new sponge batch) once `arrived` is set; checked when set up.
    pub fn with_batch_change(
        mut self,
        arrived: Arc<AtomicBool>,
        tool: super::ToolConfig,
    ) -> Result<Self, SimCellRigError> {
        let mut cfg = self.base.clone();
        cfg.tool = tool.clone();
        cfg.validate().map_err(SimCellRigError::Config)?;
        self.batch = Some((arrived, tool));
        Ok(self)
    }
}

impl SimCellRig {
    /// The cell `task` swabs on: the task's seed, its site's pad, the sponge batch in use.
    fn task_config(&self, task: &TaskAssignment) -> SimConfig {
        let mut cfg = self.base.clone();
        cfg.seed = self.base.seed ^ proto::stable_hash(&task.idempotency_key);
        cfg.site.pad_origin_m = task.plan.site_origin;
        if let Some((arrived, tool)) = &self.batch {
            if arrived.load(Ordering::SeqCst) {
                cfg.tool = tool.clone();
            }
        }
        cfg
    }
}

impl CellRig for SimCellRig {
    type Hw = SimCell;
    type Error = SimCellRigError;
    fn hardware(&mut self, task: &TaskAssignment) -> Result<SimCell, SimCellRigError> {
        Ok(SimCell::new(self.task_config(task)).map_err(SimCellRigError::Cell)?.paced(self.pace))
    }
    /// The task's pad (its seed draws the cells' gains) commissioned as a force sensor.
    fn pad_force_calibration(&self, task: &TaskAssignment) -> Option<PadForceCalibration> {
        super::pad::pad_force_calibration(&self.task_config(task)).ok()
    }
    fn give_back(&mut self, _hw: SimCell) {}
    fn geometry(&self) -> ToolGeometry {
        ToolGeometry::from_config(&self.base.tool, &self.base.site)
    }
    fn name(&self) -> &str {
        &self.name
    }
}
