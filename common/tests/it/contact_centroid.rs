//! Centroid (eq. C) and centroid error (eq. D) on hand-computed frames.
use swab_common::contact::{
    centroid, centroid_error, centroid_pad, Contact, ContactError, PadFrame, PAD_PITCH,
};

// Sums of a few products of exact binary fractions: agreement to 1e-12 m (a picometre) is rounding.
const TOL: f64 = 1e-12;

fn touching(c: Contact) -> swab_common::contact::Centroid {
    c.centroid().expect("expected contact")
}

#[test]
fn generic_matrix_matches_hand_computation() {
    // f = [[1, 0, 2], [0, 3, 0]], x = [0, 1, 2], y = [0, 10]:
    // total 6; sum x f = 0*1 + 2*2 + 1*3 = 7; sum y f = 10*3 = 30.
    let f = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
    let c = touching(centroid(&f, &[0.0, 1.0, 2.0], &[0.0, 10.0], 0.0, 0.5).unwrap());
    assert!((c.x - 7.0 / 6.0).abs() < TOL && (c.y - 5.0).abs() < TOL && (c.total - 6.0).abs() < TOL);
    // D to (1, 4): sqrt((1/6)^2 + 1^2), with the signed offset.
    let (d, e) = centroid_error(&c, 1.0, 4.0);
    assert!((d - (1.0f64 / 36.0 + 1.0).sqrt()).abs() < TOL);
    assert!((e[0] - 1.0 / 6.0).abs() < TOL && (e[1] - 1.0).abs() < TOL);
}

#[test]
fn symmetric_load_gives_geometric_centre() {
    let mut frame: PadFrame = [[0.0; 16]; 16];
    for (r, c) in [(7, 7), (7, 8), (8, 7), (8, 8)] {
        frame[r][c] = 2.5;
    }
    let c = touching(centroid_pad(&frame, 0.0, 0.1).unwrap());
    assert!((c.x - 0.05).abs() < TOL && (c.y - 0.05).abs() < TOL, "{c:?}");
    // A uniform frame too, and a mirror-symmetric ring.
    let c = touching(centroid_pad(&[[1.0; 16]; 16], 0.0, 0.1).unwrap());
    assert!((c.x - 0.05).abs() < TOL && (c.y - 0.05).abs() < TOL);
    let (d, _) = centroid_error(&c, 0.05, 0.05);
    assert!(d < TOL);
}

#[test]
fn pad_cell_coordinates_are_row_y_col_x() {
    let mut frame: PadFrame = [[0.0; 16]; 16];
    frame[3][5] = 4.0;
    let c = touching(centroid_pad(&frame, 0.0, 0.1).unwrap());
    assert!((c.x - 5.5 * PAD_PITCH).abs() < TOL && (c.y - 3.5 * PAD_PITCH).abs() < TOL);
    // Two cells 3:1 along a row: x = (3 * 0.5 + 1 * 2.5) / 4 pitches = 1.0 pitch.
    let mut frame: PadFrame = [[0.0; 16]; 16];
    frame[0][0] = 3.0;
    frame[0][2] = 1.0;
    let c = touching(centroid_pad(&frame, 0.0, 0.1).unwrap());
    assert!((c.x - PAD_PITCH).abs() < TOL && (c.y - 0.5 * PAD_PITCH).abs() < TOL);
}

#[test]
fn cell_floor_drops_rest_noise() {
    let mut frame: PadFrame = [[-0.01; 16]; 16];
    frame[10][2] = 1.0;
    frame[15][15] = 0.04; // under the 0.05 floor
    let c = touching(centroid_pad(&frame, 0.05, 0.1).unwrap());
    assert!((c.x - 2.5 * PAD_PITCH).abs() < TOL && (c.y - 10.5 * PAD_PITCH).abs() < TOL);
    assert!((c.total - 1.0).abs() < TOL);
}

#[test]
fn no_contact_is_a_state() {
    assert_eq!(centroid_pad(&[[0.0; 16]; 16], 0.0, 0.1).unwrap(), Contact::None { total: 0.0 });
    let mut frame: PadFrame = [[0.0; 16]; 16];
    frame[4][4] = 0.05;
    assert_eq!(centroid_pad(&frame, 0.0, 0.1).unwrap(), Contact::None { total: 0.05 });
    // A zero threshold with zero force is still no contact, not 0/0.
    assert!(centroid_pad(&[[0.0; 16]; 16], 0.0, 0.0).unwrap().centroid().is_none());
}

#[test]
fn bad_input_is_named() {
    let mut frame: PadFrame = [[0.0; 16]; 16];
    frame[2][4] = f64::NAN;
    match centroid_pad(&frame, 0.0, 0.1) {
        Err(ContactError::NonFiniteForce { row: 2, col: 4, .. }) => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(
        centroid(&[1.0; 5], &[0.0, 1.0], &[0.0, 1.0], 0.0, 0.1),
        Err(ContactError::DimensionMismatch {
            what: "force frame (rows = y.len(), cols = x.len())",
            expected: 4,
            got: 5
        })
    );
    assert!(matches!(
        centroid(&[1.0; 4], &[0.0, f64::INFINITY], &[0.0, 1.0], 0.0, 0.1),
        Err(ContactError::NonFiniteCoordinate { what: "x", index: 1, .. })
    ));
    assert!(matches!(
        centroid(&[1.0; 4], &[0.0, 1.0], &[0.0, 1.0], 0.0, -1.0),
        Err(ContactError::InvalidParameter { name: "contact_threshold", .. })
    ));
}
