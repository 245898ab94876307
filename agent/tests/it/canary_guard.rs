//! The canary guard on the cell (`fleet::executor`): a bundle that passed the coordinator's checks but
//! misbehaves on the robot is stopped by the guard before the safety envelope would latch, the swab is redone
//! on the bundle the cell trusts, the cell is not latched, and the stopped bundle stays off this cell.

use ed25519_dalek::SigningKey;
use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::SwabConfig;
use swab_agent::fleet::executor::CellExecutor;
use swab_agent::fleet::{Live, SwabExecutor};
use swab_agent::sim::{SimCellRig, SimConfig};
use swab_common::control::{design_tracking_lqr, DareOptions, TrackingWeights};
use swab_common::linalg::DMat;
use swab_common::models::CellModelSet;
use swab_common::proto::Outcome;

use crate::common::{bench_task, verified_bundle};

#[test]
fn a_misbehaving_canary_is_stopped_by_the_guard_redone_on_the_trusted_bundle_and_does_not_latch() {
    // Seconds of both cores (identification, four swabs): not beside the drivers' wall-clock timing tests.
    let _g = swab_test_support::wall_clock_guard();
    let sim = SimConfig::default();
    let good: CellModelSet = crate::common::ident().models.clone();
    // A refit with the wrong input gain: each region's B of the wrong sign (what a pool of poorly excited
    // closed-loop data can give), with the LQR gains designed for it (same weights). It is self-consistent
    // and its own closed loop is stable, so it passes every check made before signing; on the robot it
    // rolls the wrong way.
    let mut bad = good.clone();
    for r in &mut bad.regions {
        r.b.data.iter_mut().for_each(|v| *v = -*v);
        let m = |d: &DMat| d.to_faer().unwrap();
        let weights = TrackingWeights { q: m(&r.q), q_integral: m(&r.q_integral), r: m(&r.r) };
        let g = design_tracking_lqr(
            m(&r.a).as_ref(),
            m(&r.b).as_ref(),
            m(&r.c).as_ref(),
            &r.z0,
            &r.u0,
            &weights,
            &DareOptions::default(),
        )
        .expect("the wrong model still has an LQR design");
        r.k = DMat::from_faer(g.k.as_ref());
        r.k_r = DMat::from_faer(g.k_r.as_ref());
        r.k_i = DMat::from_faer(g.k_i.as_ref());
    }
    let key = SigningKey::from_bytes(&[3; 32]);
    let (v1, v2) = (verified_bundle(&good, 1, &key), verified_bundle(&bad, 2, &key));
    let rig = SimCellRig::new(sim.clone(), "cell-1").unwrap();
    let mut exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default()).unwrap();
    let live = Live::none();

    // The cell's first bundle runs under its envelope and becomes the one it trusts.
    let first = exec.execute(&bench_task("t-0001", "canary"), Some(&v1), &live);
    assert_eq!(first.outcome, Outcome::Complete, "{:?}", first.fault);
    assert_eq!(first.canary_guard, None);

    // Without a guard, the bad bundle would have the envelope stop the swab and latch the cell.
    let rig = SimCellRig::new(sim.clone(), "cell-1").unwrap();
    let mut unguarded = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default()).unwrap();
    let alone = unguarded.execute(&bench_task("t-0002", "canary"), Some(&v2), &live);
    eprintln!("bad bundle without a guard: {:?} {:?}", alone.outcome, alone.fault);
    assert!(alone.fault.is_some(), "the bad bundle trips the envelope when nothing guards it: {alone:?}");

    // On trial: the guard stops it, the swab is redone on v1 and completes; nothing latches.
    let canary = exec.execute(&bench_task("t-0002", "canary"), Some(&v2), &live);
    let note = canary.canary_guard.clone().expect("the guard stopped the canary");
    eprintln!("canary: {:?} {:?} {note}", canary.outcome, canary.fault);
    assert!(note.contains("under the canary guard on v2") && note.contains("swabbed again on v1"), "{note}");
    assert_eq!(canary.outcome, Outcome::Complete, "the redo on v1 completes: {:?}", canary.fault);
    assert_eq!(canary.fault, None, "a guard stop latches nothing");
    assert!(canary.metrics.is_some(), "the redo's metrics are reported");

    // The stopped bundle stays off this cell: the next task runs on v1 with the reason.
    let next = exec.execute(&bench_task("t-0003", "canary"), Some(&v2), &live);
    assert_eq!(next.outcome, Outcome::Complete, "{:?}", next.fault);
    let why = next.canary_guard.expect("says why it did not run v2");
    assert!(why.contains("stopped by the canary guard on this cell earlier"), "{why}");
}
