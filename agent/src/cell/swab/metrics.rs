//! The tracking metrics of a swab: force error sums over phase 2 against the (unmodulated) reference, the
//! centroid error D and FuzzyEn means over its pad frames, the pad-measured coverage, and the phase times.
//! Sums are updated in place each cycle; [`TrackingMetrics::finish`] turns them into [`SwabMetrics`].

use super::centroid::PadForces;
use super::SwabError;
use serde::{Deserialize, Serialize};
use swab_common::contact::coverage::{CoverageGrid, GridSpec};

/// Summary numbers of one swab.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SwabMetrics {
    /// Time spent tracking (phase 2), s.
    pub tracking_s: f64,
    /// Whole swab, first cycle to end of retract, s.
    pub total_s: f64,
    /// Alignment (phase 1) time, s.
    pub align_s: f64,
    /// Force error over phase 2 against the (unmodulated) reference: RMSE, MAE, max, N; mean |e| / ref, %.
    pub force_rmse_n: f64,
    pub force_mae_n: f64,
    pub force_max_ae_n: f64,
    pub force_error_pct: f64,
    /// Mean |e| / ref over phase 2 against the reference actually applied (the unmodulated one times the
    /// centroid regulation's force factor), %: what the force loop was asked to hold.
    #[serde(default)]
    pub force_error_applied_pct: f64,
    /// Mean eq. D over phase 2 frames in contact, m.
    pub centroid_error_m: f64,
    /// Mean Fuzzy Entropy of the D series over phase 2.
    pub fuzzy_en: f64,
    /// Pad-measured coverage of the site, % and dose CV.
    pub coverage_pct: f64,
    pub dose_cv: f64,
    /// Roll corrections applied by the centroid regulation.
    pub roll_corrections: u32,
}

/// Running sums over phase 2.
pub(super) struct TrackingMetrics {
    n_track: u64,
    sum_e2: f64,
    sum_abs_e: f64,
    sum_rel_e: f64,
    sum_rel_applied: f64,
    max_abs_e: f64,
    sum_d: f64,
    n_d: u64,
    sum_fuzzy: f64,
    n_fuzzy: u64,
    roll_corrections: u32,
    pub align_s: f64,
    tracking_s: f64,
    coverage: CoverageGrid,
}

impl TrackingMetrics {
    pub fn new() -> Result<Self, SwabError> {
        Ok(Self {
            n_track: 0,
            sum_e2: 0.0,
            sum_abs_e: 0.0,
            sum_rel_e: 0.0,
            sum_rel_applied: 0.0,
            max_abs_e: 0.0,
            sum_d: 0.0,
            n_d: 0,
            sum_fuzzy: 0.0,
            n_fuzzy: 0,
            roll_corrections: 0,
            align_s: 0.0,
            tracking_s: 0.0,
            coverage: CoverageGrid::new(GridSpec::default()).map_err(SwabError::Coverage)?,
        })
    }

    /// A new pad frame during tracking: its D and the FuzzyEn so far, and the frame into the coverage grid
    /// (cells above `cell_floor`, the pad's corner at `pad_origin` in the site frame).
    pub fn pad_frame(
        &mut self,
        d: Option<f64>,
        fuzzy: Option<f64>,
        pad: &PadForces,
        pad_origin: [f64; 2],
        cell_floor: f64,
    ) {
        if let Some(d) = d {
            self.sum_d += d;
            self.n_d += 1;
        }
        if let Some(v) = fuzzy {
            self.sum_fuzzy += v;
            self.n_fuzzy += 1;
        }
        let _ = self.coverage.add_pad_frame(pad, pad_origin, cell_floor, 0.01);
    }

    /// The force error `e` of one tracking cycle against reference `r`.
    pub fn force_error(&mut self, e: f64, r: f64) {
        self.n_track += 1;
        self.sum_e2 += e * e;
        self.sum_abs_e += e.abs();
        self.sum_rel_e += e.abs() / r.abs().max(1e-9);
        self.max_abs_e = self.max_abs_e.max(e.abs());
    }

    /// The same cycle's error against the reference actually applied, `r_applied` (see
    /// [`SwabMetrics::force_error_applied_pct`]).
    pub fn applied_force_error(&mut self, e: f64, r_applied: f64) {
        self.sum_rel_applied += e.abs() / r_applied.abs().max(1e-9);
    }

    /// A roll correction the centroid regulation applied.
    pub fn roll_correction(&mut self) {
        self.roll_corrections += 1;
    }

    /// One tracking cycle of `dt` s completed.
    pub fn tracked(&mut self, dt: f64) {
        self.tracking_s += dt;
    }

    /// The swab's numbers, `total_s` after its first cycle.
    pub fn finish(&mut self, total_s: f64) -> SwabMetrics {
        let n = self.n_track.max(1) as f64;
        let coverage = self.coverage.finish();
        SwabMetrics {
            tracking_s: self.tracking_s,
            total_s,
            align_s: self.align_s,
            force_rmse_n: (self.sum_e2 / n).sqrt(),
            force_mae_n: self.sum_abs_e / n,
            force_max_ae_n: self.max_abs_e,
            force_error_pct: 100.0 * self.sum_rel_e / n,
            force_error_applied_pct: 100.0 * self.sum_rel_applied / n,
            centroid_error_m: if self.n_d > 0 { self.sum_d / self.n_d as f64 } else { 0.0 },
            fuzzy_en: if self.n_fuzzy > 0 { self.sum_fuzzy / self.n_fuzzy as f64 } else { 0.0 },
            coverage_pct: 100.0 * coverage.covered_fraction,
            dose_cv: coverage.dose_cv.unwrap_or(0.0),
            roll_corrections: self.roll_corrections,
        }
    }
}
