//! Prediction quality on held-out data: one-step and n-step RMSE, MAE and R^2 per output.

use super::{check_finite, check_rows, row_count, KoopmanError};
use serde::{Deserialize, Serialize};

/// A model that predicts outputs from a state and a sequence of inputs.
pub trait Predictor {
    /// Length of the state vector a rollout starts from.
    fn input_dim(&self) -> usize;
    /// Length of one control input.
    fn control_dim(&self) -> usize;
    fn output_dim(&self) -> usize;
    /// Writes the predicted outputs `y_{1..=steps}` (row-major) from `x0` under `us` (`steps` rows).
    fn rollout(&self, x0: &[f64], us: &[f64], steps: usize, out: &mut [f64]) -> Result<(), KoopmanError>;
}

/// Error metrics per output coordinate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputMetrics {
    pub rmse: Vec<f64>,
    pub mae: Vec<f64>,
    /// `1 - SS_res / SS_tot`; `NaN`-free: a constant truth gives 1 for an exact prediction, else 0
    /// (explicitly, since SS_tot = 0 makes the ratio meaningless).
    pub r2: Vec<f64>,
    pub samples: usize,
}

impl OutputMetrics {
    /// Metrics of row-major predictions against the truth (rows of `dim`).
    pub fn from_predictions(pred: &[f64], truth: &[f64], dim: usize) -> Result<Self, KoopmanError> {
        let rows = row_count("predictions", pred, dim)?;
        check_rows("truth", truth, dim, rows)?;
        if rows == 0 {
            return Err(KoopmanError::TooFewSamples { samples: 0, needed: 1 });
        }
        check_finite("predictions", pred, dim)?;
        check_finite("truth", truth, dim)?;
        let mut mean = vec![0.0; dim];
        for r in truth.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += v / rows as f64;
            }
        }
        let (mut sse, mut sae, mut sst) = (vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]);
        for (p, t) in pred.chunks_exact(dim).zip(truth.chunks_exact(dim)) {
            for i in 0..dim {
                let e = p[i] - t[i];
                sse[i] += e * e;
                sae[i] += e.abs();
                sst[i] += (t[i] - mean[i]).powi(2);
            }
        }
        let nf = rows as f64;
        let r2 = sse
            .iter()
            .zip(&sst)
            .map(|(e, t)| {
                if *t > 0.0 {
                    1.0 - e / t
                } else if *e == 0.0 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        Ok(Self {
            rmse: sse.iter().map(|e| (e / nf).sqrt()).collect(),
            mae: sae.iter().map(|e| e / nf).collect(),
            r2,
            samples: rows,
        })
    }

    pub fn mean_rmse(&self) -> f64 {
        mean(&self.rmse)
    }
    pub fn mean_mae(&self) -> f64 {
        mean(&self.mae)
    }
    pub fn mean_r2(&self) -> f64 {
        mean(&self.r2)
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// One-step and `horizon`-step metrics of a model on a held-out trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub one_step: OutputMetrics,
    /// The error of the prediction exactly `horizon` steps ahead, from every start that has one.
    pub n_step: OutputMetrics,
    pub horizon: usize,
}

/// Evaluates `model` on a trajectory: `x` has `T` rows of the model's input, `u` has `T - 1` rows, and the
/// true outputs are `y` (`T` rows) or, when `None`, the leading `output_dim` coordinates of each state.
pub fn evaluate<P: Predictor + ?Sized>(
    model: &P,
    x: &[f64],
    u: &[f64],
    y: Option<&[f64]>,
    horizon: usize,
) -> Result<Evaluation, KoopmanError> {
    let (nin, m, ny) = (model.input_dim(), model.control_dim(), model.output_dim());
    let t_len = row_count("evaluation states", x, nin)?;
    if horizon == 0 {
        return Err(KoopmanError::InvalidParameter { name: "horizon", reason: "must be at least 1".into() });
    }
    if t_len < horizon + 1 {
        return Err(KoopmanError::TooFewSamples { samples: t_len as u64, needed: horizon + 1 });
    }
    check_rows("evaluation inputs", u, m, t_len - 1)?;
    check_finite("evaluation states", x, nin)?;
    check_finite("evaluation inputs", u, m.max(1))?;
    let truth_row = |k: usize| -> &[f64] {
        match y {
            Some(y) => &y[k * ny..(k + 1) * ny],
            None => &x[k * nin..k * nin + ny],
        }
    };
    match y {
        Some(y) => check_rows("evaluation outputs", y, ny, t_len)?,
        None if ny > nin => {
            return Err(KoopmanError::DimensionMismatch {
                what: "outputs read from states",
                expected: nin,
                got: ny,
            })
        }
        None => {}
    }
    let mut out = vec![0.0; horizon * ny];
    let metrics_for = |h: usize, out: &mut [f64]| -> Result<OutputMetrics, KoopmanError> {
        let starts = t_len - h;
        let mut pred = Vec::with_capacity(starts * ny);
        let mut truth = Vec::with_capacity(starts * ny);
        for k in 0..starts {
            model.rollout(&x[k * nin..(k + 1) * nin], &u[k * m..(k + h) * m], h, &mut out[..h * ny])?;
            pred.extend_from_slice(&out[(h - 1) * ny..h * ny]);
            truth.extend_from_slice(truth_row(k + h));
        }
        OutputMetrics::from_predictions(&pred, &truth, ny)
    };
    let one_step = metrics_for(1, &mut out)?;
    let n_step = metrics_for(horizon, &mut out)?;
    Ok(Evaluation { one_step, n_step, horizon })
}
