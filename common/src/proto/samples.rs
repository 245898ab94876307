//! Sample records for a food-safety audit, on `swab/_coord/samples` and `swab/_coord/sites`: each swab's
//! chain of custody, its quality verdict with the reasons, the lab results entered later, the follow-up
//! round proposed after a positive, and each site's history and trend.

use serde::{Deserialize, Serialize};

use super::{finite, validate_id, DispatchRoundRequest, Outcome, ProtoError, ResultMetrics, Site, Validate};

wire_messages!(SampleCommandRequest, SitesQuery);

/// What the lab found on a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LabVerdict {
    Positive,
    Negative,
}

impl LabVerdict {
    pub fn as_str(self) -> &'static str {
        match self {
            LabVerdict::Positive => "positive",
            LabVerdict::Negative => "negative",
        }
    }
}

/// One lab result as entered by an operator; a later entry for the same sample amends it (both stay on
/// record, the newest is in force).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct LabResult {
    pub verdict: LabVerdict,
    /// What was tested for or found, e.g. "Listeria monocytogenes".
    pub organism: String,
    #[serde(default)]
    pub note: String,
    /// The enrolled operator who entered it.
    pub entered_by: String,
    /// Unix ms.
    pub entered_at_ms: u64,
}

/// What a sample request asks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "command", rename_all = "snake_case")]
pub enum SampleCommand {
    /// One sample's record.
    Show { sample_id: String },
    /// Every result's record, of one round or all, in task and attempt order.
    List {
        #[serde(default)]
        round_id: Option<String>,
    },
    /// Enters what the lab found (an operator's act: sealed and audited).
    LabResult {
        sample_id: String,
        verdict: LabVerdict,
        organism: String,
        #[serde(default)]
        note: String,
    },
    /// The follow-up round a positive sample calls for, proposed (not dispatched).
    FollowUp { sample_id: String },
}

/// Query on `swab/_coord/samples`; the reply is a [`SampleCommandReply`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SampleCommandRequest {
    pub proto: u32,
    pub command: SampleCommand,
}

/// The longest organism name or note a lab result may carry.
pub const LAB_TEXT_MAX: usize = 500;

fn sample_id_ok(sample_id: &str) -> Result<(), ProtoError> {
    if sample_id.is_empty() || sample_id.len() > 200 {
        return Err(ProtoError::BadField { field: "sample_id", why: "must be 1 to 200 characters".into() });
    }
    Ok(())
}

impl Validate for SampleCommandRequest {
    fn validate(&self) -> Result<(), ProtoError> {
        match &self.command {
            SampleCommand::Show { sample_id } | SampleCommand::FollowUp { sample_id } => {
                sample_id_ok(sample_id)
            }
            SampleCommand::List { round_id } => {
                round_id.as_deref().map_or(Ok(()), |r| validate_id("round_id", r))
            }
            SampleCommand::LabResult { sample_id, organism, note, .. } => {
                sample_id_ok(sample_id)?;
                if organism.trim().is_empty() || organism.len() > LAB_TEXT_MAX {
                    return Err(ProtoError::BadField {
                        field: "organism",
                        why: format!("name what the lab tested for (1-{LAB_TEXT_MAX} characters)"),
                    });
                }
                if note.len() > LAB_TEXT_MAX {
                    return Err(ProtoError::BadField {
                        field: "note",
                        why: format!("{} characters, at most {LAB_TEXT_MAX}", note.len()),
                    });
                }
                Ok(())
            }
        }
    }
}

/// One criterion of a swab's quality.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum QualityCriterion {
    /// The swab ran to its end.
    Complete,
    /// Share of the site's pad cells touched, percent, at least the limit.
    Coverage,
    /// Force RMSE against the target, percent of the target, at most the limit.
    ForceBand,
    /// Mean centroid error, mm, at most the limit.
    Centroid,
}

/// One criterion checked: what was measured against which limit, and whether it passed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct QualityCheck {
    pub criterion: QualityCriterion,
    pub pass: bool,
    /// Absent when nothing was measured (a swab cut short before its metrics).
    pub measured: Option<f64>,
    pub limit: Option<f64>,
    /// The reason in words, with units.
    pub reason: String,
}

/// The swab-quality verdict: it passes when every check does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SwabQuality {
    pub pass: bool,
    pub checks: Vec<QualityCheck>,
}

/// Who handled a sample and when: the chain of custody.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Custody {
    pub sample_id: String,
    pub round_id: String,
    pub task_id: String,
    pub attempt: u32,
    pub plant: String,
    /// The robot cell that collected it.
    pub cell: String,
    pub site_id: String,
    /// The model bundle the cell swabbed with.
    pub bundle_version: Option<u64>,
    /// Unix ms the swab started (absent for one never started).
    pub started_at_ms: Option<u64>,
    /// Unix ms the swab ended: the sampling time.
    pub collected_at_ms: u64,
    /// Unix ms the coordinator stored the result.
    pub received_at_ms: u64,
    /// The enrolled operator who dispatched the round (absent for rounds stored before this was recorded).
    pub dispatched_by: Option<String>,
}

/// A sample's record: custody, the swab as measured, its quality verdict and its lab results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SampleRecord {
    pub custody: Custody,
    /// The site as registered (absent when removed since).
    pub site: Option<Site>,
    pub tool_type: String,
    pub target_force_n: f64,
    pub outcome: Outcome,
    pub metrics: Option<ResultMetrics>,
    pub quality: SwabQuality,
    /// Not the task's result in force: a later attempt's result replaced it, or the coordinator had
    /// re-dispatched this attempt before it arrived.
    pub superseded: bool,
    /// Lab results, oldest first; the last is in force.
    pub lab: Vec<LabResult>,
}

impl SampleRecord {
    /// The lab result in force.
    pub fn lab_result(&self) -> Option<&LabResult> {
        self.lab.last()
    }
}

/// The follow-up round after a positive: the site and its neighbours (the other sites of its plant in the
/// same hygienic zone), with the positive sample's tool, force and plan, for the manager to dispatch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FollowUpProposal {
    pub sample_id: String,
    pub reason: String,
    /// Dispatching it twice is refused: its round id is fixed by the sample.
    pub request: DispatchRoundRequest,
}

/// Reply of `samples`: the records asked for, and the follow-up proposal for `follow_up`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SampleCommandReply {
    pub samples: Vec<SampleRecord>,
    #[serde(default)]
    pub follow_up: Option<FollowUpProposal>,
}

/// Query on `swab/_coord/sites`: the sites of a plant (or all), of one zone (or all), each with its last
/// `last` samples; the reply is a [`SitesReply`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SitesQuery {
    pub proto: u32,
    #[serde(default)]
    pub plant: Option<String>,
    #[serde(default)]
    pub zone: Option<u8>,
    /// How many of each site's newest samples to return and take the trend over (1-100).
    pub last: usize,
}

impl Validate for SitesQuery {
    fn validate(&self) -> Result<(), ProtoError> {
        if let Some(p) = &self.plant {
            validate_id("plant", p)?;
        }
        if let Some(z) = self.zone {
            if !(1..=4).contains(&z) {
                return Err(ProtoError::BadField {
                    field: "zone",
                    why: format!("{z} is not a hygienic zone 1-4"),
                });
            }
        }
        if !(1..=100).contains(&self.last) {
            return Err(ProtoError::BadField {
                field: "last",
                why: format!("{} is outside 1-100", self.last),
            });
        }
        Ok(())
    }
}

/// One sample in a site's history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SiteSample {
    pub sample_id: String,
    pub round_id: String,
    pub collected_at_ms: u64,
    pub quality_pass: bool,
    pub coverage_pct: Option<f64>,
    pub force_rmse_n: Option<f64>,
    /// The lab result in force.
    pub lab: Option<LabVerdict>,
    pub organism: Option<String>,
}

/// A site's trend over the samples listed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SiteTrend {
    pub samples: usize,
    pub quality_passed: usize,
    pub positives: usize,
    pub mean_coverage_pct: Option<f64>,
    /// Least-squares slope of coverage over the samples in sampling order, percent per sample (absent
    /// below two measured samples).
    pub coverage_slope_pct: Option<f64>,
    pub mean_force_rmse_n: Option<f64>,
}

/// A site with its history, newest sample first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SiteHistory {
    pub plant: String,
    pub site: Site,
    pub samples: Vec<SiteSample>,
    pub trend: SiteTrend,
}

impl SiteTrend {
    /// The trend of samples given newest first.
    pub fn of(samples: &[SiteSample]) -> SiteTrend {
        let coverage: Vec<f64> = samples.iter().rev().filter_map(|s| s.coverage_pct).collect();
        let rmse: Vec<f64> = samples.iter().filter_map(|s| s.force_rmse_n).collect();
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        SiteTrend {
            samples: samples.len(),
            quality_passed: samples.iter().filter(|s| s.quality_pass).count(),
            positives: samples.iter().filter(|s| s.lab == Some(LabVerdict::Positive)).count(),
            mean_coverage_pct: mean(&coverage),
            coverage_slope_pct: slope(&coverage),
            mean_force_rmse_n: mean(&rmse),
        }
    }
}

/// Ordinary least-squares slope of `y` against its index 0, 1, ...: cov(x, y) / var(x).
fn slope(y: &[f64]) -> Option<f64> {
    if y.len() < 2 {
        return None;
    }
    let n = y.len() as f64;
    let mean_x = (n - 1.0) / 2.0;
    let mean_y = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, v) in y.iter().enumerate() {
        let dx = i as f64 - mean_x;
        sxy += dx * (v - mean_y);
        sxx += dx * dx;
    }
    let s = sxy / sxx;
    finite("coverage_slope_pct", s).ok().map(|_| s)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SitesReply {
    pub sites: Vec<SiteHistory>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::{decode, encode, PROTO_VERSION};

    fn sample(coverage: Option<f64>, lab: Option<LabVerdict>) -> SiteSample {
        SiteSample {
            sample_id: "s".into(),
            round_id: "r".into(),
            collected_at_ms: 0,
            quality_pass: coverage.is_some_and(|c| c >= 85.0),
            coverage_pct: coverage,
            force_rmse_n: coverage.map(|_| 0.5),
            lab,
            organism: None,
        }
    }

    #[test]
    fn a_lab_result_must_name_the_organism() {
        let r = |organism: &str| SampleCommandRequest {
            proto: PROTO_VERSION,
            command: SampleCommand::LabResult {
                sample_id: "p-c-t-0".into(),
                verdict: LabVerdict::Positive,
                organism: organism.into(),
                note: String::new(),
            },
        };
        assert_eq!(decode::<SampleCommandRequest>(&encode(&r("Listeria"))).unwrap(), r("Listeria"));
        let e = decode::<SampleCommandRequest>(&encode(&r("  "))).unwrap_err();
        assert!(matches!(e, ProtoError::BadField { field: "organism", .. }), "{e}");
        let e = decode::<SampleCommandRequest>(&encode(&r(&"x".repeat(501)))).unwrap_err();
        assert!(matches!(e, ProtoError::BadField { field: "organism", .. }), "{e}");
    }

    #[test]
    fn sites_queries_are_bounded() {
        let q = |zone, last| SitesQuery { proto: PROTO_VERSION, plant: Some("p1".into()), zone, last };
        assert!(decode::<SitesQuery>(&encode(&q(Some(2), 10))).is_ok());
        assert!(decode::<SitesQuery>(&encode(&q(Some(5), 10))).is_err());
        assert!(decode::<SitesQuery>(&encode(&q(None, 0))).is_err());
        assert!(decode::<SitesQuery>(&encode(&q(None, 101))).is_err());
    }

    #[test]
    fn the_trend_counts_positives_and_fits_the_coverage_slope_oldest_first() {
        // Newest first: coverage fell 99 -> 95 -> 91 over three samples: -4 % per sample.
        let s = vec![
            sample(Some(91.0), Some(LabVerdict::Positive)),
            sample(None, None),
            sample(Some(95.0), Some(LabVerdict::Negative)),
            sample(Some(99.0), None),
        ];
        let t = SiteTrend::of(&s);
        assert_eq!((t.samples, t.quality_passed, t.positives), (4, 3, 1));
        assert!((t.coverage_slope_pct.unwrap() + 4.0).abs() < 1e-12, "{t:?}");
        assert!((t.mean_coverage_pct.unwrap() - 95.0).abs() < 1e-12);
        assert_eq!(SiteTrend::of(&s[..1]).coverage_slope_pct, None);
    }
}
