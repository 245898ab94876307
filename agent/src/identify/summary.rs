//! What `swab-agent identify` shows a commissioning engineer: the plan before the arm moves ([`plan`], also
//! the whole output of `--dry-run`) and the judgement after it ([`summary`]: fit quality per region, the
//! closed-loop margins, the baselines' source, and what to redo).

use super::*;

/// Held-out one-step R^2 below which a region's run should be redone.
pub const MIN_REGION_R2: f64 = 0.8;
/// Closed-loop spectral radius above which a region's loop is called slow (its error decays by less than
/// 1 % per cycle, a time constant over 0.2 s at 500 Hz).
pub const SLOW_RADIUS: f64 = 0.99;

/// The runs identification will make, with what the arm does in each.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub lines: Vec<String>,
    /// Time the arm is in contact, s (presses, excitation, the relay), without the approaches.
    pub contact_s: f64,
}

impl std::fmt::Display for Plan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for l in &self.lines {
            writeln!(f, "{l}")?;
        }
        writeln!(f, "about {:.0} s in contact", self.contact_s)
    }
}

/// The plan for `cfg` on a bench: every run, the forces and roll amplitudes, what the operator does between
/// passes on a real cell (`real`: the sponge's wetness is theirs to set).
pub fn plan(cfg: &IdentifyConfig, control_period_s: f64, real: bool, safety_max_force_n: f64) -> Plan {
    let mut lines = Vec::new();
    let press = cfg.press_s;
    let each = press + cfg.excitation_s;
    lines.push(format!(
        "each run: straight line at 5 cm/s to 1 cm above the site, descend at 1 cm/s to first contact (0.8 N, \
         at most 3 cm), press {press:.1} s with a slow roll loop to the run's force, excite {:.1} s, retract",
        cfg.excitation_s
    ));
    for (pass, w) in cfg.wetness.iter().enumerate() {
        if real {
            lines.push(format!(
                "pass {}: the sponge as the operator prepared it (plan wetness {w})",
                pass + 1
            ));
        }
        for f in &cfg.forces_n {
            lines.push(format!(
                "  PRBS run at {f:.1} N, wetness {w}: roll +-{:.1} mrad, held {} cycles",
                cfg.prbs_amplitude_rad * 1e3,
                cfg.prbs_hold_cycles
            ));
        }
        for _ in 0..cfg.sweep_runs {
            lines.push(format!(
                "  sweep, wetness {w}: force set-point {:.1}..{:.1} N, roll PRBS +-{:.1} mrad",
                cfg.sweep_range_n[0],
                cfg.sweep_range_n[1],
                cfg.sweep_prbs_amplitude_rad * 1e3
            ));
        }
    }
    let relay_s = cfg.relay_max_cycles as f64 * control_period_s;
    lines.push(format!("relay experiment at 10.0 N: roll +-30 mrad, at most {relay_s:.0} s"));
    let sweep_top = if cfg.sweep_runs > 0 { cfg.sweep_range_n[1] } else { 0.0 };
    let largest = cfg.forces_n.iter().copied().fold(sweep_top.max(10.0), f64::max);
    lines.push(format!(
        "largest force asked {largest:.1} N; the safety envelope stops and retracts at {safety_max_force_n:.1} N"
    ));
    let runs = (cfg.wetness.len() * (cfg.forces_n.len() + cfg.sweep_runs)) as f64;
    Plan { lines, contact_s: runs * each + press + relay_s }
}

/// The judgement of an identification: per region its held-out fit and closed-loop margin, the PID's
/// source, and what to redo (empty when nothing).
pub fn summary(id: &Identified) -> Result<(String, Vec<String>), IdentifyError> {
    use std::fmt::Write as _;
    let radii = id.models.closed_loop_radii()?;
    let mut out = String::new();
    let mut redo = Vec::new();
    let _ = writeln!(
        out,
        "{:>8} {:>10} {:>10} {:>7} {:>10} {:>10}",
        "F N", "roll rad", "RMSE N", "R^2", "radius", "margin"
    );
    for (r, rho) in id.models.regions.iter().zip(&radii) {
        let _ = writeln!(
            out,
            "{:>8.1} {:>10.3} {:>10.3} {:>7.3} {:>10.5} {:>10.5}",
            r.centre[0],
            r.centre[1],
            r.validation_rmse_n,
            r.validation_r2,
            rho,
            1.0 - rho
        );
        if r.validation_r2.is_nan() || r.validation_r2 < MIN_REGION_R2 {
            redo.push(format!(
                "region at {:.1} N: held-out R^2 {:.3} < {MIN_REGION_R2}: redo its run with a longer excitation_s \
                 or a larger prbs_amplitude_rad (check the sponge is seated on the pad)",
                r.centre[0], r.validation_r2
            ));
        }
        if *rho > SLOW_RADIUS {
            redo.push(format!(
                "region at {:.1} N: closed-loop radius {rho:.5} > {SLOW_RADIUS}: slow force loop; raise q_integral \
                 or lower r_roll_increment and identify again",
                r.centre[0]
            ));
        }
    }
    let source = match id.pid_source {
        UltimateSource::Relay => "the relay experiment",
        UltimateSource::FittedModel => "the fitted model (the relay gave no consistent cycle)",
    };
    let g = id.pid.gains;
    let _ = writeln!(out, "PID baseline from {source}: kp {:.3e}, ki {:.3e}, kd {:.3e}", g.kp, g.ki, g.kd);
    Ok((out, redo))
}

#[cfg(test)]
mod tests {
    use super::*;

    // The plan names every run and adds up the contact time: 2 wetness passes x (6 PRBS runs + 3 sweeps)
    // x (8 s press + 8 s excitation), one more press for the relay and its 20000 cycles at 2 ms (40 s).
    #[test]
    fn the_plan_lists_every_run_and_the_time_in_contact() {
        let cfg = IdentifyConfig::default();
        let p = plan(&cfg, 0.002, true, 25.0);
        let text = p.to_string();
        assert_eq!(text.matches("PRBS run at").count(), 12, "{text}");
        assert_eq!(text.matches("sweep, wetness").count(), 6, "{text}");
        assert_eq!(text.matches("the sponge as the operator prepared it").count(), 2, "{text}");
        assert!(text.contains("largest force asked 13.5 N"), "{text}");
        assert!((p.contact_s - (18.0 * 16.0 + 8.0 + 40.0)).abs() < 1e-9, "{}", p.contact_s);
        // The simulated cell has no operator passes.
        assert!(!plan(&cfg, 0.002, false, 25.0).to_string().contains("operator"));
    }

    #[test]
    fn settings_that_would_waste_the_runs_are_refused_by_name() {
        let bad = [
            IdentifyConfig { forces_n: vec![], ..IdentifyConfig::default() },
            IdentifyConfig { forces_n: vec![4.0, 30.0], ..IdentifyConfig::default() },
            IdentifyConfig { press_s: 0.1, ..IdentifyConfig::default() },
            IdentifyConfig { prbs_amplitude_rad: 0.2, ..IdentifyConfig::default() },
        ];
        let names = ["forces_n", "30 N", "press_s", "prbs_amplitude_rad"];
        for (cfg, name) in bad.iter().zip(names) {
            let err = check_config(cfg).unwrap_err().to_string();
            assert!(err.contains(name), "{err}");
        }
        assert!(check_config(&IdentifyConfig::default()).is_ok());
    }
}
