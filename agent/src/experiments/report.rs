//! `metrics.json` and `tables.md`: the measured numbers, the paper's targets and a pass/fail per target
//! computed from those numbers.

use super::centroid::{CentroidRow, CentroidStudy};
use super::observables::ObservableRow;
use super::tracking::{TrackingRow, TuningRow};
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
    pub tuning: Vec<TuningRow>,
    pub baselines: Baselines,
    pub saklqr_regions: Vec<RegionSummary>,
    pub centroid_regulation: CentroidStudy,
    pub wet_sponge: WetSponge,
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
        centroid: &CentroidStudy,
        wet_sponge: WetSponge,
    ) -> Self {
        let (p, s) = (ident.pid, ident.smc);
        let baselines = Baselines {
            pid_kp: p.gains.kp,
            pid_ki: p.gains.ki,
            pid_kd: p.gains.kd,
            smc_k1: s.k1,
            smc_k2: s.k2,
            smc_k_s: s.k_s,
            smc_a0: s.a0,
            smc_a1: s.a1,
            smc_b0: s.b0,
            saklqr_r: first_region_weight(ident, |r| &r.r),
            saklqr_q_integral: first_region_weight(ident, |r| &r.q_integral),
        };
        let (force_tracking_preview, force_tracking): (Vec<_>, Vec<_>) =
            force_tracking.into_iter().partition(|r| r.controller == super::tracking::PREVIEW_CONTROLLER);
        let targets = targets(&observables, &force_tracking, &centroid.regulated);
        let all_targets_pass = targets.iter().all(|t| t.pass);
        Self {
            observables,
            observables_horizon,
            force_tracking,
            force_tracking_preview,
            tuning,
            baselines,
            saklqr_regions: region_summaries(ident),
            centroid_regulation: centroid.clone(),
            wet_sponge,
            characterization: None,
            targets,
            all_targets_pass,
        }
    }
}

/// The paper's targets checked against the measured numbers.
pub fn targets(
    observables: &[ObservableRow],
    tracking: &[TrackingRow],
    regulated: &CentroidRow,
) -> Vec<TargetCheck> {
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
        let (Some(k), pid, smc) = (find("sa-klqr"), find("pid"), find("smc")) else { continue };
        for (name, base, factor) in [("PID", pid, 0.65), ("SMC", smc, 0.77)] {
            let Some(base) = base else { continue };
            let ratio = k.rmse_n / base.rmse_n;
            out.push(TargetCheck {
                target: format!("{shape} {hz} Hz: SA-KLQR RMSE <= {factor} x {name}'s, SA-KLQR completes"),
                measured: format!(
                    "{:.3} N vs {:.3} N (ratio {ratio:.3}){}",
                    k.rmse_n,
                    base.rmse_n,
                    if k.complete { "" } else { "; SA-KLQR did not complete" }
                ),
                pass: k.complete && ratio.is_finite() && ratio <= factor,
            });
        }
    }
    let c = regulated;
    let done = if c.complete { "" } else { " (run incomplete)" };
    out.push(TargetCheck {
        target: "centroid regulation: centroid error <= 0.8 cm".into(),
        measured: format!("{:.3} cm{done}", c.centroid_error_cm),
        pass: c.complete && c.centroid_error_cm <= 0.8,
    });
    out.push(TargetCheck {
        target: "centroid regulation: coverage >= 97 %".into(),
        measured: format!("{:.1} %{done}", c.coverage_pct),
        pass: c.complete && c.coverage_pct >= 97.0,
    });
    out.push(TargetCheck {
        target: "centroid regulation: force error <= 3 %".into(),
        measured: format!("{:.2} %{done}", c.force_error_pct),
        pass: c.complete && c.force_error_pct <= 3.0,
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
         start value; errors in N over the tracking phase. MaxAE, RMSE and MAE are of the FSR reading (what the cell \
         and the paper measure); the true RMSE is of the simulator's contact force, what the surface felt — a loop \
         that chases the sensor's noise scores lower on the first and higher on the second. \"At roll-rate limit\": \
         the share of cycles whose commanded roll moved by the envelope's roll-rate limit or more (for the \
         baselines, more is clamped by the envelope); high at 0.5 Hz means a chattering command. `sa-klqr-preview` is SA-KLQR \
         with the constrained reference preview on (same models and weights, 15-step horizon); it is not the \
         default law, and the targets are checked on `sa-klqr`.\n"
    );
    let _ = writeln!(
        s,
        "| controller | reference | f (Hz) | MaxAE (N) | RMSE (N) | MAE (N) | true RMSE (N) | at roll-rate limit (%) | \
         complete |\n|---|---|---|---|---|---|---|---|---|"
    );
    for r in m.force_tracking.iter().chain(&m.force_tracking_preview) {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} | {}{} |",
            r.controller,
            r.reference,
            r.frequency_hz,
            r.max_ae_n,
            r.rmse_n,
            r.mae_n,
            r.true_rmse_n,
            r.rate_limited_pct,
            yes(r.complete),
            r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
        );
    }
    let b = &m.baselines;
    let _ = writeln!(
        s,
        "\n### Tuning (same effort for every controller)\n\nStarting points: PID by Ziegler–Nichols from a relay experiment \
         at 10 N; SMC designed on a nominal second-order model fitted to the identification runs by the \
         state-variable-filter method (error poles at the model's natural frequency, critically damped); SA-KLQR \
         with the identification's LQR weights. Fine-tuning: one scale s from the same grid per controller — every \
         PID and SMC gain times s, SA-KLQR's integral weight Q_I s^2 — on a separate 1 Hz sine over the same span (2 s), \
         keeping the lowest RMSE among the runs that complete (the starting point is kept if none does).\n"
    );
    let _ = writeln!(s, "| controller | gain scale | RMSE (N) | complete |\n|---|---|---|---|");
    for r in &m.tuning {
        let _ = writeln!(
            s,
            "| {} | {} | {:.3} | {}{} |",
            r.controller,
            r.gain_scale,
            r.rmse_n,
            yes(r.complete),
            r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
        );
    }
    let _ = writeln!(
        s,
        "\nKept: PID kp {:.4e}, ki {:.4e}, kd {:.4e}; SMC k1 {:.4e}, k2 {:.4e}, k_s {:.4e} (nominal a0 {:.4e}, a1 {:.4e}, b0 {:.4e}); SA-KLQR Q_I {:.4e} (R {:.4e}).",
        b.pid_kp, b.pid_ki, b.pid_kd, b.smc_k1, b.smc_k2, b.smc_k_s, b.smc_a0, b.smc_a1, b.smc_b0, b.saklqr_q_integral, b.saklqr_r
    );
    let _ = writeln!(s, "\n## 3. Centroid regulation (full zigzag, SA-KLQR)\n");
    let _ = writeln!(
        s,
        "| run | centroid error (cm) | coverage (%) | force error (%) | completion (s) | distortion events | complete |\n|---|---|---|---|---|---|---|"
    );
    for (name, r) in
        [("standard", &m.centroid_regulation.standard), ("regulated", &m.centroid_regulation.regulated)]
    {
        let _ = writeln!(
            s,
            "| {name} | {:.3} | {:.1} | {:.2} | {:.2} | {} | {}{} |",
            r.centroid_error_cm,
            r.coverage_pct,
            r.force_error_pct,
            r.completion_s,
            r.distortion_events,
            yes(r.complete),
            r.fault.as_ref().map_or(String::new(), |f| format!(" ({f})"))
        );
    }
    let w = &m.wet_sponge;
    let _ = writeln!(
        s,
        "\n## 4. Wet-sponge prediction\n\nCombined-lifting model identified on wet-sponge (wetness 0.9) excitation runs, \
         scored on held-out wet runs at other force levels with a splash (wetness jump) mid-run. Force {} cycles ahead; \
         MSE in N^2, MAE in N.\n\n| horizon | MSE (N^2) | R^2 | MAE (N) | samples |\n|---|---|---|---|---|\n\
         | {} steps | {:.5} | {:.4} | {:.4} | {} |\n| 1 step | {:.6} | {:.5} | {:.4} | |",
        w.horizon, w.horizon, w.mse, w.r2, w.mae, w.samples, w.one_step_mse, w.one_step_r2, w.one_step_mae
    );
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
