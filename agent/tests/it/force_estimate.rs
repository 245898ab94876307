//! The wetness-aware force estimate in the loop: on a soaked sponge the FSR, calibrated at the
//! identification's wetness, holds the true contact force off its reference; the estimate learns that
//! bias from the pad and the same law holds the true force.

use swab_agent::cell::estimate::ForceEstimateConfig;
use swab_agent::cell::swab::{ForceReference, Phase, SwabConfig};
use swab_agent::experiments::tracking::{law, run_case_with};
use swab_agent::sim::SimConfig;

use crate::common::ident;

/// Mean true-force error (true - reference) over the last 1.5 s of a 3 s hold at 8 N, N.
fn held_error(sim: &SimConfig, estimate: bool) -> f64 {
    let id = ident();
    let mut cfg = SwabConfig::default();
    cfg.centroid_regulation = false;
    cfg.force_estimate = ForceEstimateConfig::default();
    cfg.force_estimate.enabled = estimate;
    let run = run_case_with(sim, id, law(id, "pid-ff").unwrap(), ForceReference::Constant(8.0), 3.0, cfg)
        .expect("the hold runs");
    assert!(run.outcome.complete(), "fault {:?} in {:?}", run.outcome.fault, run.outcome.last_phase);
    let track: Vec<_> = run.outcome.trace.iter().filter(|r| r.phase == Phase::Track).collect();
    let t_end = track.last().expect("tracking rows").t_s;
    let (sum, n) = track
        .iter()
        .zip(&run.true_force_n)
        .filter(|(r, f)| r.t_s >= t_end - 1.5 && f.is_finite())
        .fold((0.0, 0usize), |(s, n), (r, f)| (s + f - r.force_ref_n, n + 1));
    assert!(n > 500, "{n} samples");
    sum / n as f64
}

#[test]
fn the_force_estimate_removes_a_soaked_sponges_bias() {
    let mut soaked = SimConfig::default();
    soaked.tool.initial_wetness = 1.0;
    let off = held_error(&soaked, false);
    let on = held_error(&soaked, true);
    // The soaked sponge over-registers on the FSR: held at 8 N as calibrated, the surface feels ~0.5 N less
    // (the README's soaked-sponge rows); the pad-corrected estimate brings the mean within the splash
    // target's 0.1 N, which the ~0.03 N of FSR noise and the estimate's ~0.05 N wander leave room for.
    assert!(off < -0.25, "FSR only: {off:+.3} N");
    assert!(on.abs() < 0.1, "estimate: {on:+.3} N (FSR only {off:+.3} N)");
}
