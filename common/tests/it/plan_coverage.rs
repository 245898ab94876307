//! Zigzag plans rasterised: full coverage when the spacing is no wider than the sponge, and gaps
//! exactly where the spacing exceeds the footprint.
use swab_common::contact::{CoverageGrid, GridSpec, RectFootprint};
use swab_common::plan::{Axis, Corner, Spacing, ZigzagPlan, ZigzagSpec};

/// Rasterises every 500 Hz set-point of `plan` with a `length x width` footprint at the set-point's
/// pose, dose 1 x dt per footprint.
fn rasterise(plan: &ZigzagPlan, length: f64, width: f64) -> CoverageGrid {
    let mut g =
        CoverageGrid::new(GridSpec { width: plan.spec().width, height: plan.spec().height, cell: 0.001 })
            .unwrap();
    let dt = 1.0 / plan.spec().control_rate_hz;
    for p in plan.setpoints() {
        g.add_footprint(&RectFootprint { x: p.x, y: p.y, yaw: p.yaw, length, width }, dt).unwrap();
    }
    g
}

#[test]
fn spacing_no_wider_than_sponge_covers_everything() {
    let cases: [(Spacing, Axis, Corner, bool, f64, f64); 6] = [
        (Spacing::Overlap(0.2), Axis::X, Corner::XMinYMin, true, 0.025, 0.005),
        (Spacing::Overlap(0.0), Axis::Y, Corner::XMaxYMin, false, 0.025, 0.005),
        (Spacing::Explicit(0.025), Axis::X, Corner::XMaxYMax, false, 0.025, 0.0),
        (Spacing::Explicit(0.02), Axis::Y, Corner::XMinYMax, false, 0.03, 0.009),
        (Spacing::Overlap(0.5), Axis::X, Corner::XMinYMin, false, 0.04, 0.005),
        (Spacing::Overlap(0.1), Axis::Y, Corner::XMaxYMax, true, 0.03, 0.0),
    ];
    for (spacing, axis, corner, second_pass, length, rho) in cases {
        let mut s = ZigzagSpec::default();
        s.spacing = spacing;
        s.stroke_axis = axis;
        s.start_corner = corner;
        s.second_pass = second_pass;
        s.sponge_length = length;
        s.turn_radius = rho;
        s.max_speed = 0.02; // halves the sample count; coverage does not depend on speed
        let plan = ZigzagPlan::new(s.clone()).unwrap();
        let mut g = rasterise(&plan, s.sponge_length, s.sponge_width);
        let r = g.finish();
        assert_eq!(r.covered_cells, r.total_cells, "{spacing:?} {axis:?} {corner:?}: {r:?}");
    }
}

#[test]
fn gaps_appear_exactly_where_spacing_exceeds_footprint() {
    // One pass along x, 20 mm sponge at 20 mm spacing: strokes at y = 10, 30, 50, 70, 90 mm.
    let mut s = ZigzagSpec::default();
    s.sponge_width = 0.02;
    s.sponge_length = 0.02;
    s.spacing = Spacing::Explicit(0.02);
    s.second_pass = false;
    s.turn_radius = 0.005;
    s.max_speed = 0.02;
    let plan = ZigzagPlan::new(s).unwrap();
    // With the real 20 mm footprint: full coverage.
    assert_eq!(rasterise(&plan, 0.02, 0.02).finish().covered_fraction, 1.0);
    // A footprint 16 mm wide (4 mm narrower than the spacing) covers y in [k20 + 2, k20 + 18] mm:
    // rows 0-1, 18-21, 38-41, 58-61, 78-81 and 98-99 (cell centres at j + 0.5 mm) stay bare.
    let mut g = rasterise(&plan, 0.02, 0.016);
    g.finish();
    let bare = |j: usize| !(2..18).contains(&(j % 20));
    // Between the turns (x in [20, 80] mm; the turns' across legs sit at x < 10 + 5 and x > 85 mm)
    // the bare cells are exactly those rows.
    for i in 20..80 {
        for j in 0..100 {
            assert_eq!(g.hits()[j * 100 + i] == 0, bare(j), "cell (x {i}, y {j}) mm");
        }
    }
    // The turns fill the gaps only near the ends: each interior gap (4 rows) is closed over the
    // turn's width at one end only; the outermost 2 mm strips stay bare along the whole length.
    for j in [0usize, 1, 98, 99] {
        assert!((0..100).all(|i| g.hits()[j * 100 + i] == 0), "edge row {j}");
    }
}
