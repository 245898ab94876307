//! The additive sufficient statistics of EDMD with control: accumulation (per sample and in blocks),
//! merging, the wire form and the fits.

use super::{regularised_solve, EdmdConfig, FitOptions, FitReport, KoopmanModel, OutputKind};
use crate::koopman::observables::Lifting;
use crate::koopman::{check_finite, check_rows, row_count, KoopmanError};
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

    /// Adds sums taken elsewhere under the same config (the compact wire form of
    /// [`crate::region_stats::compact`]): `count` transitions, `G`'s lower triangle row by row
    /// (`p (p + 1) / 2` values, mirrored here), `H` row-major (`p x M`) and `S` row-major (`M x ny`). The
    /// caller has checked the values are finite; the lengths are checked here.
    pub fn add_sums(
        &mut self,
        count: u64,
        gram_lower: &[f64],
        cross: &[f64],
        output_cross: &[f64],
    ) -> Result<(), KoopmanError> {
        let (p, big_m, ny) = (self.g.nrows(), self.h.ncols(), self.zy.ncols());
        for (what, expected, got) in [
            ("gram lower triangle", p * (p + 1) / 2, gram_lower.len()),
            ("cross sums", p * big_m, cross.len()),
            ("output cross sums", big_m * ny, output_cross.len()),
        ] {
            if expected != got {
                return Err(KoopmanError::DimensionMismatch { what, expected, got });
            }
        }
        let mut k = 0;
        for i in 0..p {
            for j in 0..=i {
                self.g[(i, j)] += gram_lower[k];
                k += 1;
            }
        }
        self.mirror_gram();
        for (i, row) in cross.chunks_exact(big_m).enumerate() {
            for (j, v) in row.iter().enumerate() {
                self.h[(i, j)] += v;
            }
        }
        for (i, row) in output_cross.chunks_exact(ny).enumerate() {
            for (j, v) in row.iter().enumerate() {
                self.zy[(i, j)] += v;
            }
        }
        self.count += count;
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
