//! The 500 Hz path allocates nothing: a counting global allocator around the per-tick calls
//! (the sliding FuzzyEn push, the pad centroid, the regulator step, coverage footprints).

use swab_common::contact::{
    centroid_error, centroid_pad, CoverageGrid, FuzzyEnParams, GridSpec, PadFrame, RectFootprint,
    RegulationInput, Regulator, RegulatorConfig, SlidingFuzzyEn, Tolerance,
};
use swab_common::plan::{ZigzagPlan, ZigzagSpec};
use swab_test_support::allocations;

#[test]
fn control_tick_path_does_not_allocate() {
    let params = FuzzyEnParams { m: 2, r: Tolerance::Absolute(0.05), n: 2.0 };
    let mut fuzzy = SlidingFuzzyEn::new(256, &params).unwrap();
    let mut reg = Regulator::new(RegulatorConfig::default()).unwrap();
    let mut grid = CoverageGrid::new(GridSpec::default()).unwrap();
    let plan = ZigzagPlan::new(ZigzagSpec::default()).unwrap();
    let mut frame: PadFrame = [[0.0; 16]; 16];
    let mut points = plan.setpoints();
    // 2000 ticks: well past the window filling and several re-summations.
    let mut decisions = 0;
    let (report, counts) = allocations(|| {
        for (k, sp) in points.by_ref().take(2000).enumerate() {
            let (row, col) = ((sp.y / 0.00625) as usize % 16, (sp.x / 0.00625) as usize % 16);
            frame[row][col] = 3.0 + (k % 7) as f64 * 0.1;
            let contact = centroid_pad(&frame, 0.05, 0.5).unwrap();
            let d_mm = contact.centroid().map(|c| centroid_error(&c, sp.x, sp.y).0 * 1e3).unwrap_or(0.0);
            let fuzzy_en = fuzzy.push(d_mm).unwrap();
            let dec = reg
                .step(&RegulationInput { contact, target: [sp.x, sp.y], roll_axis_angle: 0.0, fuzzy_en })
                .unwrap();
            decisions += dec.in_contact as usize;
            grid.add_footprint(
                &RectFootprint { x: sp.x, y: sp.y, yaw: 0.3, length: 0.025, width: 0.025 },
                0.002,
            )
            .unwrap();
            grid.add_pad_frame(&frame, [0.0, 0.0], 0.05, 0.002).unwrap();
            frame[row][col] = 0.0;
        }
        grid.finish()
    });
    assert_eq!(counts.total(), 0, "allocations on the tick path: {counts:?}");
    assert_eq!(decisions, 2000);
    assert!(report.covered_cells > 0);
}
