//! Per-region EDMD statistics from swabs (fleet learning): what a cell learns from a swab, and how the
//! coordinator merges the fleet's statistics and refits them into a better model set.
//!
//! After each swab a cell ships, per SA-KLQR region it ran in, the EDMD accumulator of the transitions it
//! saw (the additive sums `G = sum w w^T`, `H = sum w z'^T` of the paper's eq. koopman, with `w = [z; u; 1]`)
//! and the sum of the squared next-step force: never raw data. Sums from any number of swabs and cells merge
//! by addition ([`EdmdAccumulator::merge`]), so the coordinator's refit on the merged sums is the batch EDMD
//! fit on everything the fleet saw (Korda & Mezic 2018; the sums are exact, not an approximation).
//!
//! [`refit`] refits each region that has enough data, re-solves its tracking LQR with the region's own
//! weights and operating point, and keeps the new model only where its one-step force residual on held-out
//! statistics is no worse than the current model's. The residual needs no raw data: for a force predictor
//! row `t`, `sum (F' - t^T w)^2 = sum F'^2 - 2 t^T H_0 + t^T G t`.

use crate::control::{design_tracking_lqr, DareOptions, TrackingWeights};
use crate::koopman::{EdmdAccumulator, EdmdConfig, FitOptions, KoopmanError, OutputKind};
use crate::linalg::DMat;
use crate::models::{CellModelSet, ModelSetError};
use faer::Mat;
use serde::{Deserialize, Serialize};

pub mod compact;
#[cfg(test)]
mod compact_tests;
pub use compact::{lifting_digest, CompactLearning};

/// Version of [`SwabLearning`]'s JSON form.
pub const LEARNING_FORMAT: u32 = 1;

/// What is wrong with learning statistics or a refit.
#[derive(Debug, thiserror::Error)]
pub enum LearningError {
    #[error("learning format {got} is not supported (expected {LEARNING_FORMAT})")]
    Format { got: u32 },
    #[error("region {region} does not exist in the model set ({regions} regions)")]
    UnknownRegion { region: usize, regions: usize },
    #[error("region {region}: the statistics were taken with another lifting or input layout")]
    ConfigMismatch { region: usize },
    #[error("region {region}: {what} is not finite or negative")]
    BadValue { region: usize, what: &'static str },
    #[error("region {region}: {0}", region = .1)]
    Koopman(KoopmanError, usize),
    #[error("region {region}: LQR design failed: {detail}")]
    Design { region: usize, detail: String },
    #[error("refitted set is invalid: {0}")]
    Invalid(#[from] ModelSetError),
    #[error("invalid refit option {name}: {reason}")]
    Options { name: &'static str, reason: String },
    #[error("learning statistics refused: {field}: {why}")]
    Wire { field: String, why: String },
}

/// One region's statistics from one or more swabs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RegionStats {
    pub region: usize,
    pub accumulator: EdmdAccumulator,
    /// sum over the transitions of F_{k+1}^2 (for residuals from the sums).
    pub next_force_sq_sum: f64,
}

/// What one swab (or a merge of many) taught: the payload of `proto::LearningStats::stats`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SwabLearning {
    pub format: u32,
    pub tool_type: String,
    /// The model set version the statistics were taken under.
    pub base_version: u64,
    pub regions: Vec<RegionStats>,
}

/// The accumulator configuration every region of `set` is identified with (as `agent::identify` does:
/// roll increment as the single input, an explicit affine term, lifted next state as output).
pub fn region_config(set: &CellModelSet) -> EdmdConfig {
    EdmdConfig {
        lifting: set.lifting.clone(),
        input_dim: 1,
        affine: true,
        input_scale: None,
        output: OutputKind::State,
    }
}

impl SwabLearning {
    /// Empty statistics for `set`.
    pub fn new(set: &CellModelSet) -> Self {
        Self {
            format: LEARNING_FORMAT,
            tool_type: set.tool_type.clone(),
            base_version: set.version,
            regions: vec![],
        }
    }

    /// Adds one transition `(x_k, u_k) -> x_{k+1}` seen while region `region` was in charge.
    pub fn push(
        &mut self,
        set: &CellModelSet,
        region: usize,
        x: &[f64],
        u: &[f64],
        x_next: &[f64],
    ) -> Result<(), LearningError> {
        if region >= set.regions.len() {
            return Err(LearningError::UnknownRegion { region, regions: set.regions.len() });
        }
        let slot = match self.regions.iter().position(|r| r.region == region) {
            Some(i) => i,
            None => {
                let acc = EdmdAccumulator::new(region_config(set))
                    .map_err(|e| LearningError::Koopman(e, region))?;
                self.regions.push(RegionStats { region, accumulator: acc, next_force_sq_sum: 0.0 });
                self.regions.len() - 1
            }
        };
        let r = &mut self.regions[slot];
        r.accumulator.push(x, u, x_next, None).map_err(|e| LearningError::Koopman(e, region))?;
        r.next_force_sq_sum += x_next[0] * x_next[0];
        Ok(())
    }

    /// Transitions in all regions.
    pub fn samples(&self) -> u64 {
        self.regions.iter().map(|r| r.accumulator.count()).sum()
    }

    /// Checks the statistics against the model set they claim to belong to.
    pub fn check(&self, set: &CellModelSet) -> Result<(), LearningError> {
        if self.format != LEARNING_FORMAT {
            return Err(LearningError::Format { got: self.format });
        }
        let config = region_config(set);
        for r in &self.regions {
            if r.region >= set.regions.len() {
                return Err(LearningError::UnknownRegion { region: r.region, regions: set.regions.len() });
            }
            if r.accumulator.config() != &config {
                return Err(LearningError::ConfigMismatch { region: r.region });
            }
            if !(r.next_force_sq_sum.is_finite() && r.next_force_sq_sum >= 0.0) {
                return Err(LearningError::BadValue { region: r.region, what: "next_force_sq_sum" });
            }
            let finite = |m: faer::MatRef<'_, f64>| {
                (0..m.nrows()).all(|i| (0..m.ncols()).all(|j| m[(i, j)].is_finite()))
            };
            if !finite(r.accumulator.gram()) || !finite(r.accumulator.cross()) {
                return Err(LearningError::BadValue { region: r.region, what: "accumulator sums" });
            }
        }
        Ok(())
    }

    /// Adds `other`'s statistics (same lifting); regions are matched by index.
    pub fn merge(&mut self, other: &SwabLearning) -> Result<(), LearningError> {
        for o in &other.regions {
            match self.regions.iter_mut().find(|r| r.region == o.region) {
                Some(r) => {
                    r.accumulator
                        .merge(&o.accumulator)
                        .map_err(|_| LearningError::ConfigMismatch { region: o.region })?;
                    r.next_force_sq_sum += o.next_force_sq_sum;
                }
                None => self.regions.push(o.clone()),
            }
        }
        Ok(())
    }

    fn region(&self, region: usize) -> Option<&RegionStats> {
        self.regions.iter().find(|r| r.region == region)
    }
}

/// Mean squared one-step force residual of a predictor row `t = [A_0., B_0., d_0]` on statistics `s`, from
/// the sums alone (module doc).
pub fn force_residual_mse(s: &RegionStats, t: &[f64]) -> Option<f64> {
    let (g, h) = (s.accumulator.gram(), s.accumulator.cross());
    let n = s.accumulator.count();
    if n == 0 || t.len() != g.nrows() {
        return None;
    }
    let p = t.len();
    let mut quad = 0.0;
    let mut lin = 0.0;
    for i in 0..p {
        lin += t[i] * h[(i, 0)];
        for j in 0..p {
            quad += t[i] * g[(i, j)] * t[j];
        }
    }
    let sse = (s.next_force_sq_sum - 2.0 * lin + quad).max(0.0);
    Some(sse / n as f64)
}

/// The force predictor row of a shipped region, as the cell runs it (no affine term: the cell's one-step
/// predictor and LQR use A and B about the operating point).
fn shipped_row(set: &CellModelSet, region: usize) -> Vec<f64> {
    let r = &set.regions[region];
    let mut t = r.a.data[..r.a.cols].to_vec();
    t.extend_from_slice(&r.b.data[..r.b.cols]);
    t.push(0.0);
    t
}

/// Settings of [`refit`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefitOptions {
    /// A region is refitted only with at least this many pooled transitions (500 Hz: 4000 = 8 s of contact).
    pub min_region_samples: u64,
    /// The refit must not raise the held-out force residual MSE by more than this fraction.
    pub max_residual_increase: f64,
    /// Tikhonov term of the fit (as identification uses).
    pub tikhonov: f64,
    /// How strongly a refit is held to the region's current model, in units of the standardised Gram
    /// ([`crate::koopman::EdmdAccumulator::fit_toward`]): directions of the regressors the pooled swabs excite
    /// less than this stay at the current model. The fleet's statistics come from closed-loop tracking, where
    /// the roll increment is nearly a function of the state, so its input gain is poorly determined; fitted
    /// freely (0), refits saturated the roll on 5 of the 7 canaries seen (the README's fleet learning notes).
    #[serde(default = "default_prior_weight")]
    pub prior_weight: f64,
}

fn default_prior_weight() -> f64 {
    1e-2
}

impl Default for RefitOptions {
    fn default() -> Self {
        Self {
            min_region_samples: 4000,
            max_residual_increase: 0.0,
            tikhonov: 1e-8,
            prior_weight: default_prior_weight(),
        }
    }
}

/// What happened to one region in a refit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionRefit {
    pub region: usize,
    pub samples: u64,
    /// Held-out force residual MSE (N^2) of the current and the refitted model, when held-out data exist.
    pub residual_before: Option<f64>,
    pub residual_after: Option<f64>,
    pub updated: bool,
    pub why: String,
}

/// The outcome of a refit: the new set (when any region improved) and a line per region.
#[derive(Debug, Clone)]
pub struct Refit {
    pub set: Option<CellModelSet>,
    pub regions: Vec<RegionRefit>,
}

/// Refits every region of `base` with pooled training statistics `train`, checks each on `held_out`,
/// re-solves its LQR (same Q, Q_I, R, z0, u0) and validates the whole set (dimensions, finiteness,
/// closed-loop spectral radius, gains re-derived). `version` is the new set's version.
pub fn refit(
    base: &CellModelSet,
    train: &SwabLearning,
    held_out: &SwabLearning,
    version: u64,
    opts: &RefitOptions,
) -> Result<Refit, LearningError> {
    if !(opts.tikhonov.is_finite() && opts.tikhonov >= 0.0) {
        return Err(LearningError::Options { name: "tikhonov", reason: format!("{}", opts.tikhonov) });
    }
    if !(opts.prior_weight.is_finite() && opts.prior_weight >= 0.0) {
        return Err(LearningError::Options {
            name: "prior_weight",
            reason: format!("{}", opts.prior_weight),
        });
    }
    if !(opts.max_residual_increase.is_finite() && opts.max_residual_increase >= 0.0) {
        return Err(LearningError::Options {
            name: "max_residual_increase",
            reason: format!("{}", opts.max_residual_increase),
        });
    }
    train.check(base)?;
    held_out.check(base)?;
    let mut set = base.clone();
    let mut report = Vec::new();
    let fit_opts = FitOptions { tikhonov: opts.tikhonov, ..FitOptions::default() };
    for region in 0..base.regions.len() {
        let samples = train.region(region).map(|r| r.accumulator.count()).unwrap_or(0);
        let mut line = RegionRefit {
            region,
            samples,
            residual_before: None,
            residual_after: None,
            updated: false,
            why: String::new(),
        };
        let Some(stats) = train.region(region).filter(|_| samples >= opts.min_region_samples) else {
            line.why = format!("{samples} transitions, fewer than {}", opts.min_region_samples);
            report.push(line);
            continue;
        };
        // The cell runs A and B without the affine term (`shipped_row`), so they are fitted without it:
        // fitted jointly with d and shipped without it, they predicted the held-out swabs 100-1000x worse
        // (measured: held-out force MSE 7-90 N^2 against the current model's 0.003-0.8). The fit is shrunk
        // toward the region's current (A, B) by `prior_weight` (see RefitOptions).
        let reg = &base.regions[region];
        let prior = reg.a.to_faer().and_then(|a| reg.b.to_faer().map(|b| (a, b)));
        let fitted = prior.map_err(|e| e.to_string()).and_then(|(a0, b0)| {
            stats
                .accumulator
                .without_affine()
                .and_then(|acc| acc.fit_toward(a0.as_ref(), b0.as_ref(), None, opts.prior_weight, &fit_opts))
                .map_err(|e| e.to_string())
        });
        let model = match fitted {
            Ok(m) => m,
            Err(e) => {
                line.why = format!("fit failed: {e}");
                report.push(line);
                continue;
            }
        };
        let (a, b) = (model.a(), model.b());
        let mut row: Vec<f64> = (0..a.ncols()).map(|j| a[(0, j)]).collect();
        row.extend((0..b.ncols()).map(|j| b[(0, j)]));
        row.push(0.0);
        if let Some(h) = held_out.region(region) {
            line.residual_before = force_residual_mse(h, &shipped_row(base, region));
            line.residual_after = force_residual_mse(h, &row);
        }
        match (line.residual_before, line.residual_after) {
            (Some(before), Some(after)) if after > before * (1.0 + opts.max_residual_increase) => {
                line.why = format!("held-out residual {after:.4e} worse than {before:.4e}");
                report.push(line);
                continue;
            }
            (None, _) | (_, None) => {
                line.why = "no held-out statistics for this region".into();
                report.push(line);
                continue;
            }
            _ => {}
        }
        let to = |m: &DMat, what: &'static str| {
            m.to_faer().map_err(|e| LearningError::Design { region, detail: format!("{what}: {e}") })
        };
        let weights = TrackingWeights {
            q: to(&reg.q, "Q")?,
            q_integral: to(&reg.q_integral, "Q_I")?,
            r: to(&reg.r, "R")?,
        };
        let c: Mat<f64> = to(&reg.c, "C")?;
        let gains = match design_tracking_lqr(
            a,
            b,
            c.as_ref(),
            &reg.z0,
            &reg.u0,
            &weights,
            &DareOptions::default(),
        ) {
            Ok(g) => g,
            Err(e) => {
                line.why = format!("LQR design failed: {e}");
                report.push(line);
                continue;
            }
        };
        let r = &mut set.regions[region];
        r.a = DMat::from_faer(a);
        r.b = DMat::from_faer(b);
        r.k = DMat::from_faer(gains.k.as_ref());
        r.k_r = DMat::from_faer(gains.k_r.as_ref());
        r.k_i = DMat::from_faer(gains.k_i.as_ref());
        if let Some(after) = line.residual_after {
            r.validation_rmse_n = after.sqrt();
        }
        line.updated = true;
        line.why = "refitted".into();
        report.push(line);
    }
    // A region whose re-solved closed loop is too close to the unit circle keeps its current model, like one
    // that is worse on held-out data; any other invalidity refuses the set.
    loop {
        match set.validate() {
            Err(crate::models::ModelSetError::Unstable { region, spectral_radius, limit })
                if report.get(region).is_some_and(|l| l.updated) =>
            {
                set.regions[region] = base.regions[region].clone();
                let line = &mut report[region];
                line.updated = false;
                line.why = format!(
                    "refitted closed loop not stable enough (spectral radius {spectral_radius:.6} >= {limit}): kept the current model"
                );
            }
            _ => break,
        }
    }
    if !report.iter().any(|r| r.updated) {
        return Ok(Refit { set: None, regions: report });
    }
    set.version = version;
    let updated: Vec<String> = report.iter().filter(|r| r.updated).map(|r| r.region.to_string()).collect();
    set.provenance = format!(
        "{}; fleet refit of v{} (regions {}; {} transitions)",
        base.provenance,
        base.version,
        updated.join(","),
        train.samples()
    );
    set.validate()?;
    Ok(Refit { set: Some(set), regions: report })
}

/// Small, exactly known model sets and data for tests of learning and rollout (here and in the coordinator).
#[doc(hidden)]
pub mod testing {
    use super::SwabLearning;
    use crate::control::{design_tracking_lqr, DareOptions, TrackingWeights};
    use crate::koopman::{LiftingSpec, ObservableSpec};
    use crate::linalg::DMat;
    use crate::models::{CellModelSet, RegionModel, SaKlqrSettings};
    use faer::Mat;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub const A_TRUE: [[f64; 2]; 2] = [[0.9, 0.05], [0.0, 0.8]];
    pub const B_TRUE: [f64; 2] = [0.5, 0.1];

    fn m(rows: usize, cols: usize, v: &[f64]) -> Mat<f64> {
        Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
    }

    /// A one-region set on the identity lifting of a 2-state system, with model (a, b) and its designed gains.
    pub fn set_with(a: [[f64; 2]; 2], b: [f64; 2]) -> CellModelSet {
        let (am, bm) = (m(2, 2, &[a[0][0], a[0][1], a[1][0], a[1][1]]), m(2, 1, &b));
        let c = m(1, 2, &[1.0, 0.0]);
        let weights = TrackingWeights {
            q: m(2, 2, &[10.0, 0.0, 0.0, 0.1]),
            q_integral: m(1, 1, &[1.0]),
            r: m(1, 1, &[1.0]),
        };
        let g = design_tracking_lqr(
            am.as_ref(),
            bm.as_ref(),
            c.as_ref(),
            &[0.0, 0.0],
            &[0.0],
            &weights,
            &DareOptions::default(),
        )
        .expect("design");
        test_set(
            LiftingSpec { state_dim: 2, scaler: None, observables: vec![ObservableSpec::Identity] },
            vec![RegionModel {
                centre: vec![5.0, 0.0],
                a: DMat::from_faer(am.as_ref()),
                b: DMat::from_faer(bm.as_ref()),
                c: DMat::from_faer(c.as_ref()),
                z0: vec![0.0, 0.0],
                u0: vec![0.0],
                q: DMat::from_faer(weights.q.as_ref()),
                q_integral: DMat::from_faer(weights.q_integral.as_ref()),
                r: DMat::from_faer(weights.r.as_ref()),
                k: DMat::from_faer(g.k.as_ref()),
                k_r: DMat::from_faer(g.k_r.as_ref()),
                k_i: DMat::from_faer(g.k_i.as_ref()),
                validation_rmse_n: 0.1,
                validation_r2: 0.9,
            }],
            vec![3.0, 0.05],
            1.0,
        )
    }

    /// A test set of `regions` on `lifting`: SA-KLQR scheduling on `scheduling_scale`, the input bounded to
    /// `+-u_bound` with no rate limit, 500 Hz, a linear 0-25 N FSR table.
    pub fn test_set(
        lifting: LiftingSpec,
        regions: Vec<RegionModel>,
        scheduling_scale: Vec<f64>,
        u_bound: f64,
    ) -> CellModelSet {
        CellModelSet {
            tool_type: "sponge-test".into(),
            version: 1,
            lifting,
            regions,
            settings: SaKlqrSettings {
                scheduling_scale,
                u_min: vec![-u_bound],
                u_max: vec![u_bound],
                du_max: vec![f64::INFINITY],
                beta_min: 0.02,
                beta_max: 0.3,
                switch_ramp_steps: 50,
                preview_horizon: 0,
            },
            control_period_s: 0.002,
            fsr_calibration: vec![(0.0, 0.0), (4095.0, 25.0)],
            provenance: "test".into(),
        }
    }

    /// Transitions of the system (a, b) under random inputs, with measurement noise `noise` on the next state.
    pub fn transitions(
        a: [[f64; 2]; 2],
        b: [f64; 2],
        n: usize,
        noise: f64,
        seed: u64,
    ) -> Vec<([f64; 2], f64, [f64; 2])> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut x = [0.0, 0.0];
        (0..n)
            .map(|_| {
                let u: f64 = rng.random_range(-1.0..1.0);
                let next = [
                    a[0][0] * x[0] + a[0][1] * x[1] + b[0] * u + noise * rng.random_range(-1.0..1.0),
                    a[1][0] * x[0] + a[1][1] * x[1] + b[1] * u + noise * rng.random_range(-1.0..1.0),
                ];
                let t = (x, u, next);
                x = next;
                t
            })
            .collect()
    }

    pub fn learn(set: &CellModelSet, data: &[([f64; 2], f64, [f64; 2])]) -> SwabLearning {
        let mut l = SwabLearning::new(set);
        for (x, u, xn) in data {
            l.push(set, 0, x, &[*u], xn).expect("push");
        }
        l
    }
}
