//! The force centroid of a pad frame (paper eq. C) and the centroid error D (eq. D).
//!
//! Layout convention: a frame is row-major, `frame[row][col]`; column `col` lies at x, row `row` at y.
//! For the 16x16 pad, cell (row, col) is centred at x = (col + 1/2) * pitch, y = (row + 1/2) * pitch
//! in the site frame (origin at the pad's corner, metres). Generic grids pass their own coordinates.

use super::ContactError;

/// Cells per side of the FSR pad.
pub const PAD_CELLS: usize = 16;
/// Side of the FSR pad's active area (m).
pub const PAD_SIZE: f64 = 0.1;
/// Cell pitch of the FSR pad (m): 10 cm / 16 = 6.25 mm.
pub const PAD_PITCH: f64 = PAD_SIZE / PAD_CELLS as f64;

/// One frame of calibrated cell forces from the 16x16 pad (N), `frame[row][col]`.
pub type PadFrame = [[f64; PAD_CELLS]; PAD_CELLS];

/// A force centroid in the site frame (m) with the total force that produced it (N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Centroid {
    pub x: f64,
    pub y: f64,
    pub total: f64,
}

/// The result of a centroid computation: contact is a state, not a division by zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contact {
    /// The total force (after the cell floor) is under the contact threshold; no centroid exists.
    None { total: f64 },
    /// The force-weighted centroid (eq. C).
    Touching(Centroid),
}

impl Contact {
    /// The centroid, if in contact.
    pub fn centroid(&self) -> Option<Centroid> {
        match *self {
            Contact::Touching(c) => Some(c),
            Contact::None { .. } => None,
        }
    }
}

/// Eq. C over a generic `rows x cols` frame, `forces` row-major; `x[col]` and `y[row]` are the cell
/// centres. Cells with force below `cell_floor` count as zero: this absorbs the small negative
/// readings a calibrated FSR gives at rest, which would otherwise pull the centroid (the paper sums
/// raw f_ij). If the remaining total is below `contact_threshold`, the result is [`Contact::None`].
/// Allocation-free.
pub fn centroid(
    forces: &[f64],
    x: &[f64],
    y: &[f64],
    cell_floor: f64,
    contact_threshold: f64,
) -> Result<Contact, ContactError> {
    let (rows, cols) = (y.len(), x.len());
    if forces.len() != rows * cols {
        return Err(ContactError::DimensionMismatch {
            what: "force frame (rows = y.len(), cols = x.len())",
            expected: rows * cols,
            got: forces.len(),
        });
    }
    check_threshold("cell_floor", cell_floor)?;
    check_threshold("contact_threshold", contact_threshold)?;
    for (what, coords) in [("x", x), ("y", y)] {
        if let Some((index, &value)) = coords.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ContactError::NonFiniteCoordinate { what, index, value });
        }
    }
    let (mut total, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (row, (line, &yr)) in forces.chunks_exact(cols.max(1)).zip(y).enumerate() {
        for (col, (&f, &xc)) in line.iter().zip(x).enumerate() {
            if !f.is_finite() {
                return Err(ContactError::NonFiniteForce { row, col, value: f });
            }
            if f >= cell_floor && f > 0.0 {
                total += f;
                sx += f * xc;
                sy += f * yr;
            }
        }
    }
    if total < contact_threshold || total <= 0.0 {
        return Ok(Contact::None { total });
    }
    Ok(Contact::Touching(Centroid { x: sx / total, y: sy / total, total }))
}

/// Eq. C for a 16x16 pad frame with the pad's own cell centres (see the module doc). Allocation-free.
pub fn centroid_pad(
    frame: &PadFrame,
    cell_floor: f64,
    contact_threshold: f64,
) -> Result<Contact, ContactError> {
    let centres: [f64; PAD_CELLS] = std::array::from_fn(|k| (k as f64 + 0.5) * PAD_PITCH);
    centroid(frame.as_flattened(), &centres, &centres, cell_floor, contact_threshold)
}

/// Eq. D: Euclidean distance from the centroid to the desired centre `(target_x, target_y)`, and the
/// signed offset `(C_x - C_x*, C_y - C_y*)` that the regulation needs for the direction.
pub fn centroid_error(c: &Centroid, target_x: f64, target_y: f64) -> (f64, [f64; 2]) {
    let e = [c.x - target_x, c.y - target_y];
    (e[0].hypot(e[1]), e)
}

fn check_threshold(name: &'static str, value: f64) -> Result<(), ContactError> {
    if !value.is_finite() || value < 0.0 {
        return Err(ContactError::InvalidParameter { name, value, reason: "must be finite and >= 0" });
    }
    Ok(())
}
