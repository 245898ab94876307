//! The model set a Koopman model bundle carries: everything a cell needs to run SA-KLQR for one tool type —
//! the lifting with its scaler, per-region centre, model (A, B, C), weights (Q, Q_I, R), operating point and
//! gains, the run-time limits and blending rule, the control period, the FSR calibration, validation
//! metrics and provenance. [`CellModelSet::validate`] checks dimensions, finiteness and the closed-loop
//! spectral radius of every region (recomputed from the shipped gains, not trusted); [`CellModelSet::build`]
//! turns a valid set into a ready controller. A cell does not move without a valid set.

use crate::control::{
    design_preview, design_tracking_lqr, DareOptions, LqrGains, PreviewDesign, SaKlqr, SaKlqrConfig,
    TrackingWeights, MAX_PREVIEW_HORIZON,
};
use crate::koopman::{Lifting, LiftingSpec};
use crate::linalg::DMat;
use faer::Mat;
use serde::{Deserialize, Serialize};

/// What is wrong with a model set.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelSetError {
    #[error("model set has no regions")]
    NoRegions,
    #[error("region {region}: {what} is {got}, expected {expected}")]
    Dimension { region: usize, what: &'static str, got: usize, expected: usize },
    #[error("region {region}: {what} is not finite")]
    NonFinite { region: usize, what: &'static str },
    #[error("region {region}: {what}: {detail}")]
    Matrix { region: usize, what: &'static str, detail: String },
    #[error(
        "region {region}: closed loop is not stable (spectral radius {spectral_radius:.6} >= {limit}); refusing the set"
    )]
    Unstable { region: usize, spectral_radius: f64, limit: f64 },
    #[error(
        "region {region}: shipped gains differ from the design for its model and weights by {difference:e}"
    )]
    GainsMismatch { region: usize, difference: f64 },
    #[error("lifting: {0}")]
    Lifting(String),
    #[error("control settings: {0}")]
    Control(String),
    #[error("fsr calibration: {0}")]
    Calibration(String),
    #[error("control period {0} s is not positive and finite")]
    Period(f64),
}

/// One operating region, as shipped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionModel {
    /// Centre in the scheduling space (F in N, theta in rad).
    pub centre: Vec<f64>,
    pub a: DMat,
    pub b: DMat,
    pub c: DMat,
    /// Operating point: lifted state and input.
    pub z0: Vec<f64>,
    pub u0: Vec<f64>,
    pub q: DMat,
    pub q_integral: DMat,
    pub r: DMat,
    /// Gains designed offline for this region (K, K_r, K_I).
    pub k: DMat,
    pub k_r: DMat,
    pub k_i: DMat,
    /// Held-out one-step force prediction of this region's model: RMSE (N) and R^2.
    pub validation_rmse_n: f64,
    pub validation_r2: f64,
}

/// Run-time limits and blending rule (serialisable mirror of [`SaKlqrConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SaKlqrSettings {
    pub scheduling_scale: Vec<f64>,
    pub u_min: Vec<f64>,
    pub u_max: Vec<f64>,
    /// Per-cycle input change limit; `+inf` (no limit) is written as JSON `null`, which JSON lacks a number for.
    #[serde(with = "unbounded")]
    pub du_max: Vec<f64>,
    pub beta_min: f64,
    pub beta_max: f64,
    pub switch_ramp_steps: u32,
    /// Constrained reference preview horizon in control periods (`control::preview`); 0 (the default, and
    /// what a set written before the preview existed reads as) runs the paper's static law.
    #[serde(default)]
    pub preview_horizon: usize,
}

/// Why a preview horizon cannot be used, if it cannot (0 is the static law; the limit is the QP's size).
pub fn preview_horizon_problem(horizon: usize) -> Option<String> {
    (horizon > MAX_PREVIEW_HORIZON).then(|| {
        format!(
            "preview_horizon {horizon} exceeds the largest supported, {MAX_PREVIEW_HORIZON} control periods"
        )
    })
}

/// Active-set iterations allowed per preview step: each factors at most an N x N block (N the horizon); a
/// warm-started step takes a few.
pub const PREVIEW_MAX_ITER: usize = 40;

/// `+inf` as JSON `null` (serde_json writes non-finite numbers as `null` and cannot read them back).
mod unbounded {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        let out: Vec<Option<f64>> = v.iter().map(|&x| (x != f64::INFINITY).then_some(x)).collect();
        out.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        let v: Vec<Option<f64>> = Vec::deserialize(d)?;
        Ok(v.into_iter().map(|x| x.unwrap_or(f64::INFINITY)).collect())
    }
}

/// The payload of a model bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellModelSet {
    /// The swab tool these models were identified for.
    pub tool_type: String,
    pub version: u64,
    pub lifting: LiftingSpec,
    pub regions: Vec<RegionModel>,
    pub settings: SaKlqrSettings,
    pub control_period_s: f64,
    /// FSR calibration table: (ADC counts, newtons), ADC strictly increasing.
    pub fsr_calibration: Vec<(f64, f64)>,
    /// Where the set came from (identification run, seeds, cells merged, ...).
    pub provenance: String,
}

/// Row 0 of a region's (A, B): the one-step prediction of the force, the first identity observable.
pub type ForcePredictor = (Vec<f64>, Vec<f64>);

/// Largest closed-loop spectral radius accepted.
pub const MAX_SPECTRAL_RADIUS: f64 = 0.9999;

fn mat(region: usize, what: &'static str, m: &DMat) -> Result<Mat<f64>, ModelSetError> {
    m.to_faer().map_err(|e| ModelSetError::Matrix { region, what, detail: e.to_string() })
}

/// Closed-loop spectral radius of region `region`'s shipped gains on the augmented model [z; xi]:
/// [A - B K, B K_I; -C, I], with xi' = xi + r - C z (eq. u_k with integral action).
fn closed_loop_radius(
    region: usize,
    a: &Mat<f64>,
    b: &Mat<f64>,
    c: &Mat<f64>,
    k: &Mat<f64>,
    k_i: &Mat<f64>,
) -> Result<f64, ModelSetError> {
    let (n, m, p) = (a.nrows(), b.ncols(), c.nrows());
    let na = n + p;
    let acl = Mat::from_fn(na, na, |row, col| {
        if row < n {
            if col < n {
                a[(row, col)] - (0..m).map(|j| b[(row, j)] * k[(j, col)]).sum::<f64>()
            } else {
                (0..m).map(|j| b[(row, j)] * k_i[(j, col - n)]).sum::<f64>()
            }
        } else if col < n {
            -c[(row - n, col)]
        } else if row == col {
            1.0
        } else {
            0.0
        }
    });
    crate::control::dare::spectral_radius(acl.as_ref()).map_err(|e| ModelSetError::Matrix {
        region,
        what: "closed loop",
        detail: e.to_string(),
    })
}

impl CellModelSet {
    /// Each region's closed-loop spectral radius with its shipped gains (what [`validate`](Self::validate)
    /// bounds by [`MAX_SPECTRAL_RADIUS`]); 1 - radius is the region's stability margin per control period.
    pub fn closed_loop_radii(&self) -> Result<Vec<f64>, ModelSetError> {
        self.regions
            .iter()
            .enumerate()
            .map(|(i, r)| {
                closed_loop_radius(
                    i,
                    &mat(i, "A", &r.a)?,
                    &mat(i, "B", &r.b)?,
                    &mat(i, "C", &r.c)?,
                    &mat(i, "K", &r.k)?,
                    &mat(i, "K_I", &r.k_i)?,
                )
            })
            .collect()
    }

    /// Checks the set and returns per-region gains designed from the shipped models (so the cell runs gains
    /// it verified, not gains it was told about). With a preview horizon, every region's preview QP must
    /// design too.
    pub fn validate(&self) -> Result<(Lifting, Vec<LqrGains>), ModelSetError> {
        self.validate_designs().map(|(lifting, gains, _)| (lifting, gains))
    }

    /// [`CellModelSet::validate`], keeping the preview designs (empty without a preview horizon).
    fn validate_designs(&self) -> Result<(Lifting, Vec<LqrGains>, Vec<PreviewDesign>), ModelSetError> {
        if !(self.control_period_s.is_finite() && self.control_period_s > 0.0) {
            return Err(ModelSetError::Period(self.control_period_s));
        }
        if let Some(problem) = preview_horizon_problem(self.settings.preview_horizon) {
            return Err(ModelSetError::Control(problem));
        }
        if self.regions.is_empty() {
            return Err(ModelSetError::NoRegions);
        }
        let lifting =
            Lifting::new(self.lifting.clone()).map_err(|e| ModelSetError::Lifting(e.to_string()))?;
        let n = lifting.dim();
        let s = self.settings.scheduling_scale.len();
        let mut gains = Vec::with_capacity(self.regions.len());
        for (i, reg) in self.regions.iter().enumerate() {
            let dim = |what, got, expected| {
                if got != expected {
                    Err(ModelSetError::Dimension { region: i, what, got, expected })
                } else {
                    Ok(())
                }
            };
            let (a, b, c) = (mat(i, "A", &reg.a)?, mat(i, "B", &reg.b)?, mat(i, "C", &reg.c)?);
            dim("A rows", a.nrows(), n)?;
            dim("A cols", a.ncols(), n)?;
            dim("B rows", b.nrows(), n)?;
            let m = b.ncols();
            dim("C cols", c.ncols(), n)?;
            let p = c.nrows();
            dim("centre", reg.centre.len(), s)?;
            dim("z0", reg.z0.len(), n)?;
            dim("u0", reg.u0.len(), m)?;
            for (what, v) in [("centre", &reg.centre), ("z0", &reg.z0), ("u0", &reg.u0)] {
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(ModelSetError::NonFinite { region: i, what });
                }
            }
            let weights = TrackingWeights {
                q: mat(i, "Q", &reg.q)?,
                q_integral: mat(i, "Q_I", &reg.q_integral)?,
                r: mat(i, "R", &reg.r)?,
            };
            let (k, k_r, k_i) = (mat(i, "K", &reg.k)?, mat(i, "K_r", &reg.k_r)?, mat(i, "K_I", &reg.k_i)?);
            dim("K rows", k.nrows(), m)?;
            dim("K cols", k.ncols(), n)?;
            dim("K_r cols", k_r.ncols(), p)?;
            dim("K_I cols", k_i.ncols(), p)?;
            let rho = closed_loop_radius(i, &a, &b, &c, &k, &k_i)?;
            if rho.is_nan() || rho >= MAX_SPECTRAL_RADIUS {
                return Err(ModelSetError::Unstable {
                    region: i,
                    spectral_radius: rho,
                    limit: MAX_SPECTRAL_RADIUS,
                });
            }
            let designed = design_tracking_lqr(
                a.as_ref(),
                b.as_ref(),
                c.as_ref(),
                &reg.z0,
                &reg.u0,
                &weights,
                &DareOptions::default(),
            )
            .map_err(|e| ModelSetError::Control(format!("region {i}: {e}")))?;
            let diff = (&designed.k - &k).norm_max().max((&designed.k_i - &k_i).norm_max());
            let scale = designed.k.norm_max().max(designed.k_i.norm_max()).max(1e-300);
            if diff > 1e-6 * scale {
                return Err(ModelSetError::GainsMismatch { region: i, difference: diff / scale });
            }
            gains.push(designed);
        }
        self.check_calibration()?;
        let designs =
            if self.settings.preview_horizon > 0 { self.preview_designs(&gains)? } else { Vec::new() };
        Ok((lifting, gains, designs))
    }

    fn check_calibration(&self) -> Result<(), ModelSetError> {
        let t = &self.fsr_calibration;
        if t.len() < 2 {
            return Err(ModelSetError::Calibration("needs at least two points".into()));
        }
        for (i, w) in t.windows(2).enumerate() {
            if !(w[0].0.is_finite() && w[0].1.is_finite() && w[1].0.is_finite() && w[1].1.is_finite()) {
                return Err(ModelSetError::Calibration(format!("point {i} is not finite")));
            }
            if w[1].0 <= w[0].0 || w[1].1 < w[0].1 {
                return Err(ModelSetError::Calibration(format!("points {i}-{} are not monotone", i + 1)));
            }
        }
        Ok(())
    }

    /// The SA-KLQR run-time configuration.
    pub fn saklqr_config(&self) -> SaKlqrConfig {
        let s = &self.settings;
        SaKlqrConfig {
            scheduling_scale: s.scheduling_scale.clone(),
            u_min: s.u_min.clone(),
            u_max: s.u_max.clone(),
            du_max: s.du_max.clone(),
            beta_min: s.beta_min,
            beta_max: s.beta_max,
            switch_ramp_steps: s.switch_ramp_steps,
            roll_input: Some(0),
            roll_axis: SaKlqrConfig::TOOL_Y,
        }
    }

    /// Validates and builds the controller, its lifting and each region's one-step force predictor
    /// (row 0 of A and B: the force is the first identity observable).
    pub fn build(&self) -> Result<(SaKlqr, Lifting, Vec<ForcePredictor>), ModelSetError> {
        let (lifting, gains, designs) = self.validate_designs()?;
        let centres: Vec<&[f64]> = self.regions.iter().map(|r| r.centre.as_slice()).collect();
        let mut ctrl = SaKlqr::from_gains(self.saklqr_config(), &centres, &gains)
            .map_err(|e| ModelSetError::Control(e.to_string()))?;
        if !designs.is_empty() {
            ctrl.set_preview(&designs, PREVIEW_MAX_ITER)
                .map_err(|e| ModelSetError::Control(e.to_string()))?;
        }
        let rows = self
            .regions
            .iter()
            .map(|r| {
                let a_row = r.a.data[..r.a.cols].to_vec();
                let b_row = r.b.data[..r.b.cols].to_vec();
                (a_row, b_row)
            })
            .collect();
        Ok((ctrl, lifting, rows))
    }
}

impl CellModelSet {
    /// Each region's constrained-preview QP for `settings.preview_horizon`, from its shipped model and
    /// weights and the gains [`CellModelSet::validate`] designed.
    fn preview_designs(&self, gains: &[LqrGains]) -> Result<Vec<PreviewDesign>, ModelSetError> {
        self.regions
            .iter()
            .zip(gains)
            .enumerate()
            .map(|(i, (reg, g))| {
                let weights = TrackingWeights {
                    q: mat(i, "Q", &reg.q)?,
                    q_integral: mat(i, "Q_I", &reg.q_integral)?,
                    r: mat(i, "R", &reg.r)?,
                };
                let (a, b, c) = (mat(i, "A", &reg.a)?, mat(i, "B", &reg.b)?, mat(i, "C", &reg.c)?);
                design_preview(a.as_ref(), b.as_ref(), c.as_ref(), &weights, g, self.settings.preview_horizon)
                    .map_err(|e| ModelSetError::Control(format!("region {i}: preview: {e}")))
            })
            .collect()
    }
}

impl crate::bundle::BundlePayload for CellModelSet {
    const PAYLOAD_TYPE: &'static str = "koopman-model-set/1";
    fn validate(&self) -> Result<(), String> {
        CellModelSet::validate(self).map(|_| ()).map_err(|e| e.to_string())
    }
}
