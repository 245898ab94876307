//! The swab-quality verdict: was the swab good enough for its lab result to stand for the site?
//!
//! A swab passes when it ran to its end and its coverage, force tracking and centroid error are no worse
//! than the paper's baseline without centroid regulation (Table "Performance Comparison With and Without
//! the Centroid-Based Fuzzy Force Regulation Algorithm": coverage 85 %, average force error 10 %, centroid
//! error 2.5 cm). The regulated controller reaches 97 %, 3 % and 0.8 cm there, so a swab failing these
//! limits points at a fault, a worn tool or a mis-registered site, not at ordinary spread.

use swab_common::proto::{Outcome, QualityCheck, QualityCriterion, ResultMetrics, SwabQuality};

/// The limits a swab is held to (defaults: the paper's unregulated baseline, see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QualityCriteria {
    /// Least share of the site's pad cells touched, percent.
    pub min_coverage_pct: f64,
    /// Largest force RMSE, percent of the target force.
    pub max_force_rmse_pct: f64,
    /// Largest mean centroid error, mm.
    pub max_centroid_error_mm: f64,
}

impl Default for QualityCriteria {
    fn default() -> Self {
        Self { min_coverage_pct: 85.0, max_force_rmse_pct: 10.0, max_centroid_error_mm: 25.0 }
    }
}

impl QualityCriteria {
    /// Checks one swab at `target_force_n`: every criterion with what was measured, and the verdict.
    pub fn verdict(
        &self,
        outcome: &Outcome,
        metrics: Option<&ResultMetrics>,
        target_force_n: f64,
    ) -> SwabQuality {
        let complete = match outcome {
            Outcome::Complete => QualityCheck {
                criterion: QualityCriterion::Complete,
                pass: true,
                measured: None,
                limit: None,
                reason: "ran to its end".into(),
            },
            Outcome::Incomplete { reason } | Outcome::HandedBack { reason } => QualityCheck {
                criterion: QualityCriterion::Complete,
                pass: false,
                measured: None,
                limit: None,
                reason: format!("cut short: {reason}"),
            },
        };
        let unmeasured = |criterion| QualityCheck {
            criterion,
            pass: false,
            measured: None,
            limit: None,
            reason: "not measured".into(),
        };
        let mut checks = vec![complete];
        match metrics {
            None => checks.extend(
                [QualityCriterion::Coverage, QualityCriterion::ForceBand, QualityCriterion::Centroid]
                    .map(unmeasured),
            ),
            Some(m) => {
                let c = m.coverage_pct;
                checks.push(QualityCheck {
                    criterion: QualityCriterion::Coverage,
                    pass: c >= self.min_coverage_pct,
                    measured: Some(c),
                    limit: Some(self.min_coverage_pct),
                    reason: format!("coverage {c:.1} % (at least {:.1} %)", self.min_coverage_pct),
                });
                let pct = 100.0 * m.force_rmse_n / target_force_n;
                checks.push(QualityCheck {
                    criterion: QualityCriterion::ForceBand,
                    pass: pct.is_finite() && pct <= self.max_force_rmse_pct,
                    measured: Some(pct),
                    limit: Some(self.max_force_rmse_pct),
                    reason: format!(
                        "force RMSE {:.2} N = {pct:.1} % of {target_force_n:.1} N (at most {:.1} %)",
                        m.force_rmse_n, self.max_force_rmse_pct
                    ),
                });
                let e = m.centroid_error_mm;
                checks.push(QualityCheck {
                    criterion: QualityCriterion::Centroid,
                    pass: e <= self.max_centroid_error_mm,
                    measured: Some(e),
                    limit: Some(self.max_centroid_error_mm),
                    reason: format!(
                        "centroid error {e:.1} mm (at most {:.1} mm)",
                        self.max_centroid_error_mm
                    ),
                });
            }
        }
        SwabQuality { pass: checks.iter().all(|c| c.pass), checks }
    }
}

/// The failed checks' reasons, joined: what a table or a report prints beside a failed verdict.
pub fn failed_reasons(q: &SwabQuality) -> String {
    q.checks.iter().filter(|c| !c.pass).map(|c| c.reason.as_str()).collect::<Vec<_>>().join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(coverage_pct: f64, force_rmse_n: f64, centroid_error_mm: f64) -> ResultMetrics {
        ResultMetrics { coverage_pct, force_rmse_n, centroid_error_mm, fuzzy_en: 0.3, duration_s: 90.0 }
    }

    #[test]
    fn a_regulated_swab_passes_and_each_limit_fails_alone() {
        let q = QualityCriteria::default();
        let ok = q.verdict(&Outcome::Complete, Some(&metrics(97.0, 0.24, 8.0)), 8.0);
        assert!(ok.pass, "{ok:?}");
        assert_eq!(ok.checks.len(), 4);
        // 0.9 N against 8 N is 11.25 %: outside the 10 % band.
        for (m, failing) in [
            (metrics(84.9, 0.24, 8.0), QualityCriterion::Coverage),
            (metrics(97.0, 0.9, 8.0), QualityCriterion::ForceBand),
            (metrics(97.0, 0.24, 25.1), QualityCriterion::Centroid),
        ] {
            let v = q.verdict(&Outcome::Complete, Some(&m), 8.0);
            assert!(!v.pass);
            let failed: Vec<_> = v.checks.iter().filter(|c| !c.pass).map(|c| c.criterion).collect();
            assert_eq!(failed, vec![failing], "{v:?}");
        }
        let band = q.verdict(&Outcome::Complete, Some(&metrics(97.0, 0.9, 8.0)), 8.0);
        assert!(failed_reasons(&band).contains("11.2 % of 8.0 N"), "{}", failed_reasons(&band));
    }

    #[test]
    fn a_faulted_swab_fails_with_its_fault_and_keeps_what_was_measured() {
        let q = QualityCriteria::default();
        let fault = Outcome::Incomplete { reason: "force 22.0 N over the 20 N limit".into() };
        let v = q.verdict(&fault, Some(&metrics(41.0, 6.5, 3.0)), 10.0);
        assert!(!v.pass);
        assert!(v.checks[0].reason.contains("22.0 N"), "{:?}", v.checks[0]);
        assert_eq!(v.checks[1].measured, Some(41.0));
        let none = q.verdict(&fault, None, 10.0);
        assert!(none.checks.iter().skip(1).all(|c| c.measured.is_none() && c.reason == "not measured"));
    }
}
