//! Seeded, reproducible RBF centre placement and width rules.
//!
//! Data are row-major arrays of standardised points. Every random choice draws from a `ChaCha8Rng`
//! seeded by the caller, so the same data and seed give bit-identical centres on every machine.

use super::KoopmanError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How RBF centres are placed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Placement {
    /// k-means++ seeding (Arthur & Vassilvitskii 2007) refined by at most `iters` Lloyd iterations.
    KMeansPlusPlus { iters: usize },
    /// Uniform samples of the data's bounding box.
    RangeSampling,
    /// The means of a diagonal-covariance Gaussian mixture fitted by EM ([`gmm_em`]).
    Gmm { iters: usize },
}

/// How RBF widths `w` in `exp(-|s - c|^2 / w^2)` are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum WidthRule {
    /// One fixed width.
    Fixed(f64),
    /// `factor` times the median distance between distinct centres (a common kernel heuristic).
    MedianCentreDistance { factor: f64 },
    /// Per centre: `factor * sqrt(2 * mean per-coordinate variance)` of its cluster (k-means) or component
    /// (GMM); `factor = 1` makes the RBF the component's own Gaussian shape, `w^2 = 2 sigma^2`.
    ClusterSpread { factor: f64 },
}

/// Placed centres and, where the method has clusters, each cluster's mean per-coordinate variance.
#[derive(Debug, Clone, PartialEq)]
pub struct Placed {
    pub centres: Vec<f64>,
    pub spread: Option<Vec<f64>>,
}

/// A diagonal-covariance Gaussian mixture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gmm {
    pub dims: usize,
    pub weights: Vec<f64>,
    /// Row-major `k x dims`.
    pub means: Vec<f64>,
    /// Row-major `k x dims` diagonal variances.
    pub variances: Vec<f64>,
    /// Mean log-likelihood per point at the last iteration.
    pub log_likelihood: f64,
    pub iterations: usize,
}

fn check_data(data: &[f64], dims: usize, k: usize) -> Result<usize, KoopmanError> {
    let rows = super::row_count("centre data", data, dims)?;
    super::check_finite("centre data", data, dims)?;
    if k == 0 {
        return Err(KoopmanError::InvalidParameter { name: "k", reason: "need at least one centre".into() });
    }
    if rows < k {
        return Err(KoopmanError::TooFewSamples { samples: rows as u64, needed: k });
    }
    Ok(rows)
}

fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Places `k` centres on `data` (rows of `dims`).
pub fn place(
    data: &[f64],
    dims: usize,
    k: usize,
    placement: Placement,
    seed: u64,
) -> Result<Placed, KoopmanError> {
    match placement {
        Placement::KMeansPlusPlus { iters } => kmeans_pp(data, dims, k, iters, seed),
        Placement::RangeSampling => {
            let rows = check_data(data, dims, k)?;
            let mut lo = vec![f64::INFINITY; dims];
            let mut hi = vec![f64::NEG_INFINITY; dims];
            for r in data.chunks_exact(dims).take(rows) {
                for i in 0..dims {
                    lo[i] = lo[i].min(r[i]);
                    hi[i] = hi[i].max(r[i]);
                }
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let centres = (0..k * dims)
                .map(|j| {
                    let i = j % dims;
                    if hi[i] > lo[i] {
                        rng.random_range(lo[i]..hi[i])
                    } else {
                        lo[i]
                    }
                })
                .collect();
            Ok(Placed { centres, spread: None })
        }
        Placement::Gmm { iters } => {
            let g = gmm_em(data, dims, k, iters, 1e-8, seed)?;
            let spread =
                g.variances.chunks_exact(dims).map(|v| v.iter().sum::<f64>() / dims as f64).collect();
            Ok(Placed { centres: g.means, spread: Some(spread) })
        }
    }
}

/// k-means++ seeding then Lloyd iterations until assignments stop changing or `iters` is reached.
pub fn kmeans_pp(
    data: &[f64],
    dims: usize,
    k: usize,
    iters: usize,
    seed: u64,
) -> Result<Placed, KoopmanError> {
    let rows = check_data(data, dims, k)?;
    let pt = |r: usize| &data[r * dims..(r + 1) * dims];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centres = Vec::with_capacity(k * dims);
    centres.extend_from_slice(pt(rng.random_range(0..rows)));
    let mut d2: Vec<f64> = (0..rows).map(|r| dist2(pt(r), &centres[..dims])).collect();
    for _ in 1..k {
        let total: f64 = d2.iter().sum();
        let r = if total > 0.0 {
            // D^2 sampling: pick a point with probability proportional to its squared distance.
            let mut target = rng.random_range(0.0..total);
            let mut pick = rows - 1;
            for (i, d) in d2.iter().enumerate() {
                if target < *d {
                    pick = i;
                    break;
                }
                target -= d;
            }
            pick
        } else {
            rng.random_range(0..rows)
        };
        let c = pt(r).to_vec();
        for (i, d) in d2.iter_mut().enumerate() {
            *d = d.min(dist2(pt(i), &c));
        }
        centres.extend_from_slice(&c);
    }
    let mut assign = vec![usize::MAX; rows];
    let mut sums = vec![0.0; k * dims];
    let mut counts = vec![0usize; k];
    for _ in 0..iters.max(1) {
        let mut changed = false;
        for (r, a) in assign.iter_mut().enumerate() {
            let best = nearest(&centres, dims, pt(r)).0;
            if *a != best {
                *a = best;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        sums.fill(0.0);
        counts.fill(0);
        for (r, &a) in assign.iter().enumerate() {
            counts[a] += 1;
            for (s, v) in sums[a * dims..(a + 1) * dims].iter_mut().zip(pt(r)) {
                *s += v;
            }
        }
        for c in 0..k {
            // An emptied cluster keeps its centre (Lloyd's usual fallback).
            if counts[c] > 0 {
                for i in 0..dims {
                    centres[c * dims + i] = sums[c * dims + i] / counts[c] as f64;
                }
            }
        }
    }
    for (r, a) in assign.iter_mut().enumerate() {
        *a = nearest(&centres, dims, pt(r)).0;
    }
    let mut var = vec![0.0; k];
    counts.fill(0);
    for (r, &a) in assign.iter().enumerate() {
        counts[a] += 1;
        var[a] += dist2(pt(r), &centres[a * dims..(a + 1) * dims]) / dims as f64;
    }
    let global = var.iter().sum::<f64>() / rows as f64;
    let spread = var
        .iter()
        .zip(&counts)
        .map(|(v, &c)| if c > 1 && *v > 0.0 { v / c as f64 } else { global.max(1e-12) })
        .collect();
    Ok(Placed { centres, spread: Some(spread) })
}

fn nearest(centres: &[f64], dims: usize, p: &[f64]) -> (usize, f64) {
    centres.chunks_exact(dims).map(|c| dist2(c, p)).enumerate().fold((0, f64::INFINITY), |best, (i, d)| {
        if d < best.1 {
            (i, d)
        } else {
            best
        }
    })
}

/// EM for a diagonal-covariance Gaussian mixture (Bishop, PRML sec. 9.2), initialised by k-means++
/// (seeded); stops when the mean log-likelihood improves by less than `tol` or after `iters` iterations.
/// Variances are floored at `1e-6` of the data's mean variance so a component cannot collapse on a point.
pub fn gmm_em(
    data: &[f64],
    dims: usize,
    k: usize,
    iters: usize,
    tol: f64,
    seed: u64,
) -> Result<Gmm, KoopmanError> {
    let rows = check_data(data, dims, k)?;
    let init = kmeans_pp(data, dims, k, 10, seed)?;
    let mut means = init.centres;
    let mut mean_all = vec![0.0; dims];
    for r in data.chunks_exact(dims) {
        for (m, v) in mean_all.iter_mut().zip(r) {
            *m += v / rows as f64;
        }
    }
    let var_all: f64 =
        data.chunks_exact(dims).map(|r| dist2(r, &mean_all) / dims as f64).sum::<f64>() / rows as f64;
    let floor = 1e-6 * var_all.max(1e-12);
    let mut variances: Vec<f64> = init
        .spread
        .unwrap_or_else(|| vec![var_all; k])
        .iter()
        .flat_map(|v| std::iter::repeat_n(v.max(floor), dims))
        .collect();
    let mut weights = vec![1.0 / k as f64; k];
    let mut resp = vec![0.0; rows * k];
    let mut ll_prev = f64::NEG_INFINITY;
    let mut ll = f64::NEG_INFINITY;
    let mut it = 0;
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    while it < iters.max(1) {
        it += 1;
        // E step, in log space with the log-sum-exp shift for stability.
        ll = 0.0;
        for (r, p) in data.chunks_exact(dims).enumerate() {
            let row = &mut resp[r * k..(r + 1) * k];
            for c in 0..k {
                let mu = &means[c * dims..(c + 1) * dims];
                let var = &variances[c * dims..(c + 1) * dims];
                let mut lp = weights[c].max(1e-300).ln();
                for i in 0..dims {
                    lp -= 0.5 * (ln2pi + var[i].ln() + (p[i] - mu[i]).powi(2) / var[i]);
                }
                row[c] = lp;
            }
            let mx = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = row.iter().map(|l| (l - mx).exp()).sum();
            let lse = mx + sum.ln();
            ll += lse;
            row.iter_mut().for_each(|l| *l = (*l - lse).exp());
        }
        ll /= rows as f64;
        // M step.
        for c in 0..k {
            let nk: f64 = (0..rows).map(|r| resp[r * k + c]).sum();
            if nk < 1e-10 {
                continue; // a dead component keeps its parameters
            }
            weights[c] = nk / rows as f64;
            for i in 0..dims {
                let m = (0..rows).map(|r| resp[r * k + c] * data[r * dims + i]).sum::<f64>() / nk;
                means[c * dims + i] = m;
            }
            for i in 0..dims {
                let m = means[c * dims + i];
                let v =
                    (0..rows).map(|r| resp[r * k + c] * (data[r * dims + i] - m).powi(2)).sum::<f64>() / nk;
                variances[c * dims + i] = v.max(floor);
            }
        }
        if (ll - ll_prev).abs() < tol {
            break;
        }
        ll_prev = ll;
    }
    Ok(Gmm { dims, weights, means, variances, log_likelihood: ll, iterations: it })
}

/// Widths for placed centres by `rule`.
pub fn widths(placed: &Placed, dims: usize, rule: WidthRule) -> Result<Vec<f64>, KoopmanError> {
    let bad = |f: f64| !(f.is_finite() && f > 0.0);
    match rule {
        WidthRule::Fixed(w) => {
            if bad(w) {
                return Err(KoopmanError::InvalidParameter {
                    name: "width",
                    reason: format!("{w} is not positive"),
                });
            }
            Ok(vec![w])
        }
        WidthRule::MedianCentreDistance { factor } => {
            if bad(factor) {
                return Err(KoopmanError::InvalidParameter {
                    name: "width factor",
                    reason: format!("{factor} is not positive"),
                });
            }
            let c: Vec<&[f64]> = placed.centres.chunks_exact(dims).collect();
            let mut d: Vec<f64> = Vec::new();
            for i in 0..c.len() {
                for j in i + 1..c.len() {
                    let v = dist2(c[i], c[j]).sqrt();
                    if v > 0.0 {
                        d.push(v);
                    }
                }
            }
            if d.is_empty() {
                return Err(KoopmanError::InvalidParameter {
                    name: "width rule",
                    reason: "median centre distance needs two distinct centres".into(),
                });
            }
            d.sort_by(f64::total_cmp);
            Ok(vec![factor * d[d.len() / 2]])
        }
        WidthRule::ClusterSpread { factor } => {
            if bad(factor) {
                return Err(KoopmanError::InvalidParameter {
                    name: "width factor",
                    reason: format!("{factor} is not positive"),
                });
            }
            let spread = placed.spread.as_ref().ok_or(KoopmanError::InvalidParameter {
                name: "width rule",
                reason: "cluster spread needs a clustering placement (k-means++ or GMM)".into(),
            })?;
            Ok(spread.iter().map(|v| factor * (2.0 * v).sqrt().max(1e-6)).collect())
        }
    }
}
