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
//!
//! Computation (both forms, one kernel): the templates' coordinates are stored coordinate-major
//! (one array per coordinate, so consecutive templates load as vectors); each unordered pair is
//! visited once, its m- and (m+1)-distances in the same pass (each template set has its own baseline,
//! so d^{m+1} is not max(d^m, one more coordinate): both are computed); d^n is a multiply for
//! n = 1, 2, 3; the exponential is a branch-free polynomial within 2 ulp of libm's, in AVX2 and FMA
//! where the CPU has them. Agreement with the plain definition is ~1e-14 relative (tested at 1e-11).
//! The batch form splits the pairs into a fixed set of row ranges, runs them on every core above ~5e5
//! pairs and adds the ranges' sums in a fixed order: its value does not depend on the core count.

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

/// Templates per kernel step: two AVX2 registers per distance, 16 exponentials in flight per step.
const LANES: usize = 8;

/// Coordinate of an empty slot: every distance to it is +inf, so its membership is exactly 0 and the
/// kernel runs whole steps past the last template (and over the sliding ring's empty slots) unmasked.
const EMPTY: f64 = f64::INFINITY;

/// The batch form splits the pair triangle into this many row ranges of near-equal pair counts, for any
/// number of threads, and adds their sums in range order: the result does not depend on the core count.
const PARTS: usize = 8;

/// Below this many pairs (N ~ 1000) the batch form stays on one thread: spawning costs more than it saves.
const PARALLEL_MIN_PAIRS: usize = 1 << 19;

/// The membership's exponent n, with the integer cases on multiplies instead of `powf`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Power {
    One,
    Two,
    Three,
    Real(f64),
}

impl Power {
    fn new(n: f64) -> Self {
        if n == 1.0 {
            Self::One
        } else if n == 2.0 {
            Self::Two
        } else if n == 3.0 {
            Self::Three
        } else {
            Self::Real(n)
        }
    }
}

/// The baseline-removed m- and (m+1)-templates, coordinate-major so that consecutive templates load
/// as vectors: coordinate l of the template in slot j is `tm[l * stride + j]` (likewise `tm1`).
#[derive(Debug, Clone)]
struct Templates {
    m: usize,
    /// Slots that can hold a template (N - m, or the sliding window's M).
    count: usize,
    /// `count` rounded up to whole kernel steps, plus one step, so a step starting at any slot
    /// below `count` stays in bounds.
    stride: usize,
    tm: Vec<f64>,
    tm1: Vec<f64>,
}

impl Templates {
    fn new(m: usize, count: usize) -> Self {
        let stride = count.div_ceil(LANES) * LANES + LANES;
        Self { m, count, stride, tm: vec![EMPTY; m * stride], tm1: vec![EMPTY; (m + 1) * stride] }
    }

    fn from_series(series: &[f64], m: usize) -> Self {
        let mut t = Self::new(m, series.len() - m);
        for (slot, window) in series.windows(m + 1).enumerate() {
            t.set(slot, window);
        }
        t
    }

    /// Writes the templates starting at `window[0]` (m + 1 samples) into `slot`.
    #[inline(always)]
    fn set(&mut self, slot: usize, window: &[f64]) {
        let (m, stride) = (self.m, self.stride);
        let mean_m = window[..m].iter().sum::<f64>() / m as f64;
        for (l, &v) in window[..m].iter().enumerate() {
            self.tm[l * stride + slot] = v - mean_m;
        }
        let mean_m1 = window.iter().sum::<f64>() / (m + 1) as f64;
        for (l, &v) in window.iter().enumerate() {
            self.tm1[l * stride + slot] = v - mean_m1;
        }
    }

    fn clear(&mut self) {
        self.tm.fill(EMPTY);
        self.tm1.fill(EMPTY);
    }
}

// e^x for x <= 0, lane by lane, with `koopman::fastexp`'s range reduction and coefficients: Cody & Waite range reduction with fdlibm's split ln 2, `x = k ln2 + s`, `|s| <= ln2 / 2`,
// then the degree-13 Taylor polynomial (truncation < 5e-18 relative) by Estrin's scheme, whose depth of 4
// multiplies instead of Horner's 13 lets a kernel step's four exponentials overlap. Within 2 ulp of libm.
// Results below 2^-1022 (x < -708.39) flush to 0: a membership that small says "no similarity", and the
// empty slots' x = -inf must give exactly 0. Only IEEE + - *, comparisons and integer bit operations.
pub(super) use crate::koopman::fastexp::{pow2, C as TAYLOR, LN2_HI, LN2_LO, LOG2E, SHIFT};
/// Above ln 2^-1022 = -708.3964: from here up k >= -1022 and e^x is normal.
const X_FLUSH: f64 = -708.39;

/// e^s on |s| <= ln2 / 2 (Estrin's scheme; the AVX2 kernel evaluates the same tree with FMA).
#[inline(always)]
fn estrin(s: f64) -> f64 {
    let (s2, c) = (s * s, &TAYLOR);
    let (s4, e0) = (s2 * s2, 1.0 + s);
    let (s8, e1, e2, e3) = (s4 * s4, c[0] + c[1] * s, c[2] + c[3] * s, c[4] + c[5] * s);
    let (e4, e5, e6) = (c[6] + c[7] * s, c[8] + c[9] * s, c[10] + c[11] * s);
    let (f0, f1, f2) = (e0 + e1 * s2, e2 + e3 * s2, e4 + e5 * s2);
    (f0 + f1 * s4) + (f2 + e6 * s4) * s8
}

#[inline(always)]
fn exp_lanes<const L: usize>(x: [f64; L]) -> [f64; L] {
    x.map(|x| {
        // NaN fails both comparisons and passes through.
        let v = if x < X_FLUSH { X_FLUSH } else { x };
        let k = (v * LOG2E + SHIFT) - SHIFT;
        let e = estrin((v - k * LN2_HI) - k * LN2_LO) * pow2(k);
        if x < X_FLUSH {
            0.0
        } else {
            e
        }
    })
}

/// Chebyshev distances of the template in slot `i` to those in slots `j..j + LANES` (`dim` coordinates).
#[inline(always)]
fn chebyshev_lanes(t: &[f64], stride: usize, dim: usize, i: usize, j: usize) -> [f64; LANES] {
    let mut d = [0.0; LANES];
    for l in 0..dim {
        let base = l * stride;
        let a = t[base + i];
        let b = &t[base + j..base + j + LANES];
        for q in 0..LANES {
            let v = (a - b[q]).abs();
            // A plain compare-select (one `maxpd`); distances are never NaN for finite series.
            d[q] = if v > d[q] { v } else { d[q] };
        }
    }
    d
}

/// The m- and (m+1)-memberships exp(-d^n / r) of slot `i` with slots `j..j + LANES`, from one pass.
#[inline(always)]
fn memberships<P: Fn(f64) -> f64>(
    t: &Templates,
    i: usize,
    j: usize,
    pow: &P,
    inv_r: f64,
) -> ([f64; LANES], [f64; LANES]) {
    let dm = chebyshev_lanes(&t.tm, t.stride, t.m, i, j);
    let dm1 = chebyshev_lanes(&t.tm1, t.stride, t.m + 1, i, j);
    (
        exp_lanes(std::array::from_fn(|q| -pow(dm[q]) * inv_r)),
        exp_lanes(std::array::from_fn(|q| -pow(dm1[q]) * inv_r)),
    )
}

fn lane_total(lanes: [f64; LANES]) -> f64 {
    lanes.iter().sum()
}

/// The pair sums (S_m, S_m+1) over rows `rows` of the triangle j > i.
#[inline(always)]
fn triangle_rows_with<P: Fn(f64) -> f64>(
    t: &Templates,
    rows: std::ops::Range<usize>,
    pow: P,
    inv_r: f64,
) -> (f64, f64) {
    let (mut sm, mut sm1) = ([0.0; LANES], [0.0; LANES]);
    for i in rows {
        for j in (i + 1..t.count).step_by(LANES) {
            let (em, em1) = memberships(t, i, j, &pow, inv_r);
            for q in 0..LANES {
                sm[q] += em[q];
                sm1[q] += em1[q];
            }
        }
    }
    (lane_total(sm), lane_total(sm1))
}

/// Adds the memberships of slot `i` with every slot to `acc_m` and `acc_m1` (the self-match included).
#[inline(always)]
fn add_row_with<P: Fn(f64) -> f64>(
    t: &Templates,
    i: usize,
    pow: P,
    inv_r: f64,
    acc_m: &mut [f64],
    acc_m1: &mut [f64],
) {
    let steps = acc_m.chunks_exact_mut(LANES).zip(acc_m1.chunks_exact_mut(LANES));
    for (step, (am, am1)) in steps.take(t.count.div_ceil(LANES)).enumerate() {
        let (em, em1) = memberships(t, i, step * LANES, &pow, inv_r);
        for q in 0..LANES {
            am[q] += em[q];
            am1[q] += em1[q];
        }
    }
}

/// Expands `$body` once per [`Power`], with `$pow` bound to the matching `Fn(f64) -> f64`.
macro_rules! with_power {
    ($power:expr, $pow:ident => $body:expr) => {
        match $power {
            Power::One => {
                let $pow = |d: f64| d;
                $body
            }
            Power::Two => {
                let $pow = |d: f64| d * d;
                $body
            }
            Power::Three => {
                let $pow = |d: f64| d * d * d;
                $body
            }
            Power::Real(n) => {
                let $pow = |d: f64| d.powf(n);
                $body
            }
        }
    };
}

fn triangle_rows_generic(
    t: &Templates,
    rows: std::ops::Range<usize>,
    power: Power,
    inv_r: f64,
) -> (f64, f64) {
    with_power!(power, pow => triangle_rows_with(t, rows, pow, inv_r))
}

fn add_row_generic(t: &Templates, i: usize, power: Power, inv_r: f64, acc_m: &mut [f64], acc_m1: &mut [f64]) {
    with_power!(power, pow => add_row_with(t, i, pow, inv_r, acc_m, acc_m1))
}

#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// [`triangle_rows_generic`] on AVX2 and FMA where the CPU has them.
fn triangle_rows(t: &Templates, rows: std::ops::Range<usize>, power: Power, inv_r: f64) -> (f64, f64) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        return unsafe { avx2::triangle_rows(t, rows, power, inv_r) };
    }
    triangle_rows_generic(t, rows, power, inv_r)
}

/// [`add_row_generic`] on AVX2 and FMA where the CPU has them. Allocation-free (the feature tests read a cache).
fn add_row(t: &Templates, i: usize, power: Power, inv_r: f64, acc_m: &mut [f64], acc_m1: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        unsafe { avx2::add_row(t, i, power, inv_r, acc_m, acc_m1) };
        return;
    }
    add_row_generic(t, i, power, inv_r, acc_m, acc_m1)
}

/// The kernel in AVX2 and FMA intrinsics.
#[cfg(target_arch = "x86_64")]
mod avx2;

/// Row bounds of the [`PARTS`] ranges: part p is rows `bounds[p]..bounds[p + 1]`, each holding about
/// 1 / PARTS of the count (count - 1) / 2 pairs.
fn partition(count: usize) -> [usize; PARTS + 1] {
    let total = count * count.saturating_sub(1) / 2;
    let mut bounds = [count; PARTS + 1];
    bounds[0] = 0;
    let (mut p, mut before) = (1, 0);
    for i in 0..count {
        while p < PARTS && before >= total * p / PARTS {
            bounds[p] = i;
            p += 1;
        }
        before += count - 1 - i;
    }
    bounds
}

/// (S_m, S_m+1) over all pairs j > i, on up to `threads` threads; the same bits for any `threads`.
fn pair_sums(t: &Templates, power: Power, inv_r: f64, threads: usize) -> (f64, f64) {
    let bounds = partition(t.count);
    let mut parts = [(0.0, 0.0); PARTS];
    let fill = |first: usize, out: &mut [(f64, f64)]| {
        for (p, o) in (first..).zip(out.iter_mut()) {
            *o = triangle_rows(t, bounds[p]..bounds[p + 1], power, inv_r);
        }
    };
    let threads = threads.clamp(1, PARTS);
    if threads == 1 {
        fill(0, &mut parts);
    } else {
        let per = PARTS.div_ceil(threads);
        std::thread::scope(|s| {
            let mut chunks = parts.chunks_mut(per).enumerate();
            let mine = chunks.next();
            for (c, out) in chunks {
                s.spawn(move || fill(c * per, out));
            }
            if let Some((_, out)) = mine {
                fill(0, out);
            }
        });
    }
    parts.iter().fold((0.0, 0.0), |(a, b), &(pm, pm1)| (a + pm, b + pm1))
}

fn batch_threads(count: usize) -> usize {
    if count * count.saturating_sub(1) / 2 < PARALLEL_MIN_PAIRS {
        return 1;
    }
    std::thread::available_parallelism().map_or(1, |n| n.get())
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

/// FuzzyEn of a whole series (see the module doc). O(N^2) pairs, on every core for N above ~1000;
/// allocates its template buffers. A constant series gives 0 (all templates identical; with a relative
/// r, r = 0 is taken as the limit r -> 0+ of identical templates, membership 1).
pub fn fuzzy_entropy(series: &[f64], params: &FuzzyEnParams) -> Result<f64, ContactError> {
    let r = params.resolve_r(series)?;
    let m = params.m;
    if series.len() < m + 2 {
        return Err(ContactError::SeriesTooShort { len: series.len(), m });
    }
    if r == 0.0 {
        return Ok(0.0);
    }
    let t = Templates::from_series(series, m);
    let (s_m, s_m1) = pair_sums(&t, Power::new(params.n), 1.0 / r, batch_threads(t.count));
    entropy_from_sums(s_m, s_m1, t.count, m, r)
}

/// FuzzyEn over a sliding window of the last `window` samples, updated per sample without allocating.
///
/// Scheme: the window holds M = window - m templates in a ring of slots. For each live template i
/// the estimator keeps acc_k\[i\] = the sum of its memberships with the templates that arrived
/// *after* it, for k = m and m + 1; the pair sum is S_k = sum_i acc_k\[i\]. A new sample creates one
/// template: its memberships with the M - 1 others are added to their acc (it is newer than all of
/// them), and the evicted oldest template simply drops out with its acc, which holds exactly its
/// pairs with the survivors. A push costs 2 (M - 1) memberships instead of M^2 (on the batch form's
/// vector kernel, empty slots contributing exactly 0), and S_k is re-added from the acc each time,
/// so there is no running subtraction and no drift.
///
/// r must be absolute: with r = k x SD of each window, every pair's membership changes with every
/// sample and no incremental scheme is exact. Freeze a relative tolerance with
/// [`FuzzyEnParams::resolve_r`] on a calibration series (e.g. the alignment phase).
#[derive(Debug, Clone)]
pub struct SlidingFuzzyEn {
    m: usize,
    power: Power,
    r: f64,
    inv_r: f64,
    /// The last m + 1 samples, oldest first once full.
    recent: Vec<f64>,
    seen: usize,
    live: usize,
    next_slot: usize,
    /// The ring of M = window - m templates.
    ring: Templates,
    /// Per slot, padded to `ring.stride` (the padding stays 0).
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
        let ring = Templates::new(m, window - m);
        Ok(Self {
            m,
            power: Power::new(params.n),
            r,
            inv_r: 1.0 / r,
            recent: Vec::with_capacity(m + 1),
            seen: 0,
            live: 0,
            next_slot: 0,
            acc_m: vec![0.0; ring.stride],
            acc_m1: vec![0.0; ring.stride],
            ring,
        })
    }

    /// The window length in samples.
    pub fn window(&self) -> usize {
        self.ring.count + self.m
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
        self.ring.clear();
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
        let big_m = self.ring.count;
        let slot = self.next_slot;
        // The slot's previous occupant (the oldest template) leaves with its acc.
        self.ring.set(slot, &self.recent);
        add_row(&self.ring, slot, self.power, self.inv_r, &mut self.acc_m, &mut self.acc_m1);
        // The newest template has no later partner: its acc restarts at 0 (dropping the self-match).
        self.acc_m[slot] = 0.0;
        self.acc_m1[slot] = 0.0;
        self.live = (self.live + 1).min(big_m);
        self.next_slot = (slot + 1) % big_m;
        if self.live < big_m {
            return Ok(None);
        }
        entropy_from_sums(lane_sum(&self.acc_m), lane_sum(&self.acc_m1), big_m, m, self.r).map(Some)
    }
}

/// Sum of a slice whose length is a multiple of [`LANES`], in lanes (fixed order).
fn lane_sum(v: &[f64]) -> f64 {
    let mut lanes = [0.0; LANES];
    for c in v.chunks_exact(LANES) {
        for q in 0..LANES {
            lanes[q] += c[q];
        }
    }
    lane_total(lanes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The definition written out plainly: row-major templates, each ordered pair's Chebyshev distance,
    /// libm `exp` and `powf`, one sequential sum per dimension.
    fn reference(series: &[f64], m: usize, r: f64, n: f64) -> f64 {
        let count = series.len() - m;
        let template = |i: usize, k: usize| {
            let w = &series[i..i + k];
            let mean = w.iter().sum::<f64>() / k as f64;
            w.iter().map(|v| v - mean).collect::<Vec<_>>()
        };
        let phi = |k: usize| {
            let t: Vec<Vec<f64>> = (0..count).map(|i| template(i, k)).collect();
            let mut s = 0.0;
            for (i, a) in t.iter().enumerate() {
                for (j, b) in t.iter().enumerate() {
                    if i != j {
                        let d = a.iter().zip(b).fold(0.0_f64, |acc, (x, y)| acc.max((x - y).abs()));
                        s += (-d.powf(n) / r).exp();
                    }
                }
            }
            s / (count as f64 * (count as f64 - 1.0))
        };
        phi(m).ln() - phi(m + 1).ln()
    }

    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    /// The worst ulp distance from libm of `exp` over memberships' range, after checking the edges.
    fn check_exp(exp: impl Fn([f64; 4]) -> [f64; 4]) -> u64 {
        // e^x is taken for x <= 0 only; below -708.39 it flushes to 0 (the empty slots' -inf must give
        // exactly 0, or they would leak into the sums).
        let xs: Vec<f64> = (0..=100_000).map(|i| X_FLUSH * i as f64 / 100_000.0).collect();
        let mut worst = 0;
        for x in xs.chunks_exact(4) {
            for (g, v) in exp([x[0], x[1], x[2], x[3]]).iter().zip(x) {
                worst = worst.max(ulps(*g, v.exp()));
            }
        }
        assert_eq!(exp([-708.4, -746.0, f64::NEG_INFINITY, 0.0]), [0.0, 0.0, 0.0, 1.0]);
        assert!(exp([f64::NAN, -0.0, 0.0, 0.0])[0].is_nan());
        worst
    }

    #[test]
    fn exp_within_two_ulp_of_libm_where_memberships_live() {
        let worst = check_exp(exp_lanes::<4>);
        assert!(worst <= 2, "generic: worst error {worst} ulp");
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            let avx2 = |x: [f64; 4]| {
                let mut out = [0.0; 4];
                // SAFETY: the CPU supports AVX2 and FMA, checked just above; loads and stores of 4 lanes.
                unsafe {
                    use std::arch::x86_64::*;
                    _mm256_storeu_pd(out.as_mut_ptr(), avx2::exp(_mm256_loadu_pd(x.as_ptr())));
                }
                out
            };
            let worst = check_exp(avx2);
            assert!(worst <= 2, "AVX2: worst error {worst} ulp");
        }
    }

    #[test]
    fn vector_and_generic_kernels_agree() {
        // The AVX2 path fuses multiply-adds, the generic one does not: each membership within ~2 ulp, the
        // sums (same pairs, same order) within a few 1e-16 relative.
        let series: Vec<f64> =
            (0..700).map(|k| (k as f64 * 0.37).sin() + ((k * 7919) % 113) as f64 * 0.01).collect();
        for m in 1..=3 {
            let t = Templates::from_series(&series, m);
            for power in [Power::One, Power::Two, Power::Three, Power::Real(1.5)] {
                let g = triangle_rows_generic(&t, 0..t.count, power, 1.0 / 0.3);
                let v = triangle_rows(&t, 0..t.count, power, 1.0 / 0.3);
                assert!(
                    (g.0 - v.0).abs() <= 1e-14 * g.0 && (g.1 - v.1).abs() <= 1e-14 * g.1,
                    "{m} {power:?}"
                );
                let (mut am, mut am1) = (vec![0.0; t.stride], vec![0.0; t.stride]);
                let (mut gm, mut gm1) = (vec![0.0; t.stride], vec![0.0; t.stride]);
                add_row(&t, 17, power, 1.0 / 0.3, &mut am, &mut am1);
                add_row_generic(&t, 17, power, 1.0 / 0.3, &mut gm, &mut gm1);
                for (a, g) in am.iter().chain(&am1).zip(gm.iter().chain(&gm1)) {
                    assert!((a - g).abs() <= 2e-15 * g.abs(), "{m} {power:?}: {a} vs {g}");
                }
            }
        }
    }

    #[test]
    fn fixed_dimension_kernels_give_the_general_kernels_bits() {
        // Same operations in the same order, the dimension only known earlier: identical sums.
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            let series: Vec<f64> =
                (0..500).map(|k| (k as f64 * 0.21).cos() + ((k * 31) % 17) as f64 * 0.02).collect();
            for m in 1..=3 {
                let t = Templates::from_series(&series, m);
                // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                let (fixed, general) = unsafe {
                    (
                        avx2::triangle_rows(&t, 0..t.count, Power::Two, 4.0),
                        avx2::triangle_rows_general(&t, 0..t.count, 4.0),
                    )
                };
                assert_eq!(
                    (fixed.0.to_bits(), fixed.1.to_bits()),
                    (general.0.to_bits(), general.1.to_bits()),
                    "m {m}"
                );
            }
        }
    }

    #[test]
    fn fast_kernel_matches_the_plain_definition() {
        // Random walks with noise (a structured series, not only white noise), m = 1..3, n = 1..3 and a
        // non-integer n, r from 0.1 to 0.5 SD; N up to 3000 takes the threaded path. The kernel adds the
        // same memberships as the reference (exp within 2 ulp) in another order: 1e-11 relative is
        // rounding, a missed or double-counted pair moves the value by ~1/N^2 >= 1e-7.
        let mut rng = ChaCha8Rng::seed_from_u64(20);
        let mut checked = 0;
        for &len in &[5usize, 13, 64, 301, 3000] {
            for m in 1..=3 {
                for &n in &[1.0, 2.0, 3.0, 1.5] {
                    if len == 3000 && (m != 2 || n == 1.5) && !(m == 3 && n == 1.0) {
                        continue; // the O(N^2) reference is slow unoptimised: three long cases suffice
                    }
                    if len < m + 2 {
                        continue;
                    }
                    let mut level = 0.0;
                    let series: Vec<f64> = (0..len)
                        .map(|_| {
                            level += rng.random::<f64>() - 0.5;
                            level + rng.random::<f64>()
                        })
                        .collect();
                    let k = rng.random_range(0.1..0.5);
                    let params = FuzzyEnParams { m, r: Tolerance::RelativeSd(k), n };
                    let r = params.resolve_r(&series).unwrap();
                    let want = reference(&series, m, r, n);
                    let got = fuzzy_entropy(&series, &params).unwrap();
                    assert!(
                        (got - want).abs() <= 1e-11 * want.abs().max(1.0),
                        "N {len} m {m} n {n} k {k}: {got} vs {want}"
                    );
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, 4 * 3 * 4 + 4); // four short lengths x every (m, n), four long cases
    }

    #[test]
    fn sum_is_the_same_on_any_number_of_threads() {
        let series: Vec<f64> =
            (0..1500).map(|k| (k as f64 * 0.37).sin() + ((k * 7919) % 113) as f64 * 0.01).collect();
        let t = Templates::from_series(&series, 2);
        let one = pair_sums(&t, Power::Two, 1.0 / 0.1, 1);
        for threads in [2, 3, 8, 64] {
            let many = pair_sums(&t, Power::Two, 1.0 / 0.1, threads);
            assert_eq!((one.0.to_bits(), one.1.to_bits()), (many.0.to_bits(), many.1.to_bits()), "{threads}");
        }
    }

    #[test]
    fn partition_covers_every_row_once_with_balanced_pairs() {
        for count in [2usize, 3, 9, 10, 100, 1998] {
            let b = partition(count);
            assert_eq!((b[0], b[PARTS]), (0, count));
            assert!(b.windows(2).all(|w| w[0] <= w[1]), "{count}: {b:?}");
            if count >= 100 {
                let pairs = |p: usize| (b[p]..b[p + 1]).map(|i| count - 1 - i).sum::<usize>();
                let total = count * (count - 1) / 2;
                for p in 0..PARTS {
                    // Whole rows: a part is off its share by at most one row (< count pairs).
                    assert!(pairs(p).abs_diff(total / PARTS) <= count, "{count} part {p}: {}", pairs(p));
                }
            }
        }
    }
}
