//! The lifting evaluated inside the identified box: the law's and the twin's guard against the nonlinear
//! observables extrapolating beyond the identification data.

use super::Lifting;
#[cfg(test)]
use super::{LiftingSpec, Scaler};

/// Half-width of the box the nonlinear observables' input is clamped to, in standard deviations of the
/// identification data about its mean (the lifting's scaler): beyond it the polynomial and RBF observables
/// extrapolate (at first contact, for instance, roll and force sit below everything identified), so the law
/// evaluates them at the nearest point of the box; the identity block keeps the raw state. 3 SD keeps
/// nearly every identified sweep sample inside the box.
pub const LIFTING_BOX_STD: f64 = 3.0;

/// Lifts `x` with the nonlinear observables evaluated at the nearest point of the box `(lo, hi)`
/// ([`LIFTING_BOX_STD`]) and the identity block (if any) left at the raw `x`: the linear part of the model
/// extrapolates as the local linearisation it is, and clamping the roll there would hide the law's own input
/// from it. `x_clamped` is scratch of the lifting's input length. Never allocates.
pub fn lift_in_box(
    lifting: &Lifting,
    x: &[f64],
    (lo, hi): (&[f64], &[f64]),
    x_clamped: &mut [f64],
    z: &mut [f64],
) {
    for (((c, v), lo), hi) in x_clamped.iter_mut().zip(x).zip(lo).zip(hi) {
        *c = v.clamp(*lo, *hi);
    }
    lifting.lift_into(x_clamped, z);
    if let Some(o) = lifting.identity_offset() {
        z[o..o + x.len()].copy_from_slice(x);
    }
}

/// The box [`lift_in_box`] clamps to: the lifting's scaler mean +- [`LIFTING_BOX_STD`] standard deviations
/// (unbounded without a scaler).
pub fn lifting_box(lifting: &Lifting) -> (Vec<f64>, Vec<f64>) {
    let nx = lifting.input_dim();
    match &lifting.spec().scaler {
        Some(sc) => (
            sc.mean.iter().zip(&sc.std).map(|(m, s)| m - LIFTING_BOX_STD * s).collect(),
            sc.mean.iter().zip(&sc.std).map(|(m, s)| m + LIFTING_BOX_STD * s).collect(),
        ),
        None => (vec![f64::NEG_INFINITY; nx], vec![f64::INFINITY; nx]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lifting_box_clamps_the_nonlinear_observables_only() {
        // [x, degree-2 monomials of the standardised x] on 2 coordinates, mean 0, std 1: box +-3.
        let scaler = Scaler { mean: vec![0.0, 0.0], std: vec![1.0, 1.0] };
        let lifting = Lifting::new(LiftingSpec::polynomial(2, 2, Some(scaler))).unwrap();
        let (lo, hi) = (vec![-3.0, -3.0], vec![3.0, 3.0]);
        let mut scratch = vec![0.0; 2];
        let (mut z_out, mut z_edge, mut z_in, mut z_plain) =
            (vec![0.0; 5], vec![0.0; 5], vec![0.0; 5], vec![0.0; 5]);
        lift_in_box(&lifting, &[10.0, 1.0], (&lo, &hi), &mut scratch, &mut z_out);
        lift_in_box(&lifting, &[3.0, 1.0], (&lo, &hi), &mut scratch, &mut z_edge);
        // Outside the box: identity raw (10, 1), monomials as at the edge (9, 3, 1), not (100, 10, 1).
        assert_eq!(&z_out[..2], &[10.0, 1.0]);
        assert_eq!(&z_out[2..], &z_edge[2..]);
        assert_eq!(&z_out[2..], &[9.0, 3.0, 1.0]);
        // Inside the box the lifting is untouched.
        lift_in_box(&lifting, &[0.5, -2.0], (&lo, &hi), &mut scratch, &mut z_in);
        lifting.lift_into(&[0.5, -2.0], &mut z_plain);
        assert_eq!(z_in, z_plain);
    }
}
