//! Fuzzy Entropy of the centroid-error series (paper eq. fuzzyEn), in the standard form of
//! Chen, Wang, Xie & Yu, "Characterization of surface EMG signal based on fuzzy entropy",
//! IEEE TNSRE 15(2), 2007:
//!
//! - templates X_i^k = (u_i, ..., u_{i+k-1}) - mean(u_i..u_{i+k-1}) for k = m and k = m + 1, with
//!   i = 1..N-m for *both* k, so both template sets count the same number of vectors;
//! - d_ij^k = max_l |X_i^k(l) - X_j^k(l)| (Chebyshev), membership D_ij^k = exp(-(d_ij^k)^n / r);
//! - phi^k = 1/(N-m) sum_i 1/(N-m-1) sum_{j != i} D_ij^k (self-matches excluded);
//! - FuzzyEn(m, n, r, N) = ln phi^m - ln phi^(m+1).
//!
//! Units: with this membership r is in units of d^n, so the value depends on the series' unit
//! (scaling u by c needs r scaled by c^n). `r = 0.2 x SD` (the conventional default) is therefore
//! only meaningful for series of order one: feed the centroid error D in **millimetres** (the pad's
//! pitch is 6.25 mm); in metres every membership is ~1 and FuzzyEn collapses towards 0.
//!
//! The paper's eq. fuzzyEn writes a single exponential sum with |D_i - D_j| / r and no (m+1) term;
//! as printed it is not an entropy (it does not compare template lengths), so the standard form is
//! used instead.

use super::ContactError;

/// The similarity tolerance r.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Tolerance {
    /// r itself, in the series' units (m for the centroid error).
    Absolute(f64),
    /// r = k * SD of the series (sample standard deviation, N - 1 denominator, as in Chen et al.).
    RelativeSd(f64),
}

/// Parameters of FuzzyEn. Defaults: m = 2, r = 0.2 x SD, n = 2.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FuzzyEnParams {
    /// Embedding dimension m (template length), >= 1.
    pub m: usize,
    /// Similarity tolerance r.
    pub r: Tolerance,
    /// Gradient of the exponential membership, n > 0.
    pub n: f64,
}

impl Default for FuzzyEnParams {
    fn default() -> Self {
        Self { m: 2, r: Tolerance::RelativeSd(0.2), n: 2.0 }
    }
}

impl FuzzyEnParams {
    fn validate(&self) -> Result<(), ContactError> {
        if self.m == 0 {
            return Err(ContactError::InvalidParameter {
                name: "m",
                value: 0.0,
                reason: "embedding dimension must be >= 1",
            });
        }
        if !(self.n.is_finite() && self.n > 0.0) {
            return Err(ContactError::InvalidParameter {
                name: "n",
                value: self.n,
                reason: "membership gradient must be finite and > 0",
            });
        }
        let (name, v) = match self.r {
            Tolerance::Absolute(v) => ("r (absolute)", v),
            Tolerance::RelativeSd(v) => ("r (multiple of SD)", v),
        };
        if !(v.is_finite() && v > 0.0) {
            return Err(ContactError::InvalidParameter {
                name,
                value: v,
                reason: "tolerance must be finite and > 0",
            });
        }
        Ok(())
    }

    /// The absolute r for `series`: freezes a relative tolerance on a calibration series so that the
    /// sliding estimator can use it. Returns 0 for a constant series under a relative tolerance.
    pub fn resolve_r(&self, series: &[f64]) -> Result<f64, ContactError> {
        self.validate()?;
        check_series(series)?;
        Ok(match self.r {
            Tolerance::Absolute(r) => r,
            Tolerance::RelativeSd(k) => k * sample_sd(series),
        })
    }
}

fn check_series(series: &[f64]) -> Result<(), ContactError> {
    match series.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((index, &value)) => Err(ContactError::NonFiniteSample { index, value }),
        None => Ok(()),
    }
}

fn sample_sd(series: &[f64]) -> f64 {
    let n = series.len() as f64;
    if series.len() < 2 {
        return 0.0;
    }
    let mean = series.iter().sum::<f64>() / n;
    (series.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0)).sqrt()
}

/// exp(-d^n / r), with n = 2 (the default) on a multiply rather than `powf`.
#[inline(always)]
fn membership(d: f64, n: f64, inv_r: f64) -> f64 {
    let dn = if n == 2.0 { d * d } else { d.powf(n) };
    (-dn * inv_r).exp()
}

/// Writes template `i` of `series` (length k, baseline removed) into `out`.
#[inline(always)]
fn baseline_template(window: &[f64], out: &mut [f64]) {
    let mean = window.iter().sum::<f64>() / window.len() as f64;
    for (o, &v) in out.iter_mut().zip(window) {
        *o = v - mean;
    }
}

#[inline(always)]
fn chebyshev(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0_f64, |acc, (x, y)| acc.max((x - y).abs()))
}

fn entropy_from_sums(s_m: f64, s_m1: f64, templates: usize, m: usize, r: f64) -> Result<f64, ContactError> {
    // phi^k = 2 S_k / (M (M - 1)): each unordered pair counted for i and for j.
    let pairs = templates as f64 * (templates as f64 - 1.0) / 2.0;
    let (phi_m, phi_m1) = (s_m / pairs, s_m1 / pairs);
    if phi_m <= 0.0 {
        return Err(ContactError::UndefinedEntropy { dim: m, r });
    }
    if phi_m1 <= 0.0 {
        return Err(ContactError::UndefinedEntropy { dim: m + 1, r });
    }
    Ok(phi_m.ln() - phi_m1.ln())
}

/// FuzzyEn of a whole series (see the module doc). O(N^2) pairs; allocates its template buffers.
/// A constant series gives 0 (all templates identical; with a relative r, r = 0 is taken as the limit
/// r -> 0+ of identical templates, membership 1).
pub fn fuzzy_entropy(series: &[f64], params: &FuzzyEnParams) -> Result<f64, ContactError> {
    let r = params.resolve_r(series)?;
    let m = params.m;
    if series.len() < m + 2 {
        return Err(ContactError::SeriesTooShort { len: series.len(), m });
    }
    let templates = series.len() - m;
    if r == 0.0 {
        return Ok(0.0);
    }
    let mut tm = vec![0.0; templates * m];
    let mut tm1 = vec![0.0; templates * (m + 1)];
    for i in 0..templates {
        baseline_template(&series[i..i + m], &mut tm[i * m..(i + 1) * m]);
        baseline_template(&series[i..i + m + 1], &mut tm1[i * (m + 1)..(i + 1) * (m + 1)]);
    }
    let (inv_r, n) = (1.0 / r, params.n);
    let (mut s_m, mut s_m1) = (0.0, 0.0);
    for (i, (a, a1)) in tm.chunks_exact(m).zip(tm1.chunks_exact(m + 1)).enumerate() {
        let later = tm[(i + 1) * m..].chunks_exact(m).zip(tm1[(i + 1) * (m + 1)..].chunks_exact(m + 1));
        for (b, b1) in later {
            s_m += membership(chebyshev(a, b), n, inv_r);
            s_m1 += membership(chebyshev(a1, b1), n, inv_r);
        }
    }
    entropy_from_sums(s_m, s_m1, templates, m, r)
}

/// FuzzyEn over a sliding window of the last `window` samples, updated per sample without allocating.
///
/// Scheme: the window holds M = window - m templates in a ring of slots. For each live template i
/// the estimator keeps acc_k\[i\] = the sum of its memberships with the templates that arrived
/// *after* it, for k = m and m + 1; the pair sum is S_k = sum_i acc_k\[i\]. A new sample creates one
/// template: its memberships with the M - 1 others are added to their acc (it is newer than all of
/// them), and the evicted oldest template simply drops out with its acc, which holds exactly its
/// pairs with the survivors. A push costs 2 (M - 1) memberships instead of M^2, and S_k is re-added
/// from the acc each time, so there is no running subtraction and no drift.
///
/// r must be absolute: with r = k x SD of each window, every pair's membership changes with every
/// sample and no incremental scheme is exact. Freeze a relative tolerance with
/// [`FuzzyEnParams::resolve_r`] on a calibration series (e.g. the alignment phase).
#[derive(Debug, Clone)]
pub struct SlidingFuzzyEn {
    m: usize,
    n: f64,
    r: f64,
    inv_r: f64,
    /// M = window - m.
    templates: usize,
    /// The last m + 1 samples, oldest first once full.
    recent: Vec<f64>,
    seen: usize,
    live: usize,
    next_slot: usize,
    tm: Vec<f64>,
    tm1: Vec<f64>,
    scratch_m: Vec<f64>,
    scratch_m1: Vec<f64>,
    acc_m: Vec<f64>,
    acc_m1: Vec<f64>,
}

impl SlidingFuzzyEn {
    /// A window of `window` samples (>= m + 2); `params.r` must be [`Tolerance::Absolute`].
    pub fn new(window: usize, params: &FuzzyEnParams) -> Result<Self, ContactError> {
        params.validate()?;
        let r =
            match params.r {
                Tolerance::Absolute(r) => r,
                Tolerance::RelativeSd(k) => return Err(ContactError::InvalidParameter {
                    name: "r (multiple of SD)",
                    value: k,
                    reason:
                        "the sliding estimator needs an absolute r; freeze it with FuzzyEnParams::resolve_r",
                }),
            };
        let m = params.m;
        if window < m + 2 {
            return Err(ContactError::SeriesTooShort { len: window, m });
        }
        let templates = window - m;
        Ok(Self {
            m,
            n: params.n,
            r,
            inv_r: 1.0 / r,
            templates,
            recent: Vec::with_capacity(m + 1),
            seen: 0,
            live: 0,
            next_slot: 0,
            tm: vec![0.0; templates * m],
            tm1: vec![0.0; templates * (m + 1)],
            scratch_m: vec![0.0; m],
            scratch_m1: vec![0.0; m + 1],
            acc_m: vec![0.0; templates],
            acc_m1: vec![0.0; templates],
        })
    }

    /// The window length in samples.
    pub fn window(&self) -> usize {
        self.templates + self.m
    }

    /// The absolute tolerance in use.
    pub fn r(&self) -> f64 {
        self.r
    }

    /// Forgets every sample (keeps the buffers).
    pub fn reset(&mut self) {
        self.recent.clear();
        self.seen = 0;
        self.live = 0;
        self.next_slot = 0;
        self.acc_m.fill(0.0);
        self.acc_m1.fill(0.0);
    }

    /// Adds a sample. Returns the FuzzyEn of the last `window` samples once that many have been seen,
    /// `None` before. A non-finite sample is rejected and leaves the state unchanged.
    pub fn push(&mut self, u: f64) -> Result<Option<f64>, ContactError> {
        if !u.is_finite() {
            return Err(ContactError::NonFiniteSample { index: self.seen, value: u });
        }
        let m = self.m;
        if self.recent.len() == m + 1 {
            self.recent.copy_within(1.., 0);
            self.recent[m] = u;
        } else {
            self.recent.push(u); // capacity m + 1 reserved in `new`: no allocation
        }
        self.seen += 1;
        if self.recent.len() < m + 1 {
            return Ok(None);
        }
        let big_m = self.templates;
        let slot = self.next_slot;
        baseline_template(&self.recent[..m], &mut self.scratch_m);
        baseline_template(&self.recent, &mut self.scratch_m1);
        // The slot's previous occupant (the oldest template) leaves with its acc.
        self.acc_m[slot] = 0.0;
        self.acc_m1[slot] = 0.0;
        self.tm[slot * m..(slot + 1) * m].copy_from_slice(&self.scratch_m);
        self.tm1[slot * (m + 1)..(slot + 1) * (m + 1)].copy_from_slice(&self.scratch_m1);
        // Before the ring is full only slots 0..live hold templates (filled in order).
        let others = self.live.min(big_m);
        let (n, inv_r) = (self.n, self.inv_r);
        let (a, a1) = (&self.scratch_m[..], &self.scratch_m1[..]);
        let rows = self
            .tm
            .chunks_exact(m)
            .zip(self.tm1.chunks_exact(m + 1))
            .zip(self.acc_m.iter_mut().zip(self.acc_m1.iter_mut()))
            .take(others.max(slot + 1));
        for (j, ((t, t1), (acc, acc1))) in rows.enumerate() {
            if j != slot {
                *acc += membership(chebyshev(a, t), n, inv_r);
                *acc1 += membership(chebyshev(a1, t1), n, inv_r);
            }
        }
        self.live = (self.live + 1).min(big_m);
        self.next_slot = (slot + 1) % big_m;
        if self.live < big_m {
            return Ok(None);
        }
        let s_m: f64 = self.acc_m.iter().sum();
        let s_m1: f64 = self.acc_m1.iter().sum();
        entropy_from_sums(s_m, s_m1, big_m, m, self.r).map(Some)
    }
}
