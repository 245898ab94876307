//! The coverage rasteriser on hand-checkable footprints.
use swab_common::contact::{ContactError, CoverageGrid, GridSpec, PadFrame, RectFootprint};

fn grid() -> CoverageGrid {
    CoverageGrid::new(GridSpec::default()).unwrap()
}

fn rect(x: f64, y: f64, yaw: f64, length: f64, width: f64) -> RectFootprint {
    RectFootprint { x, y, yaw, length, width }
}

#[test]
fn axis_aligned_footprint_covers_exactly_its_cells() {
    let mut g = grid();
    // 20 x 10 mm centred at (30, 40) mm: x in [20, 40], y in [35, 45] -> 20 x 10 cells.
    g.add_footprint(&rect(0.03, 0.04, 0.0, 0.02, 0.01), 2.0).unwrap();
    let r = g.finish();
    assert_eq!((g.nx(), g.ny()), (100, 100));
    assert_eq!(r.covered_cells, 200);
    assert!((r.covered_fraction - 0.02).abs() < 1e-15);
    for j in 0..100 {
        for i in 0..100 {
            let inside = (20..40).contains(&i) && (35..45).contains(&j);
            assert_eq!(g.hits()[j * 100 + i], inside as u64, "cell ({i}, {j})");
        }
    }
    // Dose 2 on 2 % of the cells: mean 0.04; population SD over all cells = 2 sqrt(p (1 - p)),
    // CV = sqrt((1 - p) / p) = 7; over the covered cells it is uniform, CV 0.
    assert!((r.dose_mean - 0.04).abs() < 1e-12);
    assert!((r.dose_cv.unwrap() - 7.0).abs() < 1e-9);
    assert!(r.dose_cv_covered.unwrap().abs() < 1e-12);
    // Yaw pi/2 swaps length and width; -pi/2 and pi/2 + 2 pi are the same footprint.
    for yaw in [std::f64::consts::FRAC_PI_2, -std::f64::consts::FRAC_PI_2, 2.5 * std::f64::consts::PI] {
        let mut h = grid();
        h.add_footprint(&rect(0.03, 0.04, yaw, 0.01, 0.02), 2.0).unwrap();
        h.finish();
        assert_eq!(h.hits(), g.hits(), "yaw {yaw}");
    }
}

#[test]
fn rotated_footprint_area_and_symmetry() {
    let mut g = grid();
    // A 30 mm square at 45 deg: 900 mm^2. Cell-centre sampling errs only along the boundary,
    // by at most the perimeter (120 mm) x half a cell.
    g.add_footprint(&rect(0.05, 0.05, std::f64::consts::FRAC_PI_4, 0.03, 0.03), 1.0).unwrap();
    let r = g.finish();
    assert!((r.covered_cells as f64 - 900.0).abs() <= 60.0, "{}", r.covered_cells);
    // Centred on a cell corner, the diamond is symmetric under x -> -x and y -> -y.
    for j in 0..100 {
        for i in 0..100 {
            assert_eq!(g.hits()[j * 100 + i], g.hits()[j * 100 + 99 - i]);
            assert_eq!(g.hits()[j * 100 + i], g.hits()[(99 - j) * 100 + i]);
        }
    }
    // Its corners: the diamond reaches 21.2 mm from the centre along the axes, not further.
    let half_diag = 0.015 * std::f64::consts::SQRT_2;
    assert_eq!(g.hits()[50 * 100 + (50.0 + half_diag * 1000.0 - 1.0) as usize], 1);
    assert_eq!(g.hits()[50 * 100 + (50.0 + half_diag * 1000.0 + 1.0) as usize], 0);
    assert_eq!(g.hits()[50 * 100 + 50 + 14], 1); // well inside
    assert_eq!(g.hits()[(50 + 15) * 100 + 50 + 15], 0); // outside the diamond's edge
}

#[test]
fn overlapping_doses_and_clipping() {
    let mut g = grid();
    // Two 10 x 10 mm squares overlapping on 5 x 10 mm, doses 1 and 3; and one hanging off the site.
    g.add_footprint(&rect(0.02, 0.02, 0.0, 0.01, 0.01), 1.0).unwrap();
    g.add_footprint(&rect(0.025, 0.02, 0.0, 0.01, 0.01), 3.0).unwrap();
    g.add_footprint(&rect(0.0, 0.0, 0.0, 0.01, 0.01), 1.0).unwrap(); // only 5 x 5 on the site
    let r = g.finish();
    assert_eq!(r.covered_cells, 150 + 25);
    // Doses: 50 cells at 1, 50 at 4, 50 at 3, 25 at 1 -> covered mean = 425 / 175.
    let ds: Vec<f64> = g.doses().iter().copied().filter(|&d| d > 0.0).collect();
    let mean = 425.0 / 175.0;
    let var = ds.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / 175.0;
    assert!((r.dose_cv_covered.unwrap() - var.sqrt() / mean).abs() < 1e-12);
    assert_eq!(ds.iter().filter(|&&d| d == 4.0).count(), 50);
    // finish is idempotent, clear empties.
    assert_eq!(g.finish(), r);
    g.clear();
    let empty = g.finish();
    assert_eq!(empty.covered_cells, 0);
    assert_eq!(empty.dose_cv, None);
}

#[test]
fn pad_frame_cells_map_onto_the_grid() {
    let mut g = grid();
    let mut frame: PadFrame = [[0.0; 16]; 16];
    frame[0][0] = 2.0; // x, y in [0, 6.25] mm: cell centres 0.5..5.5 -> 6 x 6
    frame[1][1] = 2.0; // x, y in [6.25, 12.5] mm
    frame[5][9] = 0.05; // under the threshold
    g.add_pad_frame(&frame, [0.0, 0.0], 0.1, 0.002).unwrap();
    let r = g.finish();
    // Cell (1, 1) spans [6.25, 12.5] mm: centres 6.5 ... 12.5 mm, the last on the closed edge: 7.
    assert_eq!(r.covered_cells, 36 + 49);
    assert!((g.doses()[0] - 0.004).abs() < 1e-15);
    let mut bad = frame;
    bad[3][7] = f64::NAN;
    assert!(matches!(
        g.add_pad_frame(&bad, [0.0, 0.0], 0.1, 0.002),
        Err(ContactError::NonFiniteForce { row: 3, col: 7, .. })
    ));
    // The bad frame left the grid untouched.
    assert_eq!(g.finish(), r);
    // Frames at a second pad origin, interleaved with the first: each origin's cells add up.
    g.add_pad_frame(&frame, [0.05, 0.05], 0.1, 0.002).unwrap();
    g.add_pad_frame(&frame, [0.0, 0.0], 0.1, 0.002).unwrap();
    g.add_pad_frame(&frame, [0.05, 0.05], 0.1, 0.002).unwrap();
    let r2 = g.finish();
    assert_eq!(r2.covered_cells, 2 * (36 + 49));
    assert!((g.doses()[0] - 0.008).abs() < 1e-15);
    assert!((g.doses()[50 * 100 + 50] - 0.008).abs() < 1e-15);
    assert_eq!(g.hits()[50 * 100 + 50], 2);
}

#[test]
fn bad_footprints_are_named() {
    let mut g = grid();
    assert!(matches!(
        g.add_footprint(&rect(f64::NAN, 0.0, 0.0, 0.01, 0.01), 1.0),
        Err(ContactError::InvalidFootprint { field: "x", .. })
    ));
    assert!(matches!(
        g.add_footprint(&rect(0.0, 0.0, 0.0, 0.01, -0.01), 1.0),
        Err(ContactError::InvalidFootprint { field: "width", .. })
    ));
    assert!(matches!(
        g.add_footprint(&rect(0.0, 0.0, 0.0, 0.01, 0.01), -1.0),
        Err(ContactError::InvalidFootprint { field: "dose", .. })
    ));
    assert!(matches!(
        CoverageGrid::new(GridSpec { cell: 0.0, ..GridSpec::default() }),
        Err(ContactError::InvalidParameter { name: "cell", .. })
    ));
}
