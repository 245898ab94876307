//! `metrics.json` and `tables.md`: the measured numbers, the paper's targets and a pass/fail per target
//! computed from those numbers.

use super::centroid::{CentroidRow, CentroidStudy};
use super::observables::ObservableRow;
use super::robustness::{RobustnessRow, SplashRow};
use super::tracking::{TrackingRow, TuningRow, BASELINES};
use super::wet::WetSponge;
use crate::identify::Identified;
use crate::sim::characterize::{CharacterizeFiles, CharacterizeSummary};
use serde::Serialize;
use std::fmt::Write;

/// The sensor characterisation's summary and where its files are.
#[derive(Debug, Clone, Serialize)]
pub struct Characterization {
    pub summary: CharacterizeSummary,
    pub csv: String,
    pub svg: String,
}

impl Characterization {
    pub fn new(summary: CharacterizeSummary, files: &CharacterizeFiles) -> Self {
        let name =
            |p: &std::path::Path| p.file_name().map_or(String::new(), |n| n.to_string_lossy().into_owned());
        Self { summary, csv: name(&files.csv), svg: name(&files.svg) }
    }
}

/// The tuned baselines' gains.
#[derive(Debug, Clone, Serialize)]
pub struct Baselines {
    pub pid_kp: f64,
    pub pid_ki: f64,
    pub pid_kd: f64,
    /// Where the PID's (and `pid-ff`'s) starting point came from: "relay" or "fitted-model".
    pub pid_source: crate::identify::UltimateSource,
    pub pid_ff_kp: f64,
    pub pid_ff_ki: f64,
    pub pid_ff_kd: f64,
    pub pid_ff_lead_s: f64,
    /// `pid-ff`'s feedforward: (force N, roll rad) of the identified operating points.
    pub pid_ff_feedforward: Vec<(f64, f64)>,
    pub smc_k1: f64,
    pub smc_k2: f64,
    pub smc_k_s: f64,
    pub smc_a0: f64,
    pub smc_a1: f64,
    pub smc_b0: f64,
    /// SA-KLQR's LQR input weight R (the same in every region).
    pub saklqr_r: f64,
    /// SA-KLQR's LQR weight of the force-error integral Q_I after tuning (the same in every region).
    pub saklqr_q_integral: f64,
    /// SA-KLQR's roll-increment bound after tuning, rad per cycle.
    pub saklqr_du_max: f64,
}

/// One SA-KLQR region as designed: centre (F N, theta rad), the augmented closed loop's spectral radius and
/// the model-derived reference preview (a1 dt s, a2 dt^2 s^2; `swab_common::control::lqr`).
#[derive(Debug, Clone, Serialize)]
pub struct RegionSummary {
    pub centre: Vec<f64>,
    pub spectral_radius: f64,
    pub preview_s: f64,
    pub preview_s2: f64,
}

/// The regions of the identified model set (empty if it does not build, which identification already
/// rules out).
pub fn region_summaries(ident: &Identified) -> Vec<RegionSummary> {
    let dt = ident.models.control_period_s;
    let Ok((ctrl, _, _)) = ident.models.build() else { return Vec::new() };
    ident
        .models
        .regions
        .iter()
        .zip(ctrl.region_gains())
        .map(|(r, g)| RegionSummary {
            centre: r.centre.clone(),
            spectral_radius: g.dare.spectral_radius,
            preview_s: g.preview_steps.first().copied().unwrap_or(0.0) * dt,
            preview_s2: g.preview_steps2.first().copied().unwrap_or(0.0) * dt * dt,
        })
        .collect()
}

/// One of the paper's targets, checked.
#[derive(Debug, Clone, Serialize)]
pub struct TargetCheck {
    pub target: String,
    pub measured: String,
    pub pass: bool,
}

/// Everything `metrics.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    /// Held-out force prediction, `observables_horizon` cycles ahead; RMSE and MAE in N.
    pub observables: Vec<ObservableRow>,
    pub observables_horizon: usize,
    /// The paper's three controllers ("sa-klqr", "pid", "smc").
    pub force_tracking: Vec<TrackingRow>,
    /// SA-KLQR with the constrained reference preview ("sa-klqr-preview"), kept apart so `force_tracking`
    /// holds exactly the paper's controllers.
    pub force_tracking_preview: Vec<TrackingRow>,
    /// Every law identified and tuned on this cell, run on mismatched ones.
    pub robustness: Vec<RobustnessRow>,
    /// A +0.4 wetness splash while holding 8 N.
    pub splash: Vec<SplashRow>,
    /// Every law on a soaked sponge, the loop on the force estimate and on the FSR as calibrated.
    pub soaked_sponge: Vec<super::wet::SoakedRow>,
    pub tuning: Vec<TuningRow>,
    pub baselines: Baselines,
    pub saklqr_regions: Vec<RegionSummary>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centroid_regulation: Option<CentroidStudy>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wet_sponge: Option<WetSponge>,
    pub characterization: Option<Characterization>,
    pub targets: Vec<TargetCheck>,
    pub all_targets_pass: bool,
}

/// A scalar LQR weight of the first region (the same in every region), NaN without regions.
fn first_region_weight(
    ident: &Identified,
    weight: impl Fn(&swab_common::models::RegionModel) -> &swab_common::linalg::DMat,
) -> f64 {
    ident.models.regions.first().and_then(|r| weight(r).data.first().copied()).unwrap_or(f64::NAN)
}

impl Metrics {
    pub fn new(
        ident: &Identified,
        observables: Vec<ObservableRow>,
        observables_horizon: usize,
        tuning: Vec<TuningRow>,
        force_tracking: Vec<TrackingRow>,
        centroid: Option<&CentroidStudy>,
        wet_sponge: Option<WetSponge>,
    ) -> Self {
        let (p, s, ff) = (ident.pid, ident.smc, &ident.pid_ff);
        let baselines = Baselines {
            pid_kp: p.gains.kp,
            pid_ki: p.gains.ki,
            pid_kd: p.gains.kd,
            pid_source: ident.pid_source,
            pid_ff_kp: ff.pid.gains.kp,
            pid_ff_ki: ff.pid.gains.ki,
            pid_ff_kd: ff.pid.gains.kd,
            pid_ff_lead_s: ff.lead_s,
            pid_ff_feedforward: ff.feedforward.clone(),
            smc_k1: s.k1,
            smc_k2: s.k2,
            smc_k_s: s.k_s,
            smc_a0: s.a0,
            smc_a1: s.a1,
            smc_b0: s.b0,
            saklqr_r: first_region_weight(ident, |r| &r.r),
            saklqr_q_integral: first_region_weight(ident, |r| &r.q_integral),
            saklqr_du_max: ident.models.settings.u_max.first().copied().unwrap_or(f64::NAN),
        };
        let (force_tracking_preview, force_tracking): (Vec<_>, Vec<_>) =
            force_tracking.into_iter().partition(|r| r.controller == super::tracking::PREVIEW_CONTROLLER);
        let mut targets = targets(&observables, &force_tracking);
        if let Some(c) = centroid {
            targets.extend(centroid_targets(&c.standard, &c.regulated));
            targets.extend(coverage_case_targets(&c.coverage_case));
        }
        let all_targets_pass = targets.iter().all(|t| t.pass);
        Self {
            observables,
            observables_horizon,
            force_tracking,
            force_tracking_preview,
            robustness: Vec::new(),
            splash: Vec::new(),
            soaked_sponge: Vec::new(),
            tuning,
            baselines,
            saklqr_regions: region_summaries(ident),
            centroid_regulation: centroid.cloned(),
            wet_sponge,
            characterization: None,
            targets,
            all_targets_pass,
        }
    }
}

impl Metrics {
    /// Adds the mismatch and splash results and their targets.
    pub fn set_robustness(&mut self, robustness: Vec<RobustnessRow>, splash: Vec<SplashRow>) {
        self.targets.extend(robustness_targets(&robustness, &splash));
        self.all_targets_pass = self.targets.iter().all(|t| t.pass);
        self.robustness = robustness;
        self.splash = splash;
    }

    /// Adds the soaked-sponge rows.
    pub fn set_soaked(&mut self, rows: Vec<super::wet::SoakedRow>) {
        self.soaked_sponge = rows;
    }
}

/// Mismatch: SA-KLQR completes every case within 2x its nominal true-force RMSE; splash: back within 0.1 N
/// of the reference 0.5 s after it.
pub fn robustness_targets(robustness: &[RobustnessRow], splash: &[SplashRow]) -> Vec<TargetCheck> {
    let mut out = Vec::new();
    let k: Vec<&RobustnessRow> = robustness.iter().filter(|r| r.controller == "sa-klqr").collect();
    if !k.is_empty() {
        let worst = k.iter().max_by(|a, b| a.ratio.total_cmp(&b.ratio)).expect("non-empty");
        let incomplete = k.iter().filter(|r| !r.complete).count();
        out.push(TargetCheck {
            target: "mismatched cells: SA-KLQR completes every case within 2x its nominal true RMSE".into(),
            measured: format!(
                "worst {:.2}x ({} {} {} Hz); {incomplete} of {} incomplete",
                worst.ratio,
                worst.plant,
                worst.reference,
                worst.frequency_hz,
                k.len()
            ),
            pass: incomplete == 0 && k.iter().all(|r| r.ratio.is_finite() && r.ratio <= 2.0),
        });
    }
    if let Some(s) = splash.iter().find(|r| r.controller == "sa-klqr") {
        out.push(TargetCheck {
            target: format!(
                "splash +{}: SA-KLQR on the force estimate, true force within {} N of the reference {} s after it",
                super::robustness::SPLASH_DELTA,
                super::robustness::SPLASH_BAND_N,
                super::robustness::SPLASH_RECOVERY_S
            ),
            measured: format!(
                "mean error after {:+.3} N (before {:+.3} N)",
                s.offset_after_n, s.offset_before_n
            ),
            pass: s.recovered,
        });
    }
    out
}

/// The targets checked against the measured numbers: the observables study and, per tracking case, SA-KLQR's
/// true-force RMSE against the best fair baseline's (<= 1.0x).
pub fn targets(observables: &[ObservableRow], tracking: &[TrackingRow]) -> Vec<TargetCheck> {
    let mut out = Vec::new();
    let best = observables.iter().filter(|r| r.r2.is_finite()).max_by(|a, b| a.r2.total_cmp(&b.r2));
    let combined = observables.iter().find(|r| r.method == "combined");
    out.push(TargetCheck {
        target: "combined lifting best in the observables table, R^2 >= 0.96".into(),
        measured: match (combined, best) {
            (Some(c), Some(b)) => format!("combined R^2 {:.4}; best {} R^2 {:.4}", c.r2, b.method, b.r2),
            _ => "combined lifting not measured".into(),
        },
        pass: matches!((combined, best), (Some(c), Some(b)) if c.method == b.method && c.r2 >= 0.96),
    });
    let mut cases: Vec<(String, f64)> = Vec::new();
    for r in tracking {
        if !cases.iter().any(|(s, h)| *s == r.reference && *h == r.frequency_hz) {
            cases.push((r.reference.clone(), r.frequency_hz));
        }
    }
    for (shape, hz) in cases {
        let find = |c: &str| {
            tracking.iter().find(|r| r.controller == c && r.reference == shape && r.frequency_hz == hz)
        };
        let Some(k) = find("sa-klqr") else { continue };
        // The best baseline that completed, by true-force RMSE.
        let best = BASELINES
            .iter()
            .filter_map(|c| find(c))
            .filter(|r| r.complete && r.true_rmse_n.is_finite())
            .min_by(|a, b| a.true_rmse_n.total_cmp(&b.true_rmse_n));
        let Some(best) = best else { continue };
        let ratio = k.true_rmse_n / best.true_rmse_n;
        out.push(TargetCheck {
            target: format!(
                "{shape} {hz} Hz: SA-KLQR true RMSE <= 1.0 x the best baseline's, SA-KLQR completes"
            ),
            measured: format!(
                "{:.3} N vs {} {:.3} N (ratio {ratio:.3}){}",
                k.true_rmse_n,
                best.controller,
                best.true_rmse_n,
                if k.complete { "" } else { "; SA-KLQR did not complete" }
            ),
            pass: k.complete && ratio.is_finite() && ratio <= 1.0,
        });
    }
    out
}

/// The coverage case (`centroid::coverage_case`): it is one only if regulation off loses coverage (< 90 %);
/// then the four targets of [`centroid_targets`] on it.
pub fn coverage_case_targets(pair: &super::centroid::CentroidPair) -> Vec<TargetCheck> {
    let mut out = vec![TargetCheck {
        target: format!(
            "centroid regulation, coverage case ({}): coverage < 90 % with regulation off",
            pair.case
        ),
        measured: format!("{:.1} %", pair.standard.coverage_pct),
        pass: pair.standard.complete && pair.standard.coverage_pct < 90.0,
    }];
    for mut t in centroid_targets(&pair.standard, &pair.regulated) {
        t.target = t.target.replacen("centroid regulation:", "centroid regulation, coverage case:", 1);
        out.push(t);
    }
    out
}

/// Centroid regulation off -> on: centroid error lower, coverage >= 99 % on, force error (against the
/// reference actually applied) raised by <= 0.5 points, time cost <= 5 %.
pub fn centroid_targets(standard: &CentroidRow, regulated: &CentroidRow) -> Vec<TargetCheck> {
    let mut out = Vec::new();
    let (c, o) = (regulated, standard);
    let done = if c.complete && o.complete { "" } else { " (a run incomplete)" };
    let both = c.complete && o.complete;
    out.push(TargetCheck {
        target: "centroid regulation: centroid error lower with regulation on".into(),
        measured: format!("{:.3} -> {:.3} cm{done}", o.centroid_error_cm, c.centroid_error_cm),
        pass: both && c.centroid_error_cm < o.centroid_error_cm,
    });
    out.push(TargetCheck {
        target: "centroid regulation: coverage >= 99 % with regulation on".into(),
        measured: format!("{:.1} -> {:.1} %{done}", o.coverage_pct, c.coverage_pct),
        pass: both && c.coverage_pct >= 99.0,
    });
    out.push(TargetCheck {
        target: "centroid regulation: force error (against the reference applied) raised by <= 0.5 points"
            .into(),
        measured: format!(
            "{:.2} -> {:.2} % (against the unscaled reference {:.2} -> {:.2} %){done}",
            o.force_error_applied_pct, c.force_error_applied_pct, o.force_error_pct, c.force_error_pct
        ),
        pass: both && c.force_error_applied_pct - o.force_error_applied_pct <= 0.5,
    });
    out.push(TargetCheck {
        target: "centroid regulation: time cost <= 5 %".into(),
        measured: format!("{:.2} -> {:.2} s{done}", o.completion_s, c.completion_s),
        pass: both && c.completion_s <= 1.05 * o.completion_s,
    });
    out
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

/// The Markdown tables.
pub fn tables_md(m: &Metrics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# SA-KLQR experiments on the simulated cell\n");
    let _ = writeln!(
        s,
        "Every number below was measured by `swab-agent experiments`; none is copied from the paper.\n"
    );
    let _ = writeln!(s, "## Targets\n\n| target | measured | pass |\n|---|---|---|");
    for t in &m.targets {
        let _ =
            writeln!(s, "| {} | {} | {} |", t.target, t.measured, if t.pass { "PASS" } else { "**MISS**" });
    }
    let _ = writeln!(
        s,
        "\n## 1. Observables\n\nFSR force predicted {} cycles ({} ms at 500 Hz) ahead from every held-out start (n-step), \
         pooled over the held-out last 25 % of every closed-loop identification sweep (set-point over 1..13.5 N, PRBS on the roll); one-step scores beside. RMSE and MAE in N; R^2 is within-run (each run's variance about its own mean, so the \
         spread between operating points does not inflate it). \
         `dim` is the lifted dimension (for SINDy: the nonzero coefficients kept).\n",
        m.observables_horizon,
        m.observables_horizon * 2
    );
    let _ = writeln!(s, "| method | dim | RMSE (N) | R^2 | MAE (N) | 1-step RMSE (N) | 1-step R^2 | 1-step MAE (N) |\n|---|---|---|---|---|---|---|---|");
    for r in &m.observables {
        let _ = writeln!(
            s,
            "| {} | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.5} | {:.4} |",
            r.method, r.dim, r.rmse, r.r2, r.mae, r.one_step_rmse, r.one_step_r2, r.one_step_mae
        );
    }
    let _ = writeln!(
        s,
        "\n## 2. Force tracking\n\nReference F0 + 10 N (wave + 1) / 2 with F0 = 2 N, two full cycles after alignment to its \
         start value; errors in N over the tracking phase. The true RMSE, first, is of the simulator's contact force — \
         what the surface felt, the primary metric; MaxAE, RMSE and MAE are of the FSR reading (what the cell and \
         the paper measure). \"At roll-rate limit\": the share of cycles whose commanded roll moved by the envelope's \
         roll-rate limit or more. `pid-ff` is PID around a feedforward of the identified operating points, with a \
         reference lead and rate-aware anti-windup. `sa-klqr-preview` is SA-KLQR with the constrained reference \
         preview on (same models and weights, 15-step horizon); the targets are checked on `sa-klqr`.\n"
    );
    let _ = writeln!(
        s,
        "| controller | reference | f (Hz) | true RMSE (N) | MaxAE (N) | RMSE (N) | MAE (N) | at roll-rate limit (%) | \
         complete |\n|---|---|---|---|---|---|---|---|---|"
    );
    for r in m.force_tracking.iter().chain(&m.force_tracking_preview) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} | {}{} |",
            r.controller,
            r.reference,
            r.frequency_hz,
            r.true_rmse_n,
            r.max_ae_n,
            r.rmse_n,
            r.mae_n,
            r.rate_limited_pct,
            yes(r.complete),
            r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
        );
    }
    let b = &m.baselines;
    let _ = writeln!(
        s,
        "\n### Tuning (the same budget for every law)\n\nStarting points: PID by Ziegler–Nichols from the cell's ultimate \
         point (here from the {:?}); `pid-ff` the same PID with a 20 ms lead; SMC designed on a nominal second-order \
         model fitted to the identification runs; SA-KLQR with the identification's weights. Every law then gets \
         the same compass search, {} candidates, over three knobs (multipliers of the start, in this order: PID gain, \
         Ti, Td; `pid-ff` gain, Ti, lead; SMC gain, lambda2, phi; SA-KLQR R, Q_I, increment bound), each scored by \
         its mean true-force RMSE on a 1 Hz sine and a 1.25 Hz triangle (not test references) on a cell with \
         another noise seed; a candidate that does not complete scores infinity.\n",
        b.pid_source,
        m.tuning.iter().filter(|r| r.controller == "sa-klqr").count()
    );
    let _ = writeln!(
        s,
        "| controller | candidate | multipliers | true RMSE (N) | RMSE (N) | complete |\n|---|---|---|---|---|---|"
    );
    for r in &m.tuning {
        let mult: Vec<String> = r.multipliers.iter().map(|v| format!("{v:.3}")).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {:.3} | {}{} |",
            r.controller,
            r.candidate,
            mult.join(", "),
            r.true_rmse_n,
            r.rmse_n,
            yes(r.complete),
            r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
        );
    }
    let _ = writeln!(
        s,
        "\nKept: PID kp {:.4e}, ki {:.4e}, kd {:.4e}; pid-ff kp {:.4e}, ki {:.4e}, kd {:.4e}, lead {:.4} s; SMC k1 {:.4e}, k2 {:.4e}, k_s {:.4e} (nominal a0 {:.4e}, a1 {:.4e}, b0 {:.4e}); SA-KLQR R {:.4e}, Q_I {:.4e}, increment bound {:.4e} rad.",
        b.pid_kp, b.pid_ki, b.pid_kd, b.pid_ff_kp, b.pid_ff_ki, b.pid_ff_kd, b.pid_ff_lead_s, b.smc_k1, b.smc_k2, b.smc_k_s, b.smc_a0, b.smc_a1, b.smc_b0, b.saklqr_r, b.saklqr_q_integral, b.saklqr_du_max
    );
    if !m.robustness.is_empty() {
        let _ = writeln!(
            s,
            "\n### Mismatched cells\n\nIdentified and tuned on this cell, run on a changed one. True-force RMSE (N), and its \
             ratio to the same law's on this cell.\n\n| cell | controller | reference | f (Hz) | true RMSE (N) | ratio | complete |\n|---|---|---|---|---|---|---|"
        );
        for r in &m.robustness {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {:.3} | {:.2} | {}{} |",
                r.plant,
                r.controller,
                r.reference,
                r.frequency_hz,
                r.true_rmse_n,
                r.ratio,
                yes(r.complete),
                r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
            );
        }
    }
    if !m.splash.is_empty() {
        let _ = writeln!(
            s,
            "\n### Splash\n\nHolding {} N, the sponge's wetness jumps by {} one second into tracking, the loop on the force \
             estimate (and, in the last two columns, on the FSR as calibrated). Mean true-force error \
             (true - reference) over the second before, and from {} s after the splash to the end of the hold.\n\n\
             | controller | error before (N) | error after (N) | max error after (N) | within {} N | complete | FSR only: error after (N) | FSR only: max after (N) |\n|---|---|---|---|---|---|---|---|",
            super::robustness::SPLASH_FORCE_N,
            super::robustness::SPLASH_DELTA,
            super::robustness::SPLASH_RECOVERY_S,
            super::robustness::SPLASH_BAND_N
        );
        for r in &m.splash {
            let _ = writeln!(
                s,
                "| {} | {:+.3} | {:+.3} | {:.3} | {} | {}{} | {:+.3} | {:.3} |",
                r.controller,
                r.offset_before_n,
                r.offset_after_n,
                r.max_error_after_n,
                yes(r.recovered),
                yes(r.complete),
                r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})")),
                r.fsr_only_offset_after_n,
                r.fsr_only_max_error_after_n
            );
        }
    }
    if !m.soaked_sponge.is_empty() {
        let _ = writeln!(
            s,
            "\n### Soaked sponge\n\nEvery law on a sponge of wetness {}, the FSR calibrated at the identification's: true-force \
             RMSE and mean error (N), the loop on the force estimate and on the FSR as calibrated.\n\n\
             | controller | case | true RMSE | mean error | FSR only: true RMSE | FSR only: mean error | complete |\n|---|---|---|---|---|---|---|",
            super::wet::SOAKED_WETNESS
        );
        for r in &m.soaked_sponge {
            let _ = writeln!(
                s,
                "| {} | {} {} Hz | {:.3} | {:+.3} | {:.3} | {:+.3} | {} / {} |",
                r.controller,
                r.reference,
                r.frequency_hz,
                r.true_rmse_n,
                r.mean_error_n,
                r.fsr_only_true_rmse_n,
                r.fsr_only_mean_error_n,
                yes(r.complete),
                yes(r.fsr_only_complete)
            );
        }
    }
    if let Some(cr) = &m.centroid_regulation {
        let _ = writeln!(s, "\n## 3. Centroid regulation (full zigzag, SA-KLQR)\n");
        let _ = writeln!(
        s,
        "| run | centroid error (cm) | coverage (%) | force error, applied ref (%) | force error, unscaled ref (%) | completion (s) | distortion events | complete |\n|---|---|---|---|---|---|---|---|"
    );
        let cc = &cr.coverage_case;
        for (name, r) in [
            ("standard".to_string(), &cr.standard),
            ("regulated".to_string(), &cr.regulated),
            (format!("coverage case ({}), standard", cc.case), &cc.standard),
            ("coverage case, regulated".to_string(), &cc.regulated),
        ] {
            let _ = writeln!(
                s,
                "| {name} | {:.3} | {:.1} | {:.2} | {:.2} | {:.2} | {} | {}{} |",
                r.centroid_error_cm,
                r.coverage_pct,
                r.force_error_applied_pct,
                r.force_error_pct,
                r.completion_s,
                r.distortion_events,
                yes(r.complete),
                r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
            );
        }
    }
    if let Some(w) = &m.wet_sponge {
        let _ = writeln!(
        s,
        "\n## 4. Wet-sponge prediction\n\nCombined-lifting model identified on wet-sponge (wetness 0.9) excitation runs, \
         scored on held-out wet runs at other force levels with a splash (wetness jump) mid-run. Force {} cycles ahead; \
         MSE in N^2, MAE in N.\n\n| horizon | MSE (N^2) | R^2 | MAE (N) | samples |\n|---|---|---|---|---|\n\
         | {} steps | {:.5} | {:.4} | {:.4} | {} |\n| 1 step | {:.6} | {:.5} | {:.4} | |",
        w.horizon, w.horizon, w.mse, w.r2, w.mae, w.samples, w.one_step_mse, w.one_step_r2, w.one_step_mae
    );
    }
    if let Some(c) = &m.characterization {
        let _ = writeln!(
            s,
            "\n## 5. Sensor characterisation\n\nEmbedded vs expected ADC ({}, {}): low-force bias {:.0} counts, high-force bias {:+.0} counts, \
             over-registration from {}.",
            c.csv,
            c.svg,
            c.summary.low_force_bias_counts,
            c.summary.high_force_bias_counts,
            c.summary.crossover_force_n.map_or("never".to_string(), |f| format!("{f:.1} N"))
        );
    }
    s
}
