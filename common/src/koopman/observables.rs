//! Observables: serialisable lifting specs and their compiled, allocation-free evaluation.
//!
//! A [`LiftingSpec`] is what a model bundle carries; [`Lifting::new`] validates it and precomputes the
//! monomial tables. The identity block reads the *raw* state so that `C = [I 0]` reads states back; every
//! nonlinear observable reads the *standardised* state `(x - mean) / std` of the optional [`Scaler`], which
//! keeps the Gram matrix well conditioned whatever the physical units.
//!
//! Delays: a lifting with an [`ObservableSpec::Delays`] block takes the stacked input
//! `[x_k, x_{k-1}, ..., x_{k-L}]` (length `state_dim * (L + 1)`, see [`DelayStack`]); all other observables
//! read the current state `x_k` only.

use super::centres::{self, Placement, WidthRule};
use super::{fastexp, KoopmanError};
use crate::linalg::DMat;
use faer::MatMut;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Per-coordinate standardisation `(x - mean) / std`, stored with the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl Scaler {
    /// Mean and standard deviation of each column of row-major `data` (rows of `dim`). A constant
    /// column gets std 1 (dividing by ~0 would blow its observables up for no information).
    pub fn fit(data: &[f64], dim: usize) -> Result<Self, KoopmanError> {
        let rows = super::row_count("scaler data", data, dim)?;
        if rows < 2 {
            return Err(KoopmanError::TooFewSamples { samples: rows as u64, needed: 2 });
        }
        super::check_finite("scaler data", data, dim)?;
        let mut mean = vec![0.0; dim];
        for r in data.chunks_exact(dim) {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += v;
            }
        }
        mean.iter_mut().for_each(|m| *m /= rows as f64);
        let mut var = vec![0.0; dim];
        for r in data.chunks_exact(dim) {
            for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (v - m) * (v - m);
            }
        }
        let std = var
            .iter()
            .zip(&mean)
            .map(|(s, m)| {
                let sd = (s / (rows - 1) as f64).sqrt();
                if sd > 1e-12 * m.abs().max(1.0) {
                    sd
                } else {
                    1.0
                }
            })
            .collect();
        Ok(Self { mean, std })
    }

    /// The identity scaling of `dim` coordinates.
    pub fn identity(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], std: vec![1.0; dim] }
    }

    fn validate(&self, dim: usize) -> Result<(), KoopmanError> {
        if self.mean.len() != dim {
            return Err(KoopmanError::DimensionMismatch {
                what: "scaler mean",
                expected: dim,
                got: self.mean.len(),
            });
        }
        if self.std.len() != dim {
            return Err(KoopmanError::DimensionMismatch {
                what: "scaler std",
                expected: dim,
                got: self.std.len(),
            });
        }
        if let Some(i) = self.mean.iter().position(|m| !m.is_finite()) {
            return Err(KoopmanError::InvalidParameter {
                name: "scaler.mean",
                reason: format!("entry {i} is not finite"),
            });
        }
        if let Some(i) = self.std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(KoopmanError::InvalidParameter {
                name: "scaler.std",
                reason: format!("entry {i} = {} is not a positive finite number", self.std[i]),
            });
        }
        Ok(())
    }

    /// Scales row-major `data` (rows of `mean.len()`) into a new array.
    pub fn apply(&self, data: &[f64]) -> Vec<f64> {
        let d = self.mean.len().max(1);
        data.iter().enumerate().map(|(i, v)| (v - self.mean[i % d]) / self.std[i % d]).collect()
    }
}

/// One block of observables. All but `Identity` and `Delays` act on the standardised state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ObservableSpec {
    /// The raw state `x` (`state_dim` outputs). Put it first so `C` reads states back.
    Identity,
    /// All monomials of the standardised state with total degree in `min_degree..=max_degree`, cross
    /// terms included (no constant: a constant observable has eigenvalue exactly 1, which makes the
    /// lifted pair non-stabilisable for LQR; use [`super::EdmdConfig::affine`] instead).
    Polynomial { min_degree: u32, max_degree: u32 },
    /// Explicit monomials: each term lists the (standardised) coordinates it multiplies, with repetition
    /// (`[0, 0]` is `x_0^2`, `[0, 3]` is `x_0 x_3`). Used for the paper's `[x^2, u^2, xu]`.
    Monomials { terms: Vec<Vec<usize>> },
    /// Gaussian RBFs `exp(-|s - c_k|^2 / w_k^2)` on the leading `centres.cols` standardised coordinates;
    /// `widths` has one entry (shared) or one per centre.
    Rbf { centres: DMat, widths: Vec<f64> },
    /// Random Fourier features `sqrt(2/D) cos(omega_k . s + phase_k)` (Rahimi & Recht 2007) on the leading
    /// `omega.cols` standardised coordinates.
    RandomFourier { omega: DMat, phase: Vec<f64> },
    /// A Fourier basis `sin(2 pi h s_i / period), cos(2 pi h s_i / period)` for `h = 1..=harmonics` and every
    /// one of the leading `dims` standardised coordinates.
    Fourier { dims: usize, harmonics: u32, period: f64 },
    /// The raw lagged states `x_{k-1}, ..., x_{k-lags}` read from the stacked input.
    Delays { lags: usize },
}

impl ObservableSpec {
    /// Seeded random Fourier features approximating a Gaussian kernel of bandwidth `sigma` on `dims`
    /// standardised coordinates: `omega ~ N(0, I / sigma^2)`, `phase ~ U[0, 2 pi)`.
    pub fn random_fourier(dims: usize, features: usize, sigma: f64, seed: u64) -> Result<Self, KoopmanError> {
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(KoopmanError::InvalidParameter {
                name: "sigma",
                reason: format!("{sigma} is not a positive finite bandwidth"),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let data = (0..features * dims)
            .map(|_| {
                let g: f64 = StandardNormal.sample(&mut rng);
                g / sigma
            })
            .collect();
        let phase = (0..features).map(|_| rng.random_range(0.0..2.0 * PI)).collect();
        Ok(Self::RandomFourier { omega: DMat { rows: features, cols: dims, data }, phase })
    }

    /// RBFs whose `k` centres are placed on (standardised) row-major `data` of `dims` columns by `placement`,
    /// with widths from `width` (seeded, reproducible). Pass data already standardised by the lifting's
    /// scaler ([`Scaler::apply`]) and restricted to the coordinates the RBFs act on.
    pub fn rbf_from_data(
        data: &[f64],
        dims: usize,
        k: usize,
        placement: Placement,
        width: WidthRule,
        seed: u64,
    ) -> Result<Self, KoopmanError> {
        let placed = centres::place(data, dims, k, placement, seed)?;
        let widths = centres::widths(&placed, dims, width)?;
        Ok(Self::Rbf { centres: DMat { rows: k, cols: dims, data: placed.centres }, widths })
    }
}

/// The serialisable description of a lifting `Psi: R^input_dim -> R^dim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LiftingSpec {
    /// Dimension of the current state `x_k` (the stacked input is longer when there are delays).
    pub state_dim: usize,
    /// Standardisation of the current state seen by the nonlinear observables.
    pub scaler: Option<Scaler>,
    pub observables: Vec<ObservableSpec>,
}

impl LiftingSpec {
    /// `[x, all monomials of degree 2..=degree]`: the polynomial lifting with the identity first.
    pub fn polynomial(state_dim: usize, degree: u32, scaler: Option<Scaler>) -> Self {
        let mut observables = vec![ObservableSpec::Identity];
        if degree >= 2 {
            observables.push(ObservableSpec::Polynomial { min_degree: 2, max_degree: degree });
        }
        Self { state_dim, scaler, observables }
    }

    /// The lifting for EDMD with control on the state alone: `[x, x x^T terms (degree 2), rbf]`, the state
    /// part of the paper's eq. (lift); the input enters linearly through `B` (Korda & Mezic 2018).
    pub fn combined_control(state_dim: usize, scaler: Option<Scaler>, rbf: ObservableSpec) -> Self {
        Self {
            state_dim,
            scaler,
            observables: vec![
                ObservableSpec::Identity,
                ObservableSpec::Polynomial { min_degree: 2, max_degree: 2 },
                rbf,
            ],
        }
    }

    /// The paper's input-lifted eq. (lift), `Psi(x, u) = [x, u, x^2, u^2, x u, exp(-|x - c|^2 / w^2)]`, over
    /// the joint vector `s = (x, u)` of `n + m` coordinates: squares are elementwise, `x u` are all
    /// products `x_i u_j`, and the RBFs (whose centres have `n` columns) act on `x` only.
    pub fn paper_combined(n: usize, m: usize, scaler: Option<Scaler>, rbf: Option<ObservableSpec>) -> Self {
        let mut terms: Vec<Vec<usize>> = (0..n).map(|i| vec![i, i]).collect();
        terms.extend((n..n + m).map(|j| vec![j, j]));
        for i in 0..n {
            for j in n..n + m {
                terms.push(vec![i, j]);
            }
        }
        let mut observables = vec![ObservableSpec::Identity, ObservableSpec::Monomials { terms }];
        observables.extend(rbf);
        Self { state_dim: n + m, scaler, observables }
    }
}

/// A compiled observable block.
#[derive(Debug, Clone)]
enum Block {
    Identity,
    /// Flattened monomials: term `t` multiplies `vars[offsets[t]..offsets[t + 1]]`.
    Monomials {
        vars: Vec<usize>,
        offsets: Vec<usize>,
    },
    Rbf {
        dims: usize,
        centres: Vec<f64>,
        inv_w2: Vec<f64>,
    },
    RandomFourier {
        dims: usize,
        omega: Vec<f64>,
        phase: Vec<f64>,
        amp: f64,
    },
    Fourier {
        dims: usize,
        freqs: Vec<f64>,
    },
    Delays {
        lags: usize,
    },
}

impl Block {
    fn dim(&self, n: usize) -> usize {
        match self {
            Block::Identity => n,
            Block::Monomials { offsets, .. } => offsets.len() - 1,
            Block::Rbf { inv_w2, .. } => inv_w2.len(),
            Block::RandomFourier { phase, .. } => phase.len(),
            Block::Fourier { dims, freqs } => 2 * dims * freqs.len(),
            Block::Delays { lags } => n * lags,
        }
    }
}

/// A validated lifting ready to evaluate; serialises as its [`LiftingSpec`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "LiftingSpec", into = "LiftingSpec")]
pub struct Lifting {
    spec: LiftingSpec,
    blocks: Vec<Block>,
    mean: Vec<f64>,
    inv_std: Vec<f64>,
    dim: usize,
    input_dim: usize,
    identity_offset: Option<usize>,
}

impl PartialEq for Lifting {
    fn eq(&self, other: &Self) -> bool {
        self.spec == other.spec
    }
}

impl From<Lifting> for LiftingSpec {
    fn from(l: Lifting) -> Self {
        l.spec
    }
}

impl TryFrom<LiftingSpec> for Lifting {
    type Error = KoopmanError;
    fn try_from(spec: LiftingSpec) -> Result<Self, KoopmanError> {
        Lifting::new(spec)
    }
}

/// All multisets of `degree` indices out of `n`, in lexicographic order.
fn monomials_of_degree(n: usize, degree: usize, out: &mut Vec<Vec<usize>>) {
    fn rec(n: usize, left: usize, start: usize, cur: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
        if left == 0 {
            out.push(cur.clone());
            return;
        }
        for i in start..n {
            cur.push(i);
            rec(n, left - 1, i, cur, out);
            cur.pop();
        }
    }
    rec(n, degree, 0, &mut Vec::with_capacity(degree), out);
}

fn dmat_checked(what: &'static str, m: &DMat) -> Result<(), KoopmanError> {
    m.validate().map_err(|source| KoopmanError::Matrix { what, source })
}

impl Lifting {
    /// Validates `spec` and precomputes its tables.
    pub fn new(spec: LiftingSpec) -> Result<Self, KoopmanError> {
        let n = spec.state_dim;
        if n == 0 {
            return Err(KoopmanError::InvalidParameter {
                name: "state_dim",
                reason: "a lifting needs at least one state coordinate".into(),
            });
        }
        if spec.observables.is_empty() {
            return Err(KoopmanError::InvalidParameter {
                name: "observables",
                reason: "a lifting needs at least one observable block".into(),
            });
        }
        let (mean, inv_std) = match &spec.scaler {
            Some(s) => {
                s.validate(n)?;
                (s.mean.clone(), s.std.iter().map(|v| 1.0 / v).collect())
            }
            None => (vec![0.0; n], vec![1.0; n]),
        };
        let prefix = |what: &'static str, dims: usize| {
            if dims == 0 || dims > n {
                Err(KoopmanError::DimensionMismatch { what, expected: n, got: dims })
            } else {
                Ok(())
            }
        };
        let mut blocks = Vec::with_capacity(spec.observables.len());
        let mut max_lags = 0usize;
        let mut identity_offset = None;
        let mut dim = 0usize;
        for obs in &spec.observables {
            let block = match obs {
                ObservableSpec::Identity => {
                    if identity_offset.is_some() {
                        return Err(KoopmanError::InvalidParameter {
                            name: "observables",
                            reason: "the identity block appears twice".into(),
                        });
                    }
                    identity_offset = Some(dim);
                    Block::Identity
                }
                ObservableSpec::Polynomial { min_degree, max_degree } => {
                    if *min_degree == 0 || min_degree > max_degree || *max_degree > 8 {
                        return Err(KoopmanError::InvalidParameter {
                            name: "polynomial degree",
                            reason: format!(
                                "need 1 <= min_degree ({min_degree}) <= max_degree ({max_degree}) <= 8 \
                                 (a constant term belongs in EDMD's affine option)"
                            ),
                        });
                    }
                    let mut terms = Vec::new();
                    for d in *min_degree..=*max_degree {
                        monomials_of_degree(n, d as usize, &mut terms);
                    }
                    compile_monomials(&terms, n)?
                }
                ObservableSpec::Monomials { terms } => compile_monomials(terms, n)?,
                ObservableSpec::Rbf { centres, widths } => {
                    dmat_checked("rbf centres", centres)?;
                    prefix("rbf centre dimension", centres.cols)?;
                    if centres.rows == 0 {
                        return Err(KoopmanError::InvalidParameter {
                            name: "rbf centres",
                            reason: "no centres".into(),
                        });
                    }
                    if widths.len() != 1 && widths.len() != centres.rows {
                        return Err(KoopmanError::DimensionMismatch {
                            what: "rbf widths (1 or one per centre)",
                            expected: centres.rows,
                            got: widths.len(),
                        });
                    }
                    if let Some(i) = widths.iter().position(|w| !(w.is_finite() && *w > 0.0)) {
                        return Err(KoopmanError::InvalidParameter {
                            name: "rbf widths",
                            reason: format!("width {i} = {} is not positive and finite", widths[i]),
                        });
                    }
                    let inv_w2 = (0..centres.rows)
                        .map(|k| {
                            let w = widths[if widths.len() == 1 { 0 } else { k }];
                            1.0 / (w * w)
                        })
                        .collect();
                    Block::Rbf { dims: centres.cols, centres: centres.data.clone(), inv_w2 }
                }
                ObservableSpec::RandomFourier { omega, phase } => {
                    dmat_checked("random Fourier omega", omega)?;
                    prefix("random Fourier dimension", omega.cols)?;
                    if omega.rows == 0 || phase.len() != omega.rows {
                        return Err(KoopmanError::DimensionMismatch {
                            what: "random Fourier phases (one per feature, at least one)",
                            expected: omega.rows.max(1),
                            got: phase.len(),
                        });
                    }
                    if let Some(i) = phase.iter().position(|p| !p.is_finite()) {
                        return Err(KoopmanError::InvalidParameter {
                            name: "random Fourier phase",
                            reason: format!("phase {i} is not finite"),
                        });
                    }
                    Block::RandomFourier {
                        dims: omega.cols,
                        omega: omega.data.clone(),
                        phase: phase.clone(),
                        amp: (2.0 / omega.rows as f64).sqrt(),
                    }
                }
                ObservableSpec::Fourier { dims, harmonics, period } => {
                    prefix("Fourier dimension", *dims)?;
                    if *harmonics == 0 || !(period.is_finite() && *period > 0.0) {
                        return Err(KoopmanError::InvalidParameter {
                            name: "Fourier basis",
                            reason: format!(
                                "need harmonics >= 1 (got {harmonics}) and a positive period (got {period})"
                            ),
                        });
                    }
                    let freqs = (1..=*harmonics).map(|h| 2.0 * PI * h as f64 / period).collect();
                    Block::Fourier { dims: *dims, freqs }
                }
                ObservableSpec::Delays { lags } => {
                    if *lags == 0 || max_lags != 0 {
                        return Err(KoopmanError::InvalidParameter {
                            name: "delays",
                            reason: "at most one delay block, with lags >= 1".into(),
                        });
                    }
                    max_lags = *lags;
                    Block::Delays { lags: *lags }
                }
            };
            dim += block.dim(n);
            blocks.push(block);
        }
        Ok(Self { input_dim: n * (max_lags + 1), spec, blocks, mean, inv_std, dim, identity_offset })
    }

    /// The lifted dimension `M`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The length of the vector `lift_into` takes: `state_dim * (lags + 1)`.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// The dimension of the current state.
    pub fn state_dim(&self) -> usize {
        self.spec.state_dim
    }

    /// Where the identity block starts in the lifted vector (0 when it is first, as it should be).
    pub fn identity_offset(&self) -> Option<usize> {
        self.identity_offset
    }

    pub fn spec(&self) -> &LiftingSpec {
        &self.spec
    }

    /// Checked lifting: `x.len() == input_dim()`, `out.len() == dim()`, `x` finite.
    pub fn lift_checked(&self, x: &[f64], out: &mut [f64]) -> Result<(), KoopmanError> {
        if x.len() != self.input_dim {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifting input",
                expected: self.input_dim,
                got: x.len(),
            });
        }
        if out.len() != self.dim {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifted output",
                expected: self.dim,
                got: out.len(),
            });
        }
        super::check_finite("lifting input", x, self.input_dim)?;
        self.lift_into(x, out);
        Ok(())
    }

    /// `out = Psi(x)`, allocation-free (the 500 Hz loop lifts every step).
    ///
    /// # Panics
    /// If `x.len() != input_dim()` or `out.len() != dim()`; use [`Lifting::lift_checked`] on untrusted data.
    #[inline]
    pub fn lift_into(&self, x: &[f64], out: &mut [f64]) {
        assert_eq!(x.len(), self.input_dim, "lifting input dimension");
        assert_eq!(out.len(), self.dim, "lifted output dimension");
        let n = self.spec.state_dim;
        let (mean, inv_std) = (&self.mean[..], &self.inv_std[..]);
        let s = |i: usize| (x[i] - mean[i]) * inv_std[i];
        let mut o = 0;
        for block in &self.blocks {
            match block {
                Block::Identity => {
                    out[o..o + n].copy_from_slice(&x[..n]);
                    o += n;
                }
                Block::Monomials { vars, offsets } => {
                    for w in offsets.windows(2) {
                        out[o] = vars[w[0]..w[1]].iter().fold(1.0, |p, &v| p * s(v));
                        o += 1;
                    }
                }
                Block::Rbf { dims, centres, inv_w2 } => {
                    // Squared distances first, then all the Gaussians in one vectorised pass.
                    let k = inv_w2.len();
                    let r2s = &mut out[o..o + k];
                    for (r2, c) in r2s.iter_mut().zip(centres.chunks_exact(*dims)) {
                        *r2 = 0.0;
                        for (i, ci) in c.iter().enumerate() {
                            let d = s(i) - ci;
                            *r2 += d * d;
                        }
                    }
                    fastexp::gaussian_each_in_place(r2s, inv_w2);
                    o += k;
                }
                Block::RandomFourier { dims, omega, phase, amp } => {
                    for (w, p) in omega.chunks_exact(*dims).zip(phase) {
                        let arg = w.iter().enumerate().fold(*p, |a, (i, wi)| a + wi * s(i));
                        out[o] = amp * arg.cos();
                        o += 1;
                    }
                }
                Block::Fourier { dims, freqs } => {
                    for i in 0..*dims {
                        let si = s(i);
                        for f in freqs {
                            let (sn, cs) = (f * si).sin_cos();
                            out[o] = sn;
                            out[o + 1] = cs;
                            o += 2;
                        }
                    }
                }
                Block::Delays { lags } => {
                    out[o..o + n * lags].copy_from_slice(&x[n..n * (lags + 1)]);
                    o += n * lags;
                }
            }
        }
        debug_assert_eq!(o, self.dim);
    }

    /// Lifts a block of `rows` inputs at once: `x` is row-major (`rows` rows of `input_dim()`), `out` is
    /// `rows x dim()` with a unit row stride (a column-major view), so each observable fills one contiguous
    /// column in a loop the compiler vectorises (the batch path of EDMD). `scaled` is scratch of at least
    /// `rows * state_dim()` for the standardised state, computed once per block. Every entry has the same
    /// bits as [`Lifting::lift_into`] of that row: the same operations in the same order.
    ///
    /// # Panics
    /// If the shapes disagree, `out` has a non-unit row stride or `scaled` is too short.
    pub fn lift_rows_into(&self, x: &[f64], mut out: MatMut<'_, f64>, scaled: &mut [f64]) {
        let (n, nin, rows) = (self.spec.state_dim, self.input_dim, out.nrows());
        assert_eq!(x.len(), rows * nin, "lifting input rows");
        assert_eq!(out.ncols(), self.dim, "lifted output dimension");
        assert!(scaled.len() >= rows * n, "standardised-state scratch");
        // s_i, one contiguous column per coordinate.
        let s = &mut scaled[..rows * n];
        for i in 0..n {
            let (m, is) = (self.mean[i], self.inv_std[i]);
            for (sv, xr) in s[i * rows..(i + 1) * rows].iter_mut().zip(x.chunks_exact(nin)) {
                *sv = (xr[i] - m) * is;
            }
        }
        let s = &s[..];
        let scol = |i: usize| &s[i * rows..(i + 1) * rows];
        let mut o = 0;
        for block in &self.blocks {
            match block {
                Block::Identity | Block::Delays { .. } => {
                    let (first, count) = match block {
                        Block::Identity => (0, n),
                        Block::Delays { lags } => (n, n * lags),
                        _ => unreachable!(),
                    };
                    for i in 0..count {
                        for (v, xr) in col(out.as_mut(), o + i).iter_mut().zip(x.chunks_exact(nin)) {
                            *v = xr[first + i];
                        }
                    }
                    o += count;
                }
                Block::Monomials { vars, offsets } => {
                    for w in offsets.windows(2) {
                        let c = col(out.as_mut(), o);
                        c.fill(1.0);
                        for &v in &vars[w[0]..w[1]] {
                            for (p, sv) in c.iter_mut().zip(scol(v)) {
                                *p *= sv;
                            }
                        }
                        o += 1;
                    }
                }
                Block::Rbf { dims, centres, inv_w2 } => {
                    for (cen, iw) in centres.chunks_exact(*dims).zip(inv_w2) {
                        let c = col(out.as_mut(), o);
                        c.fill(0.0);
                        for (i, ci) in cen.iter().enumerate() {
                            for (r2, sv) in c.iter_mut().zip(scol(i)) {
                                let d = sv - ci;
                                *r2 += d * d;
                            }
                        }
                        fastexp::gaussian_in_place(c, *iw);
                        o += 1;
                    }
                }
                Block::RandomFourier { dims, omega, phase, amp } => {
                    for (w, p) in omega.chunks_exact(*dims).zip(phase) {
                        let c = col(out.as_mut(), o);
                        c.fill(*p);
                        for (i, wi) in w.iter().enumerate() {
                            for (a, sv) in c.iter_mut().zip(scol(i)) {
                                *a += wi * sv;
                            }
                        }
                        c.iter_mut().for_each(|a| *a = amp * a.cos());
                        o += 1;
                    }
                }
                Block::Fourier { dims, freqs } => {
                    for i in 0..*dims {
                        for f in freqs {
                            let (sn, cs) = out.as_mut().subcols_mut(o, 2).split_at_col_mut(1);
                            let (sn, cs) = (col(sn, 0), col(cs, 0));
                            for ((a, b), sv) in sn.iter_mut().zip(cs.iter_mut()).zip(scol(i)) {
                                (*a, *b) = (f * sv).sin_cos();
                            }
                            o += 2;
                        }
                    }
                }
            }
        }
        debug_assert_eq!(o, self.dim);
    }

    /// The Jacobian `dPsi/dx` at `x`, row-major `dim() x input_dim()`, written into `out`.
    pub fn jacobian_into(&self, x: &[f64], out: &mut [f64]) -> Result<(), KoopmanError> {
        let (m, p) = (self.dim, self.input_dim);
        if x.len() != p {
            return Err(KoopmanError::DimensionMismatch {
                what: "jacobian point",
                expected: p,
                got: x.len(),
            });
        }
        if out.len() != m * p {
            return Err(KoopmanError::DimensionMismatch {
                what: "jacobian output",
                expected: m * p,
                got: out.len(),
            });
        }
        super::check_finite("jacobian point", x, p)?;
        out.fill(0.0);
        let n = self.spec.state_dim;
        let s = |i: usize| (x[i] - self.mean[i]) * self.inv_std[i];
        let mut o = 0;
        for block in &self.blocks {
            match block {
                Block::Identity => {
                    for i in 0..n {
                        out[(o + i) * p + i] = 1.0;
                    }
                    o += n;
                }
                Block::Monomials { vars, offsets } => {
                    for w in offsets.windows(2) {
                        let t = &vars[w[0]..w[1]];
                        for (k, &v) in t.iter().enumerate() {
                            let others = t
                                .iter()
                                .enumerate()
                                .filter(|(j, _)| *j != k)
                                .fold(1.0, |acc, (_, &u)| acc * s(u));
                            out[o * p + v] += others * self.inv_std[v];
                        }
                        o += 1;
                    }
                }
                Block::Rbf { dims, centres, inv_w2 } => {
                    for (c, iw) in centres.chunks_exact(*dims).zip(inv_w2) {
                        let r2: f64 = c.iter().enumerate().map(|(i, ci)| (s(i) - ci).powi(2)).sum();
                        let phi = fastexp::exp(-r2 * iw);
                        for (i, ci) in c.iter().enumerate() {
                            out[o * p + i] = -2.0 * phi * iw * (s(i) - ci) * self.inv_std[i];
                        }
                        o += 1;
                    }
                }
                Block::RandomFourier { dims, omega, phase, amp } => {
                    for (w, ph) in omega.chunks_exact(*dims).zip(phase) {
                        let arg = w.iter().enumerate().fold(*ph, |a, (i, wi)| a + wi * s(i));
                        for (i, wi) in w.iter().enumerate() {
                            out[o * p + i] = -amp * arg.sin() * wi * self.inv_std[i];
                        }
                        o += 1;
                    }
                }
                Block::Fourier { dims, freqs } => {
                    for i in 0..*dims {
                        let si = s(i);
                        for f in freqs {
                            let (sn, cs) = (f * si).sin_cos();
                            out[o * p + i] = f * cs * self.inv_std[i];
                            out[(o + 1) * p + i] = -f * sn * self.inv_std[i];
                            o += 2;
                        }
                    }
                }
                Block::Delays { lags } => {
                    for j in 0..n * lags {
                        out[(o + j) * p + n + j] = 1.0;
                    }
                    o += n * lags;
                }
            }
        }
        Ok(())
    }
}

/// Column `j` of `m` as a slice (`m` must have a unit row stride).
fn col(m: MatMut<'_, f64>, j: usize) -> &mut [f64] {
    m.col_mut(j).try_as_col_major_mut().expect("lifted block needs a unit row stride").as_slice_mut()
}

fn compile_monomials(terms: &[Vec<usize>], n: usize) -> Result<Block, KoopmanError> {
    if terms.is_empty() {
        return Err(KoopmanError::InvalidParameter { name: "monomials", reason: "no terms".into() });
    }
    let mut vars = Vec::new();
    let mut offsets = vec![0];
    for (t, term) in terms.iter().enumerate() {
        if term.is_empty() {
            return Err(KoopmanError::InvalidParameter {
                name: "monomials",
                reason: format!("term {t} is empty (a constant belongs in EDMD's affine option)"),
            });
        }
        if let Some(&v) = term.iter().find(|&&v| v >= n) {
            return Err(KoopmanError::DimensionMismatch {
                what: "monomial variable index",
                expected: n,
                got: v,
            });
        }
        vars.extend_from_slice(term);
        offsets.push(vars.len());
    }
    Ok(Block::Monomials { vars, offsets })
}

/// A ring of the last `lags + 1` states producing the stacked input `[x_k, x_{k-1}, ..., x_{k-L}]` for a
/// lifting with delays, allocation-free after `new`.
#[derive(Debug, Clone)]
pub struct DelayStack {
    n: usize,
    lags: usize,
    stacked: Vec<f64>,
    filled: usize,
}

impl DelayStack {
    pub fn new(state_dim: usize, lags: usize) -> Self {
        Self { n: state_dim, lags, stacked: vec![0.0; state_dim * (lags + 1)], filled: 0 }
    }

    /// Pushes `x_k`; the oldest state falls off.
    pub fn push(&mut self, x: &[f64]) -> Result<(), KoopmanError> {
        if x.len() != self.n {
            return Err(KoopmanError::DimensionMismatch {
                what: "delay stack state",
                expected: self.n,
                got: x.len(),
            });
        }
        let n = self.n;
        self.stacked.copy_within(0..n * self.lags, n);
        self.stacked[..n].copy_from_slice(x);
        self.filled = (self.filled + 1).min(self.lags + 1);
        Ok(())
    }

    /// True once `lags + 1` states have been pushed.
    pub fn ready(&self) -> bool {
        self.filled == self.lags + 1
    }

    pub fn stacked(&self) -> &[f64] {
        &self.stacked
    }

    /// Stacks a row-major trajectory of `T` states into `T - lags` rows `[x_k, x_{k-1}, ..., x_{k-L}]`,
    /// `k = lags..T`.
    pub fn stack_trajectory(x: &[f64], state_dim: usize, lags: usize) -> Result<Vec<f64>, KoopmanError> {
        let t = super::row_count("delay trajectory", x, state_dim)?;
        if t <= lags {
            return Err(KoopmanError::TooFewSamples { samples: t as u64, needed: lags + 1 });
        }
        let n = state_dim;
        let mut out = Vec::with_capacity((t - lags) * n * (lags + 1));
        for k in lags..t {
            for l in 0..=lags {
                out.extend_from_slice(&x[(k - l) * n..(k - l + 1) * n]);
            }
        }
        Ok(out)
    }
}
