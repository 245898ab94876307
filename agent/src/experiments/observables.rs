//! Experiment 1, the observables comparison: one global Koopman model per lifting, fitted on the training
//! part of every identification run, scored on the held-out part by the force it predicts.
//!
//! Split: the first `1 - holdout_fraction` of each run trains, the rest is held out (identification's own
//! split, `crate::identify`), so every operating point appears in both and no held-out sample was seen.
//! Score: the FSR force (the first state coordinate, N) predicted `horizon` cycles ahead from every
//! held-out start, pooled over runs. A one-step score is kept too, but at 500 Hz it is bounded by the FSR
//! noise for every lifting (all seven score R^2 0.955..0.960 within 0.004 of each other), so it cannot
//! separate them — nor can it be what the paper's table measured, whose liftings span R^2 0.76..0.96.
//! The paper states no horizon; we score 25 cycles (50 ms), about the force loop's dominant closed-loop time
//! constant (spectral radius ~0.956 per 2 ms step, 1 / (1 - 0.956) ~ 23 steps): the span over which the
//! controller relies on the model.

use super::ExperimentError;
use crate::cell::force::NX;
use crate::identify::ExcitationRun;
use serde::Serialize;
use swab_common::koopman::centres::{Placement, WidthRule};
use swab_common::koopman::edmd::{EdmdAccumulator, EdmdConfig, FitOptions, InputLiftedModel, OutputKind};
use swab_common::koopman::metrics::{OutputMetrics, Predictor};
use swab_common::koopman::observables::{LiftingSpec, ObservableSpec, Scaler};
use swab_common::koopman::sindy::SindyOptions;

/// Settings of the study.
#[derive(Debug, Clone, Serialize)]
pub struct ObservablesConfig {
    /// Fraction of each run held out (its tail).
    pub holdout_fraction: f64,
    /// Prediction horizon of the headline score, cycles (25 cycles = 50 ms at 500 Hz).
    pub horizon: usize,
    /// RBF centres of the RBF, GMM and combined liftings.
    pub rbf_centres: usize,
    /// Harmonics of the Fourier basis, per standardised coordinate, and its period (standardised units).
    pub fourier_harmonics: u32,
    pub fourier_period: f64,
    /// STLSQ contribution threshold of the SINDy-based fit (units of the lifted targets).
    pub sindy_threshold: f64,
    /// Tikhonov term of every least-squares fit (units of G / N).
    pub tikhonov: f64,
    pub seed: u64,
}

impl Default for ObservablesConfig {
    fn default() -> Self {
        Self {
            holdout_fraction: 0.25,
            horizon: 25,
            rbf_centres: 8,
            fourier_harmonics: 2,
            // Standardised data span about +-3: one period of 8 keeps the first harmonic monotone over it.
            fourier_period: 8.0,
            sindy_threshold: 1e-3,
            tikhonov: 1e-8,
            seed: 7,
        }
    }
}

/// One lifting's held-out score (force, N).
#[derive(Debug, Clone, Serialize)]
pub struct ObservableRow {
    pub method: String,
    /// Lifted dimension.
    pub dim: usize,
    /// n-step (the config's horizon) force prediction on held-out data: RMSE and MAE in N, within-run R^2.
    pub rmse: f64,
    pub r2: f64,
    pub mae: f64,
    /// The same, one step ahead.
    pub one_step_rmse: f64,
    pub one_step_r2: f64,
    pub one_step_mae: f64,
    pub samples: usize,
}

/// Train and held-out segments: `(x, u)` with `T` rows of [`NX`] states and `T - 1` inputs each.
pub type Segment = (Vec<f64>, Vec<f64>);

/// Splits each run into its training head and held-out tail.
pub fn split_runs(
    runs: &[ExcitationRun],
    holdout_fraction: f64,
) -> Result<(Vec<Segment>, Vec<Segment>), ExperimentError> {
    if !(holdout_fraction.is_finite() && holdout_fraction > 0.0 && holdout_fraction < 1.0) {
        return Err(ExperimentError::InvalidParameter {
            name: "holdout_fraction",
            reason: format!("{holdout_fraction} is not in (0, 1)"),
        });
    }
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for (i, run) in runs.iter().enumerate() {
        let (x, u) = run.states_inputs();
        let t = u.len() + 1;
        let split = ((t as f64) * (1.0 - holdout_fraction)) as usize;
        if split < 3 || t - split < 3 {
            return Err(ExperimentError::TooShort { what: "identification run", index: i, samples: t });
        }
        train.push((x[..split * NX].to_vec(), u[..split - 1].to_vec()));
        // The held-out tail starts at state `split`; its inputs are u[split..T-1].
        test.push((x[split * NX..].to_vec(), u[split..].to_vec()));
    }
    Ok((train, test))
}

/// Held-out force scores pooled over segments.
#[derive(Debug, Clone, Copy)]
pub struct ForceScore {
    pub rmse: f64,
    pub mae: f64,
    /// Within-run R^2: 1 - sum SS_res / sum SS_tot with each segment's SS_tot about its own mean. Pooling
    /// SS_tot about the global mean would credit every model with the spread between operating points
    /// (2.5..12.5 N), which a constant-per-run predictor already explains.
    pub r2: f64,
    pub samples: usize,
}

/// The force predicted `horizon` steps ahead from every start of every segment, scored against the truth.
pub fn pooled_force_metrics<P: Predictor>(
    model: &P,
    segments: &[Segment],
    horizon: usize,
) -> Result<ForceScore, ExperimentError> {
    let mut out = vec![0.0; horizon * NX];
    let (mut pred, mut truth) = (Vec::new(), Vec::new());
    let (mut ss_res, mut ss_tot) = (0.0, 0.0);
    for (x, u) in segments {
        let t = x.len() / NX;
        let first = truth.len();
        for k in 0..t.saturating_sub(horizon) {
            model.rollout(&x[k * NX..(k + 1) * NX], &u[k..k + horizon], horizon, &mut out)?;
            pred.push(out[(horizon - 1) * NX]);
            truth.push(x[(k + horizon) * NX]);
        }
        let seg = &truth[first..];
        let mean = seg.iter().sum::<f64>() / seg.len().max(1) as f64;
        ss_tot += seg.iter().map(|v| (v - mean).powi(2)).sum::<f64>();
        ss_res += seg.iter().zip(&pred[first..]).map(|(t, p)| (t - p).powi(2)).sum::<f64>();
    }
    // Checks finiteness and sizes, and gives RMSE and MAE.
    let m = OutputMetrics::from_predictions(&pred, &truth, 1)?;
    let r2 = if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { 0.0 };
    Ok(ForceScore { rmse: m.rmse[0], mae: m.mae[0], r2, samples: m.samples })
}

fn score<P: Predictor>(
    method: &str,
    dim: usize,
    model: &P,
    test: &[Segment],
    horizon: usize,
) -> Result<ObservableRow, ExperimentError> {
    let n = pooled_force_metrics(model, test, horizon)?;
    let one = pooled_force_metrics(model, test, 1)?;
    Ok(ObservableRow {
        method: method.into(),
        dim,
        rmse: n.rmse,
        r2: n.r2,
        mae: n.mae,
        one_step_rmse: one.rmse,
        one_step_r2: one.r2,
        one_step_mae: one.mae,
        samples: n.samples,
    })
}

/// EDMD with control (Korda & Mezic 2018): z' = A z + B u + d over the state lifting `spec`.
fn accumulate(spec: &LiftingSpec, train: &[Segment]) -> Result<EdmdAccumulator, ExperimentError> {
    let mut acc = EdmdAccumulator::new(EdmdConfig {
        lifting: spec.clone(),
        input_dim: 1,
        affine: true,
        input_scale: None,
        output: OutputKind::State,
    })?;
    for (x, u) in train {
        acc.push_trajectory(x, u, None)?;
    }
    Ok(acc)
}

/// The method names, in table order.
pub const METHODS: [&str; 7] = ["poly-2", "poly-3", "rbf", "fourier", "gmm-rbf", "sindy", "combined"];

/// Runs the study on identification runs (the suite passes the closed-loop sweeps, [`crate::identify::excite_sweep`]).
pub fn observables_study(
    runs: &[ExcitationRun],
    cfg: &ObservablesConfig,
) -> Result<Vec<ObservableRow>, ExperimentError> {
    if cfg.horizon == 0 {
        return Err(ExperimentError::InvalidParameter {
            name: "horizon",
            reason: "must be at least 1".into(),
        });
    }
    let (train, test) = split_runs(runs, cfg.holdout_fraction)?;
    let train_x: Vec<f64> = train.iter().flat_map(|(x, _)| x.iter().copied()).collect();
    let scaler = Scaler::fit(&train_x, NX)?;
    let scaled = scaler.apply(&train_x);
    let fit = FitOptions { tikhonov: cfg.tikhonov, ..FitOptions::default() };
    let rbf_k = crate::identify::cell_rbf(&scaled, cfg.rbf_centres, cfg.seed)?;
    let rbf_gmm = ObservableSpec::rbf_from_data(
        &scaled,
        NX,
        cfg.rbf_centres,
        Placement::Gmm { iters: 50 },
        WidthRule::ClusterSpread { factor: 1.0 },
        cfg.seed,
    )?;
    let with_identity = |obs: ObservableSpec| LiftingSpec {
        state_dim: NX,
        scaler: Some(scaler.clone()),
        observables: vec![ObservableSpec::Identity, obs],
    };
    let mut rows = Vec::new();
    let state_liftings = [
        ("poly-2", LiftingSpec::polynomial(NX, 2, Some(scaler.clone()))),
        ("poly-3", LiftingSpec::polynomial(NX, 3, Some(scaler.clone()))),
        ("rbf", with_identity(rbf_k)),
        (
            "fourier",
            with_identity(ObservableSpec::Fourier {
                dims: NX,
                harmonics: cfg.fourier_harmonics,
                period: cfg.fourier_period,
            }),
        ),
        ("gmm-rbf", with_identity(rbf_gmm)),
    ];
    for (name, spec) in &state_liftings {
        let acc = accumulate(spec, &train)?;
        let model = acc.fit(&fit)?;
        rows.push(score(name, model.lifted_dim(), &model, &test, cfg.horizon)?);
    }
    // SINDy-based (Brunton et al. 2016): STLSQ over the degree-3 polynomial library.
    let acc = accumulate(&LiftingSpec::polynomial(NX, 3, Some(scaler.clone())), &train)?;
    let (model, report) = acc.fit_sindy(&SindyOptions {
        threshold: cfg.sindy_threshold,
        fit: FitOptions { allow_rank_deficient: true, ..fit },
        ..SindyOptions::default()
    })?;
    let mut row = score("sindy", model.lifted_dim(), &model, &test, cfg.horizon)?;
    row.dim = report.nonzeros;
    rows.push(row);
    let model = fit_combined(&train, cfg)?;
    rows.push(score("combined", model.lifting().dim(), &model, &test, cfg.horizon)?);
    Ok(rows)
}

/// The paper's combined lifting, eq. (lift): Psi(x, u) = [x, u, x^2, u^2, x u, RBF(x)], input-lifted
/// (K_d over s = (x, u), eq. koopman) and fitted on `train`; the scaler is fitted on s, the k-means++ RBF
/// centres on its standardised x part.
pub fn fit_combined(train: &[Segment], cfg: &ObservablesConfig) -> Result<InputLiftedModel, ExperimentError> {
    let s_train: Vec<Vec<f64>> = train.iter().map(|(x, u)| joint(x, u)).collect();
    let s_all: Vec<f64> = s_train.iter().flatten().copied().collect();
    let s_scaler = Scaler::fit(&s_all, NX + 1)?;
    let s_scaled_x: Vec<f64> =
        s_scaler.apply(&s_all).chunks_exact(NX + 1).flat_map(|r| r[..NX].to_vec()).collect();
    let rbf = ObservableSpec::rbf_from_data(
        &s_scaled_x,
        NX,
        cfg.rbf_centres,
        Placement::KMeansPlusPlus { iters: 30 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        cfg.seed,
    )?;
    let spec = LiftingSpec::paper_combined(NX, 1, Some(s_scaler), Some(rbf));
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 0))?;
    for s in &s_train {
        acc.push_trajectory(s, &[], None)?;
    }
    let fit = FitOptions { tikhonov: cfg.tikhonov, ..FitOptions::default() };
    Ok(InputLiftedModel::from_accumulator(&acc, NX, &fit)?)
}

/// Rows s_k = (x_k, u_k) for k = 0..T-2 of a segment (the input-lifted model's joint vector).
fn joint(x: &[f64], u: &[f64]) -> Vec<f64> {
    let mut s = Vec::with_capacity(u.len() * (NX + 1));
    for (k, uk) in u.iter().enumerate() {
        s.extend_from_slice(&x[k * NX..(k + 1) * NX]);
        s.push(*uk);
    }
    s
}
