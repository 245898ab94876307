//! EDMD with control (Korda & Mezic 2018) from additive sufficient statistics, and the paper's
//! input-lifted form.
//!
//! With the regressor `w_k = [Psi(x_k); u_k / s_u; 1?]` (dimension `p = M + m (+1)`) and target
//! `z_{k+1} = Psi(x_{k+1})`, the accumulator keeps the paper's sums (eqs. koopman)
//! `G = sum w w^T` (p x p), `H = sum w z'^T` (p x M, the paper's `A_EDMD`), the output statistic
//! `S = sum z y^T` (M x ny) and the count `N`. All are plain sums, so accumulators of different cells merge by
//! addition. The fit solves `[A B d] = H^T G^+` (normal equations of least squares) with a truncated SVD
//! pseudo-inverse and optional Tikhonov term, and `C = S^T G_zz^+`.
//!
//! Departure from the paper: the sums are kept unnormalised (additivity) and divided by `N` only at fit
//! time, so that `tikhonov` is in the units of `G / N` and does not depend on how much data was merged.

use super::metrics::Predictor;
use super::observables::{Lifting, LiftingSpec};
use super::{check_finite, check_rows, row_count, KoopmanError};
use crate::linalg::DMat;
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use serde::{Deserialize, Serialize};

/// Samples lifted per block on the batch path: large enough for faer's matmul kernels, small enough
/// (513 x p doubles, ~170 kB at p = 41) to stay in L2 with the packed operands. Measured on the 2-core
/// machine (criterion `edmd_fit`): 512 beat 256, 1024 and 4096.
const BLOCK: usize = 512;

/// Parallelism of the block products: `Par::rayon(2)` measured no faster (41 x 41 x 512 products are too
/// small to split, and the machine is shared), so sequential.
const PAR: Par = Par::Seq;

/// What the output map `y = C z` reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum OutputKind {
    /// `y_k` is the current state `x_k` (the first `state_dim` coordinates of the lifting input).
    State,
    /// `y_k` is a measured output of `dim` coordinates supplied with each sample.
    Measured { dim: usize },
}

/// What an accumulator identifies; two accumulators merge only if their configs are equal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EdmdConfig {
    pub lifting: LiftingSpec,
    pub input_dim: usize,
    /// Adds a constant regressor, giving `z' = A z + B u + d` (the explicit affine term that replaces a
    /// constant observable).
    pub affine: bool,
    /// Per-input scale `s_u` (regressors use `u / s_u`, folded back into `B` at fit time); `None` = 1.
    pub input_scale: Option<Vec<f64>>,
    pub output: OutputKind,
}

impl EdmdConfig {
    /// Raw-state outputs, no affine term, unit input scale.
    pub fn new(lifting: LiftingSpec, input_dim: usize) -> Self {
        Self { lifting, input_dim, affine: false, input_scale: None, output: OutputKind::State }
    }
}

/// Options of the fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    /// Singular values of `G / N` below `rel_tol * sigma_max` are treated as zero (the numerical rank).
    pub rel_tol: f64,
    /// Tikhonov term `lambda`: solves with `(G / N + lambda I)` on the retained spectrum (ridge regression).
    pub tikhonov: f64,
    /// Without regularisation, a condition number of `G / N` above this is an error.
    pub max_condition: f64,
    /// Without regularisation, accept a rank-deficient `G` and use the truncated pseudo-inverse (the paper's
    /// `G^+`) instead of failing.
    pub allow_rank_deficient: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        // cond(G) is cond(data)^2: 1e12 still leaves ~4 significant digits in double precision.
        Self { rel_tol: 1e-12, tikhonov: 0.0, max_condition: 1e12, allow_rank_deficient: false }
    }
}

impl FitOptions {
    fn validate(&self) -> Result<(), KoopmanError> {
        if !(self.rel_tol.is_finite() && self.rel_tol > 0.0 && self.rel_tol < 1.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "rel_tol",
                reason: format!("{} is not in (0, 1)", self.rel_tol),
            });
        }
        if !(self.tikhonov.is_finite() && self.tikhonov >= 0.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "tikhonov",
                reason: format!("{} is not a non-negative finite number", self.tikhonov),
            });
        }
        if self.max_condition.is_nan() || self.max_condition <= 1.0 {
            return Err(KoopmanError::InvalidParameter {
                name: "max_condition",
                reason: format!("{} is not above 1", self.max_condition),
            });
        }
        Ok(())
    }
}

/// What the fit saw: the spectrum of `G / N` and the rank it used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Regression dimension `p`.
    pub dim: usize,
    /// Singular values above `rel_tol * sigma_max`.
    pub rank: usize,
    /// Singular values of `G / N`, nonincreasing.
    pub singular_values: Vec<f64>,
    /// `sigma_max / sigma_min` of `G / N`; `None` when `sigma_min` is exactly zero.
    pub condition: Option<f64>,
    pub samples: u64,
    pub rel_tol: f64,
    pub tikhonov: f64,
}

/// The spectrum of a symmetric PSD matrix and `X = (M + lambda I)^+ R` on its retained part.
pub(crate) fn regularised_solve(
    m: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    rel_tol: f64,
    tikhonov: f64,
) -> Result<(Mat<f64>, Vec<f64>, usize), KoopmanError> {
    let svd = m.thin_svd().map_err(|_| KoopmanError::SvdFailed { what: "Gram matrix" })?;
    let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
    let smax = s.first().copied().unwrap_or(0.0);
    let tol = rel_tol * smax;
    let rank = s.iter().filter(|v| **v > tol).count();
    // X = V diag(1 / (s + lambda)) U^T R over the retained singular triplets.
    let (u, v) = (svd.U().subcols(0, rank), svd.V().subcols(0, rank));
    let mut utr = Mat::<f64>::zeros(rank, rhs.ncols());
    matmul(utr.as_mut(), Accum::Replace, u.transpose(), rhs, 1.0, Par::Seq);
    for i in 0..rank {
        let d = 1.0 / (s[i] + tikhonov);
        for j in 0..rhs.ncols() {
            utr[(i, j)] *= d;
        }
    }
    let mut x = Mat::<f64>::zeros(m.ncols(), rhs.ncols());
    matmul(x.as_mut(), Accum::Replace, v, utr.as_ref(), 1.0, Par::Seq);
    Ok((x, s, rank))
}

/// The batch path's buffers, one sample per *row* so that every observable is a contiguous column that
/// [`Lifting::lift_rows_into`] fills in a vectorised loop.
#[derive(Debug, Clone)]
struct Workspace {
    /// Transposed regressors `W^T` ((BLOCK + 1) x p): columns `0..M` the lifted states, then the scaled
    /// inputs, then the affine column of ones (written once). On a trajectory, rows `0..b` are the
    /// regressors and rows `1..=b` of the first `M` columns the targets, so every state is lifted once.
    wt: Mat<f64>,
    /// Lifted targets of a pair block (BLOCK x M).
    t: Mat<f64>,
    /// Outputs of one block (BLOCK x ny), when they are not the identity columns of `wt`.
    y: Mat<f64>,
    /// Standardised states of one block, for the lifting.
    scaled: Vec<f64>,
}

impl Workspace {
    fn new(p: usize, big_m: usize, ny: usize, n: usize, affine: bool) -> Self {
        let mut wt = Mat::zeros(BLOCK + 1, p);
        if affine {
            wt.col_mut(p - 1).fill(1.0);
        }
        Self { wt, t: Mat::zeros(BLOCK, big_m), y: Mat::zeros(BLOCK, ny), scaled: vec![0.0; (BLOCK + 1) * n] }
    }
}

/// `(G / N, H / N, S / N)`.
type Normalised = (Mat<f64>, Mat<f64>, Mat<f64>);

/// The additive sufficient statistics of EDMD with control.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "AccumulatorWire", into = "AccumulatorWire")]
pub struct EdmdAccumulator {
    config: EdmdConfig,
    lifting: Lifting,
    inv_scale: Vec<f64>,
    g: Mat<f64>,
    h: Mat<f64>,
    zy: Mat<f64>,
    count: u64,
    ws: Workspace,
}

/// The plain JSON form of an accumulator (what cells ship to the coordinator).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct AccumulatorWire {
    config: EdmdConfig,
    count: u64,
    g: DMat,
    h: DMat,
    zy: DMat,
}

impl From<EdmdAccumulator> for AccumulatorWire {
    fn from(a: EdmdAccumulator) -> Self {
        Self {
            count: a.count,
            g: DMat::from_faer(a.g.as_ref()),
            h: DMat::from_faer(a.h.as_ref()),
            zy: DMat::from_faer(a.zy.as_ref()),
            config: a.config,
        }
    }
}

impl TryFrom<AccumulatorWire> for EdmdAccumulator {
    type Error = KoopmanError;
    fn try_from(w: AccumulatorWire) -> Result<Self, KoopmanError> {
        let mut acc = EdmdAccumulator::new(w.config)?;
        let load = |what: &'static str, d: &DMat, target: &Mat<f64>| -> Result<Mat<f64>, KoopmanError> {
            if d.rows != target.nrows() || d.cols != target.ncols() {
                return Err(KoopmanError::DimensionMismatch {
                    what,
                    expected: target.nrows() * target.ncols(),
                    got: d.rows * d.cols,
                });
            }
            d.to_faer().map_err(|source| KoopmanError::Matrix { what, source })
        };
        acc.g = load("accumulator G", &w.g, &acc.g)?;
        acc.h = load("accumulator H", &w.h, &acc.h)?;
        acc.zy = load("accumulator S", &w.zy, &acc.zy)?;
        acc.count = w.count;
        Ok(acc)
    }
}

impl EdmdAccumulator {
    /// An empty accumulator; allocates its block workspaces once.
    pub fn new(config: EdmdConfig) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(config.lifting.clone())?;
        let m = config.input_dim;
        let inv_scale = match &config.input_scale {
            None => vec![1.0; m],
            Some(s) => {
                if s.len() != m {
                    return Err(KoopmanError::DimensionMismatch {
                        what: "input scale",
                        expected: m,
                        got: s.len(),
                    });
                }
                if let Some(i) = s.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
                    return Err(KoopmanError::InvalidParameter {
                        name: "input_scale",
                        reason: format!("entry {i} = {} is not positive and finite", s[i]),
                    });
                }
                s.iter().map(|v| 1.0 / v).collect()
            }
        };
        let ny = match config.output {
            OutputKind::State => lifting.state_dim(),
            OutputKind::Measured { dim } => {
                if dim == 0 {
                    return Err(KoopmanError::InvalidParameter {
                        name: "output dim",
                        reason: "a measured output needs at least one coordinate".into(),
                    });
                }
                dim
            }
        };
        let big_m = lifting.dim();
        let p = big_m + m + usize::from(config.affine);
        Ok(Self {
            ws: Workspace::new(p, big_m, ny, lifting.state_dim(), config.affine),
            g: Mat::zeros(p, p),
            h: Mat::zeros(p, big_m),
            zy: Mat::zeros(big_m, ny),
            count: 0,
            inv_scale,
            lifting,
            config,
        })
    }

    pub fn config(&self) -> &EdmdConfig {
        &self.config
    }
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }
    /// Number of samples (transitions) accumulated.
    pub fn count(&self) -> u64 {
        self.count
    }
    /// Regression dimension `p = M + m (+1)`.
    pub fn regression_dim(&self) -> usize {
        self.g.nrows()
    }

    /// The same transitions without the affine regressor: the exact sums of `z' = A z + B u` (the affine
    /// row and column of `G` and the affine row of `H` dropped). Used where a model is run without its
    /// affine term (a cell's one-step predictor and LQR use `A` and `B` only), so that `A` and `B` are
    /// the best predictor on their own rather than a split with `d`.
    pub fn without_affine(&self) -> Result<EdmdAccumulator, KoopmanError> {
        if !self.config.affine {
            return Ok(self.clone());
        }
        let config = EdmdConfig { affine: false, ..self.config.clone() };
        let mut out = EdmdAccumulator::new(config)?;
        let p = out.regression_dim();
        out.g = self.g.as_ref().submatrix(0, 0, p, p).to_owned();
        out.h = self.h.as_ref().subrows(0, p).to_owned();
        out.zy = self.zy.clone();
        out.count = self.count;
        Ok(out)
    }
    pub fn output_dim(&self) -> usize {
        self.zy.ncols()
    }
    /// `G = sum w w^T` (unnormalised).
    pub fn gram(&self) -> MatRef<'_, f64> {
        self.g.as_ref()
    }
    /// `H = sum w z'^T` (unnormalised; the paper's `A_EDMD` times `N`).
    pub fn cross(&self) -> MatRef<'_, f64> {
        self.h.as_ref()
    }
    /// `S = sum z y^T` (unnormalised).
    pub fn output_cross(&self) -> MatRef<'_, f64> {
        self.zy.as_ref()
    }

    fn check_output(&self, y: Option<&[f64]>, rows: usize) -> Result<(), KoopmanError> {
        match (&self.config.output, y) {
            (OutputKind::State, None) => Ok(()),
            (OutputKind::State, Some(_)) => Err(KoopmanError::InvalidParameter {
                name: "outputs",
                reason: "this accumulator reads outputs from the state; pass no measured outputs".into(),
            }),
            (OutputKind::Measured { dim }, Some(y)) => {
                check_rows("outputs", y, *dim, rows)?;
                check_finite("outputs", y, *dim)
            }
            (OutputKind::Measured { .. }, None) => Err(KoopmanError::InvalidParameter {
                name: "outputs",
                reason: "this accumulator fits a measured output; pass one output row per sample".into(),
            }),
        }
    }

    /// Writes the scaled inputs of `b` samples (`u`: `b` rows of `m`) into columns `M..M + m` of `wt`.
    fn write_inputs(wt: &mut Mat<f64>, inv_scale: &[f64], big_m: usize, u: &[f64], b: usize) {
        let m = inv_scale.len();
        for (j, s) in inv_scale.iter().enumerate() {
            let c = &mut wt.col_as_slice_mut(big_m + j)[..b];
            for (v, ur) in c.iter_mut().zip(u.chunks_exact(m)) {
                *v = ur[j] * s;
            }
        }
    }

    /// The outputs of rows `0..b` of `wt`: the identity columns for state outputs when the lifting has an
    /// identity block (the same bits as copying the states), else copied into `y` (rows of `ny`, or the
    /// first `n` coordinates of the lifting input rows `x`).
    fn outputs<'a>(
        wt: &'a Mat<f64>,
        ybuf: &'a mut Mat<f64>,
        identity: Option<usize>,
        y: Option<&[f64]>,
        x: &[f64],
        nin: usize,
        b: usize,
    ) -> MatRef<'a, f64> {
        let ny = ybuf.ncols();
        match (y, identity) {
            (None, Some(off)) => wt.as_ref().submatrix(0, off, b, ny),
            _ => {
                for i in 0..ny {
                    let c = &mut ybuf.col_as_slice_mut(i)[..b];
                    match y {
                        Some(y) => c.iter_mut().zip(y.chunks_exact(ny)).for_each(|(v, r)| *v = r[i]),
                        None => c.iter_mut().zip(x.chunks_exact(nin)).for_each(|(v, r)| *v = r[i]),
                    }
                }
                ybuf.as_ref().subrows(0, b)
            }
        }
    }

    /// Copies the accumulated lower triangle of `G` to its upper triangle.
    fn mirror_gram(&mut self) {
        let p = self.g.nrows();
        for j in 0..p {
            for i in j + 1..p {
                self.g[(j, i)] = self.g[(i, j)];
            }
        }
    }

    /// Adds one transition `(x_k, u_k) -> x_{k+1}` (and `y_k` for a measured output), by rank-one updates.
    pub fn push(
        &mut self,
        x: &[f64],
        u: &[f64],
        x_next: &[f64],
        y: Option<&[f64]>,
    ) -> Result<(), KoopmanError> {
        self.push_batch(x, u, x_next, y)
    }

    /// Adds a batch of transitions given as row-major arrays of equal row count (`x`, `x_next`: rows of the
    /// lifting input; `u`: rows of `input_dim`; `y`: rows of the measured output). Validated as a whole
    /// before anything is added, so an error leaves the accumulator unchanged.
    pub fn push_batch(
        &mut self,
        x: &[f64],
        u: &[f64],
        x_next: &[f64],
        y: Option<&[f64]>,
    ) -> Result<(), KoopmanError> {
        let nin = self.lifting.input_dim();
        let rows = row_count("states", x, nin)?;
        check_rows("next states", x_next, nin, rows)?;
        check_rows("inputs", u, self.config.input_dim, rows)?;
        check_finite("states", x, nin)?;
        check_finite("next states", x_next, nin)?;
        check_finite("inputs", u, self.config.input_dim)?;
        self.check_output(y, rows)?;
        let (m, ny, big_m) = (self.config.input_dim, self.output_dim(), self.lifting.dim());
        let identity = self.lifting.identity_offset();
        let mut start = 0;
        while start < rows {
            let b = (rows - start).min(BLOCK);
            let (xs, xn) = (&x[start * nin..(start + b) * nin], &x_next[start * nin..(start + b) * nin]);
            let ws = &mut self.ws;
            self.lifting.lift_rows_into(xs, ws.wt.as_mut().submatrix_mut(0, 0, b, big_m), &mut ws.scaled);
            self.lifting.lift_rows_into(xn, ws.t.as_mut().subrows_mut(0, b), &mut ws.scaled);
            Self::write_inputs(&mut ws.wt, &self.inv_scale, big_m, &u[start * m..(start + b) * m], b);
            let ys = y.map(|y| &y[start * ny..(start + b) * ny]);
            let yt = Self::outputs(&ws.wt, &mut ws.y, identity, ys, xs, nin, b);
            let wt = ws.wt.as_ref().subrows(0, b);
            accumulate(&mut self.g, &mut self.h, &mut self.zy, wt, ws.t.as_ref().subrows(0, b), yt, big_m);
            start += b;
        }
        self.mirror_gram();
        self.count += rows as u64;
        Ok(())
    }

    /// Adds a trajectory: `x` has `T` rows of the lifting input, `u` has `T - 1` rows (`u_k` drives
    /// `x_k -> x_{k+1}`), and a measured output `y` has `T` rows, of which the first `T - 1` (those with a
    /// successor) are used. Each state is lifted once. Validated whole before anything is added.
    pub fn push_trajectory(&mut self, x: &[f64], u: &[f64], y: Option<&[f64]>) -> Result<(), KoopmanError> {
        let nin = self.lifting.input_dim();
        let t_len = row_count("trajectory states", x, nin)?;
        if t_len < 2 {
            return Err(KoopmanError::TooFewSamples { samples: t_len as u64, needed: 2 });
        }
        let pairs = t_len - 1;
        check_rows("trajectory inputs", u, self.config.input_dim, pairs)?;
        check_finite("trajectory states", x, nin)?;
        check_finite("trajectory inputs", u, self.config.input_dim)?;
        self.check_output(y, t_len)?;
        let (m, ny, big_m) = (self.config.input_dim, self.output_dim(), self.lifting.dim());
        let identity = self.lifting.identity_offset();
        let mut start = 0;
        while start < pairs {
            let b = (pairs - start).min(BLOCK);
            // States start..=start + b: rows 0..b are regressors, rows 1..=b their successors' lifts.
            let xs = &x[start * nin..(start + b + 1) * nin];
            let ws = &mut self.ws;
            self.lifting.lift_rows_into(xs, ws.wt.as_mut().submatrix_mut(0, 0, b + 1, big_m), &mut ws.scaled);
            Self::write_inputs(&mut ws.wt, &self.inv_scale, big_m, &u[start * m..(start + b) * m], b);
            let ys = y.map(|y| &y[start * ny..(start + b) * ny]);
            let yt = Self::outputs(&ws.wt, &mut ws.y, identity, ys, &xs[..b * nin], nin, b);
            let wt = ws.wt.as_ref().subrows(0, b);
            let tt = ws.wt.as_ref().submatrix(1, 0, b, big_m);
            accumulate(&mut self.g, &mut self.h, &mut self.zy, wt, tt, yt, big_m);
            start += b;
        }
        self.mirror_gram();
        self.count += pairs as u64;
        Ok(())
    }

    /// Adds another source's statistics (fleet learning); the configs must be equal.
    pub fn merge(&mut self, other: &EdmdAccumulator) -> Result<(), KoopmanError> {
        if self.config != other.config {
            let reason = if self.config.lifting != other.config.lifting {
                "the liftings differ (observables, centres or scaling)".to_string()
            } else {
                format!(
                    "the configs differ (inputs {} vs {}, affine {} vs {}, input scale or output kind)",
                    self.config.input_dim, other.config.input_dim, self.config.affine, other.config.affine
                )
            };
            return Err(KoopmanError::IncompatibleMerge { reason });
        }
        self.g += &other.g;
        self.h += &other.h;
        self.zy += &other.zy;
        self.count += other.count;
        Ok(())
    }

    /// The normalised statistics `(G / N, H / N, S / N)` after the sample-count check.
    fn normalised(&self, opts: &FitOptions) -> Result<Normalised, KoopmanError> {
        opts.validate()?;
        let p = self.regression_dim();
        if self.count == 0 || (opts.tikhonov == 0.0 && self.count < p as u64) {
            return Err(KoopmanError::TooFewSamples { samples: self.count, needed: p });
        }
        let inv = 1.0 / self.count as f64;
        Ok((&self.g * faer::Scale(inv), &self.h * faer::Scale(inv), &self.zy * faer::Scale(inv)))
    }

    /// Solves `Theta^T = (G/N)^+ (H/N)` under `opts`: returns `Theta` (M x p) and the report.
    pub(crate) fn solve_theta(&self, opts: &FitOptions) -> Result<(Mat<f64>, FitReport), KoopmanError> {
        let (gn, hn, _) = self.normalised(opts)?;
        let (x, s, rank) = regularised_solve(gn.as_ref(), hn.as_ref(), opts.rel_tol, opts.tikhonov)?;
        let report = self.report(s, rank, opts);
        if opts.tikhonov == 0.0 {
            if rank < report.dim && !opts.allow_rank_deficient {
                return Err(KoopmanError::SingularGram { rank, dim: report.dim, rel_tol: opts.rel_tol });
            }
            let cond = report.condition.unwrap_or(f64::INFINITY);
            if rank == report.dim && cond > opts.max_condition && !opts.allow_rank_deficient {
                return Err(KoopmanError::IllConditioned { condition: cond, max: opts.max_condition });
            }
        }
        Ok((x.transpose().to_owned(), report))
    }

    fn report(&self, s: Vec<f64>, rank: usize, opts: &FitOptions) -> FitReport {
        let smin = s.last().copied().unwrap_or(0.0);
        let condition = if smin > 0.0 { Some(s[0] / smin) } else { None };
        FitReport {
            dim: self.regression_dim(),
            rank,
            singular_values: s,
            condition,
            samples: self.count,
            rel_tol: opts.rel_tol,
            tikhonov: opts.tikhonov,
        }
    }

    /// `C = S^T G_zz^+`, the least-squares output map (exactly `[I 0]` when the identity block is first and
    /// the outputs are states).
    pub(crate) fn solve_output(&self, opts: &FitOptions) -> Result<Mat<f64>, KoopmanError> {
        let (gn, _, sn) = self.normalised(opts)?;
        let big_m = self.lifting.dim();
        let gzz = gn.as_ref().submatrix(0, 0, big_m, big_m);
        let (ct, _, _) = regularised_solve(gzz, sn.as_ref(), opts.rel_tol, opts.tikhonov)?;
        Ok(ct.transpose().to_owned())
    }

    /// Builds a model from a solved `Theta = [A B_s d]`, folding the input scale back into `B`.
    pub(crate) fn model_from_theta(
        &self,
        theta: MatRef<'_, f64>,
        c: Mat<f64>,
        report: FitReport,
    ) -> KoopmanModel {
        let (big_m, m) = (self.lifting.dim(), self.config.input_dim);
        let a = theta.subcols(0, big_m).to_owned();
        let b = Mat::from_fn(big_m, m, |i, j| theta[(i, big_m + j)] * self.inv_scale[j]);
        let d = self.config.affine.then(|| (0..big_m).map(|i| theta[(i, big_m + m)]).collect());
        KoopmanModel { lifting: self.lifting.clone(), a, b, c, d, report }
    }

    /// Fits `z' = A z + B u (+ d)`, `y = C z` (Korda & Mezic 2018; the paper's eq. koopman `G^+ A_EDMD`).
    pub fn fit(&self, opts: &FitOptions) -> Result<KoopmanModel, KoopmanError> {
        let (theta, report) = self.solve_theta(opts)?;
        let c = self.solve_output(opts)?;
        Ok(self.model_from_theta(theta.as_ref(), c, report))
    }

    /// Fits `z' = A z + B u (+ d)` shrunk toward a prior model `(a0, b0, d0)` (standardised ridge regression
    /// centred on the prior; Hoerl & Kennard 1970): `Theta` minimises
    /// `sum ||z' - Theta w||^2 / N + kappa ||(Theta - Theta_0) D||_F^2`, with `D = diag(sqrt(G_ii / N))` the
    /// regressors' RMS values, so `kappa` is in units of the standardised Gram (its diagonal is 1) and means
    /// the same for every regressor whatever its physical scale. Closed form:
    /// `Theta^T = Theta_0^T + D^-1 (G_s + kappa I)^-1 D^-1 (H / N - (G / N) Theta_0^T)`, `G_s = D^-1 (G/N) D^-1`.
    ///
    /// Directions the data excite well (standardised eigenvalue >> kappa) follow the data; poorly excited
    /// ones (a closed-loop input that is nearly a function of the state, say) stay at the prior instead of
    /// being fitted to noise. `kappa = 0` is the plain least-squares fit (on the retained spectrum).
    /// `b0` is in physical input units (the accumulator's input scale is folded in); `d0` is required when
    /// the accumulator is affine. `C` is fitted as in [`EdmdAccumulator::fit`].
    pub fn fit_toward(
        &self,
        a0: MatRef<'_, f64>,
        b0: MatRef<'_, f64>,
        d0: Option<&[f64]>,
        kappa: f64,
        opts: &FitOptions,
    ) -> Result<KoopmanModel, KoopmanError> {
        if !(kappa.is_finite() && kappa >= 0.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "kappa",
                reason: format!("{kappa} must be finite and non-negative"),
            });
        }
        let (big_m, m, p) = (self.lifting.dim(), self.config.input_dim, self.regression_dim());
        let shape_ok = a0.nrows() == big_m
            && a0.ncols() == big_m
            && b0.nrows() == big_m
            && b0.ncols() == m
            && (self.config.affine == d0.is_some())
            && d0.is_none_or(|d| d.len() == big_m);
        if !shape_ok {
            return Err(KoopmanError::DimensionMismatch {
                what: "prior model (A M x M, B M x m, d M when affine)",
                expected: big_m,
                got: a0.nrows(),
            });
        }
        // Theta_0^T (p x M) in the accumulator's coordinates: B_s = B / inv_scale.
        let theta0t = Mat::from_fn(p, big_m, |j, i| {
            if j < big_m {
                a0[(i, j)]
            } else if j < big_m + m {
                b0[(i, j - big_m)] / self.inv_scale[j - big_m]
            } else {
                d0.map_or(0.0, |d| d[i])
            }
        });
        if (0..p).any(|j| (0..big_m).any(|i| !theta0t[(j, i)].is_finite())) {
            return Err(KoopmanError::InvalidParameter {
                name: "prior model",
                reason: "non-finite entry".into(),
            });
        }
        // A positive pull regularises the solve, so fewer samples than regressors are acceptable then (as
        // for a Tikhonov fit); `opts.tikhonov` is added to kappa, on the standardised Gram.
        let ridge = FitOptions { tikhonov: kappa + opts.tikhonov, ..*opts };
        let (gn, hn, _) = self.normalised(&ridge)?;
        let dinv: Vec<f64> = (0..p)
            .map(|i| {
                let d = gn[(i, i)].sqrt();
                if d > 0.0 {
                    1.0 / d
                } else {
                    1.0
                }
            })
            .collect();
        let gs = Mat::from_fn(p, p, |i, j| dinv[i] * gn[(i, j)] * dinv[j]);
        let resid = &hn - &gn * &theta0t;
        let rs = Mat::from_fn(p, big_m, |i, j| dinv[i] * resid[(i, j)]);
        let (xs, s, rank) = regularised_solve(gs.as_ref(), rs.as_ref(), opts.rel_tol, ridge.tikhonov)?;
        let thetat = Mat::from_fn(p, big_m, |i, j| theta0t[(i, j)] + dinv[i] * xs[(i, j)]);
        let report = self.report(s, rank, &ridge);
        let c = self.solve_output(opts)?;
        Ok(self.model_from_theta(thetat.transpose(), c, report))
    }
}

/// `G += W W^T` (lower triangle only: `G` is symmetric, the caller mirrors it), `H += W T^T`,
/// `S += Z Y^T` over one block, from the transposed blocks `W^T` (b x p), `T^T` (b x M), `Y^T` (b x ny).
fn accumulate(
    g: &mut Mat<f64>,
    h: &mut Mat<f64>,
    zy: &mut Mat<f64>,
    wt: MatRef<'_, f64>,
    tt: MatRef<'_, f64>,
    yt: MatRef<'_, f64>,
    big_m: usize,
) {
    let lower: MatMut<'_, f64> = g.as_mut();
    triangular::matmul(
        lower,
        BlockStructure::TriangularLower,
        Accum::Add,
        wt.transpose(),
        BlockStructure::Rectangular,
        wt,
        BlockStructure::Rectangular,
        1.0,
        PAR,
    );
    matmul(h.as_mut(), Accum::Add, wt.transpose(), tt, 1.0, PAR);
    matmul(zy.as_mut(), Accum::Add, wt.subcols(0, big_m).transpose(), yt, 1.0, PAR);
}

/// A lifted linear model `z' = A z + B u (+ d)`, `y = C z`, `z = Psi(x)`; serialises with its lifting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ModelWire", into = "ModelWire")]
pub struct KoopmanModel {
    lifting: Lifting,
    a: Mat<f64>,
    b: Mat<f64>,
    c: Mat<f64>,
    d: Option<Vec<f64>>,
    report: FitReport,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ModelWire {
    lifting: LiftingSpec,
    a: DMat,
    b: DMat,
    c: DMat,
    d: Option<Vec<f64>>,
    report: FitReport,
}

impl From<KoopmanModel> for ModelWire {
    fn from(m: KoopmanModel) -> Self {
        Self {
            a: DMat::from_faer(m.a.as_ref()),
            b: DMat::from_faer(m.b.as_ref()),
            c: DMat::from_faer(m.c.as_ref()),
            lifting: m.lifting.into(),
            d: m.d,
            report: m.report,
        }
    }
}

impl TryFrom<ModelWire> for KoopmanModel {
    type Error = KoopmanError;
    fn try_from(w: ModelWire) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(w.lifting)?;
        let big_m = lifting.dim();
        let conv = |what: &'static str, d: &DMat| {
            d.to_faer().map_err(|source| KoopmanError::Matrix { what, source })
        };
        let (a, b, c) = (conv("A", &w.a)?, conv("B", &w.b)?, conv("C", &w.c)?);
        for (what, got) in
            [("A rows", a.nrows()), ("A cols", a.ncols()), ("B rows", b.nrows()), ("C cols", c.ncols())]
        {
            if got != big_m {
                return Err(KoopmanError::DimensionMismatch { what, expected: big_m, got });
            }
        }
        if let Some(d) = &w.d {
            if d.len() != big_m {
                return Err(KoopmanError::DimensionMismatch {
                    what: "affine term",
                    expected: big_m,
                    got: d.len(),
                });
            }
            check_finite("affine term", d, big_m)?;
        }
        Ok(Self { lifting, a, b, c, d: w.d, report: w.report })
    }
}

impl KoopmanModel {
    /// Builds a model from given matrices (e.g. a hand-made or externally fitted one), checking shapes.
    pub fn from_parts(
        lifting: Lifting,
        a: Mat<f64>,
        b: Mat<f64>,
        c: Mat<f64>,
        d: Option<Vec<f64>>,
        report: FitReport,
    ) -> Result<Self, KoopmanError> {
        ModelWire {
            lifting: lifting.into(),
            a: DMat::from_faer(a.as_ref()),
            b: DMat::from_faer(b.as_ref()),
            c: DMat::from_faer(c.as_ref()),
            d,
            report,
        }
        .try_into()
    }

    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    pub fn b(&self) -> MatRef<'_, f64> {
        self.b.as_ref()
    }
    pub fn c(&self) -> MatRef<'_, f64> {
        self.c.as_ref()
    }
    /// The affine term `d`, if the model has one.
    pub fn affine(&self) -> Option<&[f64]> {
        self.d.as_deref()
    }
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }
    pub fn report(&self) -> &FitReport {
        &self.report
    }
    pub fn lifted_dim(&self) -> usize {
        self.a.nrows()
    }
    pub fn input_dim(&self) -> usize {
        self.b.ncols()
    }
    pub fn output_dim(&self) -> usize {
        self.c.nrows()
    }

    /// `z_next = A z + B u (+ d)`, allocation-free.
    pub fn step_lifted_into(&self, z: &[f64], u: &[f64], z_next: &mut [f64]) -> Result<(), KoopmanError> {
        let (big_m, m) = (self.lifted_dim(), self.input_dim());
        if z.len() != big_m || z_next.len() != big_m {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifted state",
                expected: big_m,
                got: if z.len() != big_m { z.len() } else { z_next.len() },
            });
        }
        if u.len() != m {
            return Err(KoopmanError::DimensionMismatch { what: "input", expected: m, got: u.len() });
        }
        match &self.d {
            Some(d) => z_next.copy_from_slice(d),
            None => z_next.fill(0.0),
        }
        for (j, zj) in z.iter().enumerate() {
            for (i, zn) in z_next.iter_mut().enumerate() {
                *zn += self.a[(i, j)] * zj;
            }
        }
        for (j, uj) in u.iter().enumerate() {
            for (i, zn) in z_next.iter_mut().enumerate() {
                *zn += self.b[(i, j)] * uj;
            }
        }
        Ok(())
    }

    /// `y = C z`, allocation-free.
    pub fn output_into(&self, z: &[f64], y: &mut [f64]) -> Result<(), KoopmanError> {
        if z.len() != self.lifted_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifted state",
                expected: self.lifted_dim(),
                got: z.len(),
            });
        }
        if y.len() != self.output_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "output",
                expected: self.output_dim(),
                got: y.len(),
            });
        }
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = z.iter().enumerate().map(|(j, zj)| self.c[(i, j)] * zj).sum();
        }
        Ok(())
    }

    /// One-step prediction `y_{k+1} = C (A Psi(x_k) + B u_k + d)`.
    pub fn predict(&self, x: &[f64], u: &[f64]) -> Result<Vec<f64>, KoopmanError> {
        self.predict_n(x, u)
    }

    /// n-step prediction from `x_0` under the inputs `us` (rows of `input_dim`, one per step): returns the
    /// outputs `y_1..y_n`, row-major. The rollout stays in the lifted space (no re-lifting), which is what the
    /// linear model promises and what an LQR acting on it assumes.
    pub fn predict_n(&self, x0: &[f64], us: &[f64]) -> Result<Vec<f64>, KoopmanError> {
        let m = self.input_dim();
        let steps = if m == 0 { 1 } else { row_count("inputs", us, m)? };
        check_finite("inputs", us, m.max(1))?;
        let mut out = vec![0.0; steps * self.output_dim()];
        self.rollout_into(x0, us, steps, &mut out)?;
        Ok(out)
    }

    fn rollout_into(
        &self,
        x0: &[f64],
        us: &[f64],
        steps: usize,
        out: &mut [f64],
    ) -> Result<(), KoopmanError> {
        let (big_m, m, ny) = (self.lifted_dim(), self.input_dim(), self.output_dim());
        check_rollout(us, m, out, ny, steps)?;
        let mut z = vec![0.0; big_m];
        let mut zn = vec![0.0; big_m];
        self.lifting.lift_checked(x0, &mut z)?;
        for k in 0..steps {
            self.step_lifted_into(&z, &us[k * m..(k + 1) * m], &mut zn)?;
            std::mem::swap(&mut z, &mut zn);
            self.output_into(&z, &mut out[k * ny..(k + 1) * ny])?;
        }
        Ok(())
    }
}

impl Predictor for KoopmanModel {
    fn input_dim(&self) -> usize {
        self.lifting.input_dim()
    }
    fn control_dim(&self) -> usize {
        self.b.ncols()
    }
    fn output_dim(&self) -> usize {
        self.c.nrows()
    }
    fn rollout(&self, x0: &[f64], us: &[f64], steps: usize, out: &mut [f64]) -> Result<(), KoopmanError> {
        self.rollout_into(x0, us, steps, out)
    }
}

/// The paper's input-lifted form: `Psi(x_{k+1}, u_{k+1}) ~ K_d^T Psi(x_k, u_k)` with `K_d = G^+ A_EDMD`
/// (eq. koopman) over the joint vector `s = (x, u)`. Kept for the observables study; LQR uses
/// [`KoopmanModel`], which is linear in `u` by construction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "InputLiftedWire", into = "InputLiftedWire")]
pub struct InputLiftedModel {
    lifting: Lifting,
    state_dim: usize,
    control_dim: usize,
    /// `K_d^T` (M x M): `psi_{k+1} = K_d^T psi_k`.
    kt: Mat<f64>,
    report: FitReport,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct InputLiftedWire {
    lifting: LiftingSpec,
    state_dim: usize,
    /// `K_d` (M x M) in the paper's row convention `psi_{k+1}^T = psi_k^T K_d`.
    k_d: DMat,
    report: FitReport,
}

impl From<InputLiftedModel> for InputLiftedWire {
    fn from(m: InputLiftedModel) -> Self {
        Self {
            k_d: DMat::from_faer(m.kt.transpose()),
            lifting: m.lifting.into(),
            state_dim: m.state_dim,
            report: m.report,
        }
    }
}

impl TryFrom<InputLiftedWire> for InputLiftedModel {
    type Error = KoopmanError;
    fn try_from(w: InputLiftedWire) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(w.lifting)?;
        let k = w.k_d.to_faer().map_err(|source| KoopmanError::Matrix { what: "K_d", source })?;
        let md = lifting.dim();
        if k.nrows() != md || k.ncols() != md {
            return Err(KoopmanError::DimensionMismatch {
                what: "K_d",
                expected: md * md,
                got: k.nrows() * k.ncols(),
            });
        }
        if w.state_dim == 0 || w.state_dim >= lifting.state_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "input-lifted state dim (below n + m)",
                expected: lifting.state_dim(),
                got: w.state_dim,
            });
        }
        Ok(Self {
            control_dim: lifting.state_dim() - w.state_dim,
            state_dim: w.state_dim,
            kt: k.transpose().to_owned(),
            lifting,
            report: w.report,
        })
    }
}

impl InputLiftedModel {
    /// Fits `K_d` on a trajectory: `x` has `T` rows of `n`, `u` has `T - 1` rows of `m`; the transitions are
    /// `s_k = (x_k, u_k) -> s_{k+1}` for `k = 0..T-2`. The lifting acts on `s` (state_dim `n + m`, identity
    /// first, no delays), e.g. [`LiftingSpec::paper_combined`].
    pub fn fit_trajectory(
        spec: LiftingSpec,
        n: usize,
        m: usize,
        x: &[f64],
        u: &[f64],
        opts: &FitOptions,
    ) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(spec.clone())?;
        if lifting.state_dim() != n + m || lifting.input_dim() != n + m {
            return Err(KoopmanError::DimensionMismatch {
                what: "input-lifted lifting input (n + m, no delays)",
                expected: n + m,
                got: lifting.input_dim(),
            });
        }
        if lifting.identity_offset() != Some(0) {
            return Err(KoopmanError::InvalidParameter {
                name: "lifting",
                reason: "the input-lifted form reads x back from an identity block that must come first"
                    .into(),
            });
        }
        let t_len = row_count("trajectory states", x, n)?;
        check_rows("trajectory inputs", u, m, t_len.saturating_sub(1))?;
        check_finite("trajectory states", x, n)?;
        check_finite("trajectory inputs", u, m.max(1))?;
        if t_len < 3 {
            return Err(KoopmanError::TooFewSamples { samples: t_len as u64, needed: 3 });
        }
        let mut s = Vec::with_capacity((t_len - 1) * (n + m));
        for k in 0..t_len - 1 {
            s.extend_from_slice(&x[k * n..(k + 1) * n]);
            s.extend_from_slice(&u[k * m..(k + 1) * m]);
        }
        let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 0))?;
        acc.push_trajectory(&s, &[], None)?;
        Self::from_accumulator(&acc, n, opts)
    }

    /// `K_d` from an accumulator with no inputs over `s = (x, u)` (so `H` is the paper's `A_EDMD`).
    pub fn from_accumulator(
        acc: &EdmdAccumulator,
        n: usize,
        opts: &FitOptions,
    ) -> Result<Self, KoopmanError> {
        let lifting = acc.lifting().clone();
        if acc.config().input_dim != 0 || acc.config().affine || n >= lifting.state_dim() {
            return Err(KoopmanError::InvalidParameter {
                name: "accumulator",
                reason:
                    "the input-lifted form needs an accumulator without inputs or affine term over s = (x, u)"
                        .into(),
            });
        }
        let (theta, report) = acc.solve_theta(opts)?;
        Ok(Self { state_dim: n, control_dim: lifting.state_dim() - n, kt: theta, lifting, report })
    }

    /// `K_d` in the paper's convention.
    pub fn k_d(&self) -> Mat<f64> {
        self.kt.transpose().to_owned()
    }
    pub fn report(&self) -> &FitReport {
        &self.report
    }
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }

    /// Local linearisation at `(x0, u0)`: `A = [K_d^T dPsi/dx]_x`, `B = [K_d^T dPsi/du]_x` (the paper's
    /// eq. 8 reading; departure: the paper's block form also propagates `u`, which is an exogenous input
    /// here, so only the `x` rows are returned).
    pub fn linearise(&self, x0: &[f64], u0: &[f64]) -> Result<(Mat<f64>, Mat<f64>), KoopmanError> {
        let (n, m, md) = (self.state_dim, self.control_dim, self.lifting.dim());
        if x0.len() != n || u0.len() != m {
            return Err(KoopmanError::DimensionMismatch {
                what: "linearisation point (x0, u0)",
                expected: n + m,
                got: x0.len() + u0.len(),
            });
        }
        let s: Vec<f64> = x0.iter().chain(u0).copied().collect();
        let mut jac = vec![0.0; md * (n + m)];
        self.lifting.jacobian_into(&s, &mut jac)?;
        let j = Mat::from_fn(md, n + m, |r, c| jac[r * (n + m) + c]);
        let mut l = Mat::<f64>::zeros(n, n + m);
        matmul(l.as_mut(), Accum::Replace, self.kt.as_ref().subrows(0, n), j.as_ref(), 1.0, Par::Seq);
        Ok((l.as_ref().subcols(0, n).to_owned(), l.as_ref().subcols(n, m).to_owned()))
    }
}

impl Predictor for InputLiftedModel {
    fn input_dim(&self) -> usize {
        self.state_dim
    }
    fn control_dim(&self) -> usize {
        self.control_dim
    }
    fn output_dim(&self) -> usize {
        self.state_dim
    }
    /// Re-lifts `(x_{k+1}, u_{k+1})` at every step: `x_{k+1}` is the identity rows of `K_d^T Psi(x_k, u_k)`.
    fn rollout(&self, x0: &[f64], us: &[f64], steps: usize, out: &mut [f64]) -> Result<(), KoopmanError> {
        let (n, m, md) = (self.state_dim, self.control_dim, self.lifting.dim());
        check_rollout(us, m, out, n, steps)?;
        if x0.len() != n {
            return Err(KoopmanError::DimensionMismatch {
                what: "rollout start state",
                expected: n,
                got: x0.len(),
            });
        }
        let mut s = vec![0.0; n + m];
        let mut psi = vec![0.0; md];
        s[..n].copy_from_slice(x0);
        for k in 0..steps {
            s[n..].copy_from_slice(&us[k * m..(k + 1) * m]);
            self.lifting.lift_checked(&s, &mut psi)?;
            for (i, si) in s[..n].iter_mut().enumerate() {
                *si = psi.iter().enumerate().map(|(j, pj)| self.kt[(i, j)] * pj).sum();
            }
            out[k * n..(k + 1) * n].copy_from_slice(&s[..n]);
        }
        Ok(())
    }
}

fn check_rollout(us: &[f64], m: usize, out: &[f64], ny: usize, steps: usize) -> Result<(), KoopmanError> {
    check_rows("rollout inputs", us, m, steps)?;
    check_rows("rollout outputs", out, ny, steps)
}
