//! `swab-agent identify` from the agent's settings ([`Commission`]): which cell (`[hardware]`: the simulated
//! cell, or the real one through the drivers of `run`), the plan (`[identify]`, `[agent] tool_type`), the
//! envelope (`[safety]`) and, on a real cell, the FSR's characterisation table (`[hardware] fsr_calibration`:
//! the bench test's, as the paper characterises the sensor on a texture analyser, not on the robot; the
//! table ships in the model set, so the cell's loop uses the same curve).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use super::*;
use crate::drivers::hardware::HardwareConfig;
use crate::settings::{Hardware, Settings};
use swab_host::settings::BinarySettings;

/// Identification prepared from the settings, before anything moves.
pub struct Commission {
    cfg: IdentifyConfig,
    plan: Plan,
    target: Target,
}

enum Target {
    // Boxed: both are large and the target is built once.
    Sim(Box<SimConfig>),
    Cell { bench: Box<DriverBench>, calibration: ForceCalibration },
}

impl Commission {
    /// Reads the settings (none: the defaults, on the simulated cell). `sim` replaces `[hardware]
    /// sim_config` (mode `sim` only); `preview_horizon` replaces `[identify] preview_horizon`. `abort`
    /// (Ctrl-C) retracts and stops a real cell's run.
    pub fn prepare(
        settings: Option<&Settings>,
        sim: Option<SimConfig>,
        preview_horizon: Option<usize>,
        abort: Arc<AtomicBool>,
    ) -> Result<Self, IdentifyError> {
        let settings_err = |e: swab_host::settings::SettingsError| IdentifyError::Config(e.to_string());
        let mut cfg = settings.map(|s| s.values().identify.clone()).unwrap_or_default();
        if let Some(s) = settings {
            cfg.tool_type = s.values().agent.tool_type.clone();
        }
        if let Some(h) = preview_horizon {
            cfg.preview_horizon = h;
        }
        check_config(&cfg)?;
        let hardware = match settings {
            Some(s) => s.hardware().map_err(settings_err)?,
            None => Hardware::Sim { config: None },
        };
        let safety = settings.map(|s| s.safety_config()).unwrap_or_default();
        let nominal = SimConfig::default();
        match hardware {
            Hardware::Sim { config } => {
                let sim = match (sim, config) {
                    (Some(sim), _) => sim,
                    (None, Some(path)) => SimConfig::load(&path)?,
                    (None, None) => SimConfig::default(),
                };
                let plan = plan(&cfg, sim.control_period_s, false, safety.max_force_n);
                Ok(Self { cfg, plan, target: Target::Sim(Box::new(sim)) })
            }
            Hardware::Rtde { arm, fsr, pad } => {
                let settings =
                    settings.ok_or_else(|| IdentifyError::Config("mode rtde needs settings".into()))?;
                if sim.is_some() {
                    return Err(IdentifyError::Config(
                        "a simulation config applies to [hardware] mode = \"sim\" only; this cell is mode rtde"
                            .into(),
                    ));
                }
                let (_, calibration) =
                    settings.fsr_calibration().map_err(settings_err)?.ok_or_else(|| {
                        IdentifyError::Calibration(
                            "identify on a real cell needs [hardware] fsr_calibration: the embedded FSR's \
                         characterisation table (adc,newtons CSV from the bench test, docs/protocols.md \
                         \"Calibration\")"
                                .into(),
                        )
                    })?;
                let agent = &settings.values().agent;
                let period = nominal.control_period_s;
                let hw = HardwareConfig::new(arm, fsr, pad).with_backstops_above(&safety, period);
                // The nominal tool of the paper's cell, as `run` uses on a real cell.
                let geometry = ToolGeometry::from_config(&nominal.tool, &nominal.site);
                let o = nominal.site.pad_origin_m;
                let xy = cfg.press_xy_m.unwrap_or([o[0] + 0.05, o[1] + 0.05]);
                let bench = DriverBench::new(hw, geometry, xy, period, safety.clone(), abort)?
                    .with_names(&agent.plant, &agent.cell);
                let mut plan = plan(&cfg, period, true, safety.max_force_n);
                plan.lines.insert(0, format!("cell {}/{}: {}", agent.plant, agent.cell, bench.describe()));
                plan.lines.insert(1, format!("FSR calibration: {}", calibration.describe()));
                Ok(Self { cfg, plan, target: Target::Cell { bench: Box::new(bench), calibration } })
            }
        }
    }

    /// What the runs will do (the whole output of `--dry-run`).
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// True when the runs move a real arm (the operator confirms first).
    pub fn moves_an_arm(&self) -> bool {
        matches!(self.target, Target::Cell { .. })
    }

    /// The settings identification runs with.
    pub fn config(&self) -> &IdentifyConfig {
        &self.cfg
    }

    /// Runs the whole procedure.
    pub fn run(self) -> Result<Identified, IdentifyError> {
        match self.target {
            Target::Sim(sim) => identify(&sim, &self.cfg),
            Target::Cell { mut bench, calibration } => {
                let table: Vec<(f64, f64)> = calibration.points().collect();
                identify_on(bench.as_mut(), &self.cfg, (calibration, table))
            }
        }
    }
}
