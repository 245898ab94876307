//! Experiment 4, the wet sponge: the combined-lifting model identified on a wet sponge predicts the FSR force
//! on held-out wet runs it never saw — other force levels, another noise seed, and a splash (a
//! [`FaultKind::WetnessJump`]) during the excitation; and every law tracking on a soaked sponge (wetness
//! 1.0, the FSR calibrated at the identification's wetness) with the loop on the wetness-aware force
//! estimate ([`crate::cell::estimate`]) and on the FSR as calibrated, scored on the true contact force.

use super::observables::{fit_combined, pooled_force_metrics, split_runs, ObservablesConfig};
use super::tracking::{hold_config, law, run_case_with, TrackingCase, CONTROLLERS};
use super::ExperimentError;
use crate::identify::{excite, Identified, IdentifyConfig};
use crate::sim::{FaultEvent, FaultKind, SimConfig};
use serde::Serialize;

/// Settings of the wet-sponge study.
#[derive(Debug, Clone, Serialize)]
pub struct WetConfig {
    /// Initial wetness of the training and held-out runs (identification runs up to 0.7).
    pub wetness: f64,
    /// Force levels of the training runs (their first part trains; the identification split applies).
    pub train_forces_n: Vec<f64>,
    /// Force levels of the held-out runs (between the training levels).
    pub test_forces_n: Vec<f64>,
    /// The splash on the held-out runs: simulated time (s since the cell started; the press before the
    /// excitation takes ~8.5 s, so 12 s falls inside the 8 s excitation) and wetness rise.
    pub jump_at_s: f64,
    pub jump_delta: f64,
    /// Seed offset of the held-out runs (a different noise stream from training).
    pub test_seed: u64,
}

impl Default for WetConfig {
    fn default() -> Self {
        Self {
            wetness: 0.9,
            train_forces_n: vec![2.5, 4.5, 6.5, 8.5, 10.5, 12.5],
            test_forces_n: vec![3.5, 7.5, 11.5],
            jump_at_s: 12.0,
            jump_delta: 0.08,
            test_seed: 1000,
        }
    }
}

/// The wet model's held-out force prediction (n-step, the observables horizon).
#[derive(Debug, Clone, Serialize)]
pub struct WetSponge {
    /// Mean squared error, N^2.
    pub mse: f64,
    /// Within-run R^2 (each run's variance about its own mean).
    pub r2: f64,
    /// Mean absolute error, N.
    pub mae: f64,
    pub horizon: usize,
    pub samples: usize,
    /// The same model's one-step scores.
    pub one_step_mse: f64,
    pub one_step_r2: f64,
    pub one_step_mae: f64,
}

/// Identifies the combined-lifting model on wet-sponge excitation runs and scores it on held-out wet runs.
pub fn wet_sponge(
    sim: &SimConfig,
    ident: &Identified,
    icfg: &IdentifyConfig,
    ocfg: &ObservablesConfig,
    cfg: &WetConfig,
) -> Result<WetSponge, ExperimentError> {
    if !(cfg.wetness.is_finite() && (0.0..=1.0).contains(&cfg.wetness)) {
        return Err(ExperimentError::InvalidParameter {
            name: "wetness",
            reason: format!("{} is not in [0, 1]", cfg.wetness),
        });
    }
    let mut train_runs = Vec::new();
    for (i, &f) in cfg.train_forces_n.iter().enumerate() {
        train_runs.push(excite(
            sim,
            &ident.calibration,
            f,
            cfg.wetness,
            icfg,
            icfg.seed.wrapping_add(100 + i as u64),
        )?);
    }
    // The whole of each training run trains (a tiny held-out fraction only satisfies the splitter).
    let (train, _) = split_runs(&train_runs, 0.01)?;
    let model = fit_combined(&train, ocfg)?;
    let mut wet_sim = sim.clone();
    wet_sim.faults.push(FaultEvent::new(cfg.jump_at_s, FaultKind::WetnessJump { delta: cfg.jump_delta }));
    let mut test = Vec::new();
    for (i, &f) in cfg.test_forces_n.iter().enumerate() {
        let run =
            excite(&wet_sim, &ident.calibration, f, cfg.wetness, icfg, cfg.test_seed.wrapping_add(i as u64))?;
        let (x, u) = run.states_inputs();
        test.push((x, u));
    }
    let n = pooled_force_metrics(&model, &test, ocfg.horizon)?;
    let one = pooled_force_metrics(&model, &test, 1)?;
    Ok(WetSponge {
        mse: n.rmse.powi(2),
        r2: n.r2,
        mae: n.mae,
        horizon: ocfg.horizon,
        samples: n.samples,
        one_step_mse: one.rmse.powi(2),
        one_step_r2: one.r2,
        one_step_mae: one.mae,
    })
}

/// Wetness of the soaked sponge.
pub const SOAKED_WETNESS: f64 = 1.0;

/// One law on the soaked sponge, one case: the loop on the force estimate and on the FSR as calibrated.
#[derive(Debug, Clone, Serialize)]
pub struct SoakedRow {
    pub controller: String,
    pub reference: String,
    pub frequency_hz: f64,
    /// True-force RMSE with the loop on the wetness-aware estimate, N.
    pub true_rmse_n: f64,
    /// True-force RMSE with the loop on the FSR as calibrated, N.
    pub fsr_only_true_rmse_n: f64,
    /// Mean true-force error (true - reference) over the tracking phase, both ways, N: the calibration bias.
    pub mean_error_n: f64,
    pub fsr_only_mean_error_n: f64,
    pub complete: bool,
    pub fsr_only_complete: bool,
}

/// Every law of [`CONTROLLERS`] on every case on a soaked sponge, identified and tuned on `sim`.
pub fn soaked_sponge(
    sim: &SimConfig,
    ident: &Identified,
    cases: &[TrackingCase],
) -> Result<Vec<SoakedRow>, ExperimentError> {
    let mut soaked = sim.clone();
    soaked.tool.initial_wetness = SOAKED_WETNESS;
    let mut rows = Vec::new();
    for case in cases {
        for controller in CONTROLLERS {
            let mut runs = Vec::with_capacity(2);
            for enabled in [true, false] {
                let cfg = hold_config(enabled);
                let run = run_case_with(
                    &soaked,
                    ident,
                    law(ident, controller)?,
                    case.reference(),
                    2.0 / case.hz,
                    cfg,
                )?;
                let track = run.outcome.trace.iter().filter(|r| r.phase == crate::cell::swab::Phase::Track);
                let (sum, n) = track
                    .zip(&run.true_force_n)
                    .filter(|(_, f)| f.is_finite())
                    .fold((0.0, 0usize), |(s, n), (r, f)| (s + f - r.force_ref_n, n + 1));
                let mean = if n == 0 { f64::NAN } else { sum / n as f64 };
                runs.push((run.true_rmse_n, mean, run.outcome.complete()));
            }
            rows.push(SoakedRow {
                controller: controller.into(),
                reference: case.shape.name().into(),
                frequency_hz: case.hz,
                true_rmse_n: runs[0].0,
                fsr_only_true_rmse_n: runs[1].0,
                mean_error_n: runs[0].1,
                fsr_only_mean_error_n: runs[1].1,
                complete: runs[0].2,
                fsr_only_complete: runs[1].2,
            });
        }
    }
    Ok(rows)
}
