//! Zigzag plans: layout, continuity and limits of the sampled set-points, validation, serde.
use swab_common::plan::{Axis, Corner, LegKind, PlanError, Spacing, ZigzagPlan, ZigzagSpec};

fn spec() -> ZigzagSpec {
    ZigzagSpec::default()
}

#[test]
fn default_plan_layout_and_duration() {
    let plan = ZigzagPlan::new(spec()).unwrap();
    // 25 mm sponge, 20 % overlap -> 20 mm requested; (100 - 25) / 20 = 3.75 -> 4 gaps, 5 strokes of
    // 18.75 mm each way.
    assert_eq!(plan.strokes_per_pass(), [5, 5]);
    assert!((plan.spacing() - 0.02).abs() < 1e-15);
    // Path: 2 x (5 strokes x 75 mm + 4 x (2 quarter arcs of 5 mm + 8.75 mm across)) plus the 90 deg
    // turn-in-place transition (counted as 12.5 mm x pi/2). At 10 mm/s that is 96.5 s of cruise;
    // the rest-to-rest ramps add a little. The paper's regulated swab took 95 s.
    let path = 2.0 * (5.0 * 0.075 + 4.0 * (2.0 * 0.005 * std::f64::consts::FRAC_PI_2 + 0.00875))
        + 0.0125 * std::f64::consts::FRAC_PI_2;
    assert!(plan.duration() > path / 0.01, "{} s", plan.duration());
    assert!(plan.duration() < path / 0.01 + 3.0, "{} s", plan.duration());
    let strokes = plan.segments().iter().filter(|s| matches!(s.kind, LegKind::Stroke(_))).count();
    assert_eq!(strokes, 10);
    assert_eq!(plan.segments().iter().filter(|s| s.kind == LegKind::Transition).count(), 1);
}

/// Samples at 500 Hz and checks the set-points are continuous, within limits and consistent.
fn check_motion(plan: &ZigzagPlan) -> Vec<swab_common::plan::SetPoint> {
    let s = plan.spec();
    let dt = 1.0 / s.control_rate_hz;
    let pts: Vec<_> = plan.setpoints().collect();
    assert!((pts.len() as f64 - (plan.duration() / dt).ceil() - 1.0).abs() <= 1.0);
    let rho = s.turn_radius;
    for w in pts.windows(3) {
        let (a, b, c) = (&w[0], &w[1], &w[2]);
        let step = (b.x - a.x).hypot(b.y - a.y);
        // No jump anywhere (a mis-mapped arc would jump by up to 2 rho): at most v_max dt, plus
        // 1e-9 m for rounding.
        assert!(step <= s.max_speed * dt + 1e-9, "jump of {step} m at t = {}", b.t);
        assert!(b.speed <= s.max_speed + 1e-12 && b.speed >= -1e-12);
        // Velocity is the derivative of position (central difference, O(dt^2 a') error):
        // 1e-4 m/s is 1 % of v_max.
        let (fx, fy) = ((c.x - a.x) / (2.0 * dt), (c.y - a.y) / (2.0 * dt));
        if c.t <= plan.duration() {
            assert!(
                (fx - b.vx).abs() < 1e-4 && (fy - b.vy).abs() < 1e-4,
                "t = {}: ({fx}, {fy}) vs ({}, {})",
                b.t,
                b.vx,
                b.vy
            );
            // Tangential acceleration within a_max (finite difference; 1e-3 m/s^2 slack for the
            // curvature step where a line meets an arc).
            assert!(((c.speed - a.speed) / (2.0 * dt)).abs() <= s.max_accel + 1e-3);
        }
        // Inside the site, plus the turn overhang.
        assert!(b.x >= -rho - 1e-12 && b.x <= s.width + rho + 1e-12);
        assert!(b.y >= -rho - 1e-12 && b.y <= s.height + rho + 1e-12);
        assert_eq!(b.in_turn, b.stroke.is_none() && matches!(plan.segments()[b.leg].kind, LegKind::Turn(_)));
    }
    let (first, last) = (pts.first().unwrap(), pts.last().unwrap());
    assert!(first.speed == 0.0 && last.speed.abs() < 1e-12);
    pts
}

#[test]
fn set_points_are_continuous_and_within_limits() {
    for corner in [Corner::XMinYMin, Corner::XMaxYMin, Corner::XMinYMax, Corner::XMaxYMax] {
        for axis in [Axis::X, Axis::Y] {
            let mut s = spec();
            s.start_corner = corner;
            s.stroke_axis = axis;
            s.sponge_length = 0.03; // a non-square sponge: the two passes differ
            let plan = ZigzagPlan::new(s).unwrap();
            let pts = check_motion(&plan);
            // Starts at the sponge-centre position of the requested corner.
            let (hx, hy) = match axis {
                Axis::X => (0.015, 0.0125),
                Axis::Y => (0.0125, 0.015),
            };
            let (ex, ey) = match corner {
                Corner::XMinYMin => (hx, hy),
                Corner::XMaxYMin => (0.1 - hx, hy),
                Corner::XMinYMax => (hx, 0.1 - hy),
                Corner::XMaxYMax => (0.1 - hx, 0.1 - hy),
            };
            assert!((pts[0].x - ex).abs() < 1e-12 && (pts[0].y - ey).abs() < 1e-12, "{corner:?} {axis:?}");
            // Yaw follows the pass: strokes along x at 0, along y at pi/2.
            let first_yaw = if axis == Axis::X { 0.0 } else { std::f64::consts::FRAC_PI_2 };
            assert_eq!(pts[0].yaw, first_yaw);
            let last_yaw = pts.last().unwrap().yaw;
            assert!((last_yaw - (std::f64::consts::FRAC_PI_2 - first_yaw)).abs() < 1e-12);
            // Every stroke runs the full length: the stroke's set-points reach both centre limits.
            for k in 0..5 {
                let on: Vec<_> = pts.iter().filter(|p| p.stroke == Some(k) && p.pass == 0).collect();
                let along = |p: &&swab_common::plan::SetPoint| if axis == Axis::X { p.x } else { p.y };
                let lo = on.iter().map(along).fold(f64::INFINITY, f64::min);
                let hi = on.iter().map(along).fold(f64::NEG_INFINITY, f64::max);
                // Sampling may miss the exact end by v dt = 20 um.
                assert!((lo - 0.015).abs() < 3e-5 && (hi - 0.085).abs() < 3e-5, "stroke {k}: {lo}..{hi}");
            }
        }
    }
}

#[test]
fn sharp_corners_stop_and_single_pass() {
    let mut s = spec();
    s.turn_radius = 0.0;
    s.second_pass = false;
    let plan = ZigzagPlan::new(s).unwrap();
    assert_eq!(plan.strokes_per_pass(), [5, 0]);
    check_motion(&plan);
    // At rest exactly at every stroke end.
    for seg in plan.segments() {
        let end = plan.at(seg.t0 + seg.profile.duration());
        assert!(end.speed.abs() < 1e-12, "{:?}", seg.kind);
    }
}

#[test]
fn iterator_at_control_rate_matches_at() {
    let plan = ZigzagPlan::new(spec()).unwrap();
    for p in plan.sample(0.01).unwrap().step_by(97) {
        let q = plan.at(p.t);
        assert!((p.x - q.x).abs() < 1e-15 && (p.y - q.y).abs() < 1e-15 && p.leg == q.leg);
    }
    assert!(matches!(plan.sample(0.0), Err(PlanError::InvalidSamplePeriod { .. })));
    assert!(matches!(plan.sample(f64::NAN), Err(PlanError::InvalidSamplePeriod { .. })));
}

#[test]
fn validation_names_the_field() {
    let check = |f: &dyn Fn(&mut ZigzagSpec), want: &dyn Fn(&PlanError) -> bool| {
        let mut s = spec();
        f(&mut s);
        let err = ZigzagPlan::new(s).unwrap_err();
        assert!(want(&err), "{err}");
    };
    check(&|s| s.width = 0.0, &|e| matches!(e, PlanError::NonPositive { field: "width", .. }));
    check(&|s| s.height = -0.1, &|e| matches!(e, PlanError::NonPositive { field: "height", .. }));
    check(&|s| s.sponge_width = 0.0, &|e| matches!(e, PlanError::NonPositive { field: "sponge_width", .. }));
    check(&|s| s.max_jerk = f64::NAN, &|e| matches!(e, PlanError::NonFinite { field: "max_jerk", .. }));
    check(&|s| s.site_origin[1] = f64::INFINITY, &|e| {
        matches!(e, PlanError::NonFinite { field: "site_origin.y", .. })
    });
    check(
        &|s| s.spacing = Spacing::Explicit(0.03),
        &|e| matches!(e, PlanError::SpacingWiderThanSponge { spacing, sponge_width } if *spacing == 0.03 && *sponge_width == 0.025),
    );
    check(&|s| s.spacing = Spacing::Overlap(-0.1), &|e| matches!(e, PlanError::OverlapOutOfRange { .. }));
    check(&|s| s.turn_radius = 0.01, &|e| matches!(e, PlanError::TurnRadiusTooLarge { .. }));
    check(&|s| s.turn_radius = -0.001, &|e| matches!(e, PlanError::Negative { field: "turn_radius", .. }));
    check(&|s| s.sponge_length = 0.1, &|e| {
        matches!(e, PlanError::SpongeLargerThanSite { field: "sponge_length", .. })
    });
    check(&|s| s.sponge_width = 0.2, &|e| {
        matches!(e, PlanError::SpongeLargerThanSite { field: "sponge_width", .. })
    });
    // Site at x in [0.8, 0.9] with 5 mm overhang: past the 0.85 m reach on x_max.
    check(
        &|s| s.site_origin = [0.8, 0.0],
        &|e| matches!(e, PlanError::OutsideReachable { side: "x_max", value, limit } if (*value - 0.905).abs() < 1e-12 && *limit == 0.85),
    );
    // The overhang alone pushes it out: site flush with y_min.
    check(&|s| s.site_origin = [0.0, -0.85], &|e| {
        matches!(e, PlanError::OutsideReachable { side: "y_min", .. })
    });
    check(&|s| s.reachable.x_max = s.reachable.x_min, &|e| matches!(e, PlanError::EmptyReachableBox { .. }));
}

#[test]
fn plans_serialise_as_their_spec_and_validate_on_the_way_in() {
    let mut s = spec();
    s.start_corner = Corner::XMaxYMin;
    s.spacing = Spacing::Explicit(0.02);
    let plan = ZigzagPlan::new(s.clone()).unwrap();
    let json = serde_json::to_string(&plan).unwrap();
    let back: ZigzagPlan = serde_json::from_str(&json).unwrap();
    assert_eq!(back, plan);
    assert_eq!(back.spec(), &s);
    // A spec deserialises with defaults for missing fields.
    let partial: ZigzagSpec = serde_json::from_str(r#"{"width": 0.08, "second_pass": false}"#).unwrap();
    assert_eq!(partial.width, 0.08);
    assert_eq!(partial.height, 0.1);
    // Tampered plans are refused with the plan's own error.
    let bad = json.replace("\"width\":0.1", "\"width\":-0.1");
    assert_ne!(bad, json);
    let err = serde_json::from_str::<ZigzagPlan>(&bad).unwrap_err().to_string();
    assert!(err.contains("`width` must be > 0"), "{err}");
    let unknown = json.replacen('{', "{\"speed_of_light\":1,", 1);
    assert!(serde_json::from_str::<ZigzagPlan>(&unknown).is_err());
}
