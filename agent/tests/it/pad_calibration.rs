//! The pad's per-cell calibration (`[hardware] pad_calibration`) reaches the swab loop: the fleet executor
//! converts every pad frame with it, so coverage and the pressure centroid are measured in calibrated units.

use ed25519_dalek::SigningKey;
use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::SwabConfig;
use swab_agent::drivers::calibration::PadCalibration;
use swab_agent::fleet::executor::CellExecutor;
use swab_agent::fleet::{Live, SwabExecutor};
use swab_agent::hal::PAD_CELLS;
use swab_agent::identify::{identify, IdentifyConfig};
use swab_agent::sim::SimCellRig;
use swab_agent::sim::SimConfig;
use swab_common::models::CellModelSet;
use swab_common::proto::Outcome;

use crate::common::{bench_task, verified_bundle};

#[test]
fn a_pad_calibration_that_sees_nothing_leaves_no_coverage_and_the_default_covers_the_site() {
    let sim = SimConfig::default();
    let models: CellModelSet = identify(&sim, &IdentifyConfig::default()).expect("identified").models;
    let bundle = verified_bundle(&models, 1, &SigningKey::from_bytes(&[3; 32]));
    let run = |cal: Option<PadCalibration>| {
        let rig = SimCellRig::new(sim.clone(), "cell-1").unwrap();
        let exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default()).unwrap();
        let mut exec = match cal {
            Some(c) => exec.with_pad_calibration(c),
            None => exec,
        };
        // The same task id: the simulated cell is seeded by it, so both swabs see the same physics.
        exec.execute(&bench_task("t-0001", "cal"), Some(&bundle), &Live::none())
    };

    let plain = run(None);
    assert_eq!(plain.outcome, Outcome::Complete, "{:?}", plain.fault);
    let plain = plain.metrics.expect("metrics");
    assert!(plain.coverage_pct >= 95.0, "the loop's default gain measures the site: {plain:?}");

    // Every cell's offset at the top of the 12-bit range: the calibrated pad reads zero everywhere. The
    // force loop runs on the FSR, so the swab still completes, but the pad measures no contact at all.
    let blind =
        PadCalibration::new([[0.01; PAD_CELLS]; PAD_CELLS], [[4095.0; PAD_CELLS]; PAD_CELLS]).unwrap();
    let out = run(Some(blind));
    assert!(out.fault.is_none(), "{:?}", out.fault);
    let m = out.metrics.expect("metrics");
    assert_eq!(m.coverage_pct, 0.0, "the calibration reached the loop: {m:?}");
}
