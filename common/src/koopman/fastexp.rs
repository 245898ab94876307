//! A branch-free `exp` that the compiler vectorises, for the RBF observables.
//!
//! glibc's `exp` is a scalar call, and the 26 RBFs of a 40-observable lifting spent a third of an EDMD fit in
//! it. [`exp`] is the textbook method (Cody & Waite 1980 range reduction with fdlibm's split `ln 2`, then a
//! Taylor polynomial): `x = n ln2 + r`, `|r| <= ln2 / 2`, `e^x = 2^n e^r`. Degree 13 leaves a truncation
//! error below `(ln2/2)^14 / 14! < 5e-18` relative, so the result is within 2 ulp of the exact value over
//! the whole range (tested against `f64::exp`), subnormal results included: `2^n` is applied as two normal
//! factors `2^n1 2^n2`. It uses only IEEE `+ - *`, comparisons and integer bit operations (no FMA, no
//! float-to-int conversion), so the scalar and the vectorised code give the same bits, which keeps
//! [`super::Lifting::lift_into`] and the block lifting of the EDMD batch path bitwise identical.

pub(crate) const LOG2E: f64 = std::f64::consts::LOG2_E;
/// fdlibm's `ln2_hi` (trailing mantissa bits zero, so `n * LN2_HI` is exact for `|n| < 2^11`) and `ln2_lo`.
pub(crate) const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // 6.93147180369123816490e-01
pub(crate) const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // 1.90821492927058770002e-10
/// `1.5 * 2^52`: adding it rounds to the nearest integer and leaves that integer in the low mantissa bits.
pub(crate) const SHIFT: f64 = 6_755_399_441_055_744.0;
/// Below this `e^x` rounds to 0, above this it overflows; clamping keeps `n` in `[-1076, 1024]`.
const X_MIN: f64 = -746.0;
const X_MAX: f64 = 710.0;

/// `1 / k!` for `k = 2..=13` (Taylor coefficients of `e^r` after `1 + r`).
pub(crate) const C: [f64; 12] = [
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362880.0,
    1.0 / 3628800.0,
    1.0 / 39916800.0,
    1.0 / 479001600.0,
    1.0 / 6227020800.0,
];

/// `2^k` for an integer-valued `k` in `[-1022, 1023]`, from the bits of `k + SHIFT`.
#[inline(always)]
pub(crate) fn pow2(k: f64) -> f64 {
    let bits = (k + SHIFT).to_bits().wrapping_sub(SHIFT.to_bits());
    f64::from_bits(bits.wrapping_add(1023) << 52)
}

/// `e^x` lane by lane; every step is a loop over independent lanes, so a wide `L` gives the CPU `L`
/// independent dependency chains (the polynomial is latency-bound) and the vectoriser full registers.
#[inline(always)]
fn exp_lanes<const L: usize>(x: [f64; L]) -> [f64; L] {
    // NaN passes through the clamp (and the polynomial) unchanged.
    let x = x.map(|v| v.clamp(X_MIN, X_MAX));
    let mut n = [0.0; L];
    let mut r = [0.0; L];
    for l in 0..L {
        n[l] = (x[l] * LOG2E + SHIFT) - SHIFT;
        r[l] = (x[l] - n[l] * LN2_HI) - n[l] * LN2_LO;
    }
    let mut q = [C[11]; L];
    for c in C[..11].iter().rev() {
        for l in 0..L {
            q[l] = q[l] * r[l] + c;
        }
    }
    let mut out = [0.0; L];
    for l in 0..L {
        let p = 1.0 + r[l] * (1.0 + r[l] * q[l]);
        // 2^n = 2^n1 2^n2, both factors normal for n in [-1076, 1024] (the product exact or rounded once).
        let n1 = (n[l] * 0.5 + SHIFT) - SHIFT;
        out[l] = p * pow2(n1) * pow2(n[l] - n1);
    }
    out
}

/// `e^x` within 2 ulp; NaN gives NaN, `-inf` gives 0, `+inf` gives `+inf`.
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    exp_lanes([x])[0]
}

/// Lanes per step of [`gaussian_in_place`]: four AVX2 registers in flight.
const LANES: usize = 16;

/// `v[j] = exp(-scale * v[j])`: the Gaussian of squared distances. Uses AVX2 (4 doubles a register) when the
/// CPU has it; the baseline build vectorises on SSE2. Same bits either way (see the module docs).
pub(crate) fn gaussian_in_place(v: &mut [f64], scale: f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { gaussian_avx2(v, scale) };
        return;
    }
    gaussian_generic(v, scale);
}

#[inline(always)]
fn gaussian_generic(v: &mut [f64], scale: f64) {
    let mut chunks = v.chunks_exact_mut(LANES);
    for c in &mut chunks {
        let x: [f64; LANES] = std::array::from_fn(|l| -c[l] * scale);
        c.copy_from_slice(&exp_lanes(x));
    }
    for e in chunks.into_remainder() {
        *e = exp(-*e * scale);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gaussian_avx2(v: &mut [f64], scale: f64) {
    gaussian_generic(v, scale);
}

/// `v[j] = exp(-scales[j] * v[j])` over `min(v.len(), scales.len())` entries: the RBFs of one sample, each
/// with its own width (the per-sample path of the 500 Hz loop). Same bits as [`gaussian_in_place`].
pub(crate) fn gaussian_each_in_place(v: &mut [f64], scales: &[f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { gaussian_each_avx2(v, scales) };
        return;
    }
    gaussian_each_generic(v, scales);
}

#[inline(always)]
fn gaussian_each_generic(v: &mut [f64], scales: &[f64]) {
    let mut chunks = v.chunks_exact_mut(4);
    let mut sc = scales.chunks_exact(4);
    for (c, s) in (&mut chunks).zip(&mut sc) {
        let x: [f64; 4] = std::array::from_fn(|l| -c[l] * s[l]);
        c.copy_from_slice(&exp_lanes(x));
    }
    for (e, s) in chunks.into_remainder().iter_mut().zip(sc.remainder()) {
        *e = exp(-*e * s);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gaussian_each_avx2(v: &mut [f64], scales: &[f64]) {
    gaussian_each_generic(v, scales);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite doubles of the same sign.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn within_two_ulp_of_libm_over_the_range() {
        // libm's exp is itself within 1 ulp, so ours is within 2 ulp of libm only if it is within ~1-2 of
        // the exact value; the sweep covers the normal range, the subnormal tail and the reduction seams.
        let mut worst = 0;
        for i in 0..=200_000 {
            let x = -708.0 + 1417.0 * i as f64 / 200_000.0;
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        for i in 0..=2000 {
            let x = -1.0 + 2.0 * i as f64 / 2000.0;
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2, "worst error {worst} ulp");
        for x in [0.0, -0.0, 1e-300, -1e-300, 0.5 * std::f64::consts::LN_2, 709.78] {
            assert!(ulps(exp(x), x.exp()) <= 2, "exp({x}) = {} vs {}", exp(x), x.exp());
        }
    }

    #[test]
    fn subnormal_underflow_overflow_and_nan() {
        // Subnormal results: a relative tolerance would be meaningless, compare absolutely to 2 ulp of the
        // smallest subnormal (the product 2^n1 2^n2 rounds once).
        for x in [-709.0, -720.0, -740.0, -744.4] {
            let d = (exp(x) - x.exp()).abs();
            assert!(d <= 2.0 * f64::from_bits(1), "exp({x}): {} vs {}", exp(x), x.exp());
        }
        assert_eq!(exp(-746.0), 0.0);
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp(710.0), f64::INFINITY);
        assert_eq!(exp(f64::INFINITY), f64::INFINITY);
        assert!(exp(f64::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn vector_path_equals_scalar_bit_for_bit() {
        let r2: Vec<f64> = (0..1001).map(|i| (i as f64 * 0.731).sin().abs() * 30.0).collect();
        let mut v = r2.clone();
        gaussian_in_place(&mut v, 0.37);
        for (got, r) in v.iter().zip(&r2) {
            assert_eq!(got.to_bits(), exp(-r * 0.37).to_bits());
        }
        let scales: Vec<f64> = (0..1001).map(|i| 0.1 + (i % 7) as f64 * 0.05).collect();
        let mut w = r2.clone();
        gaussian_each_in_place(&mut w, &scales);
        for ((got, r), sc) in w.iter().zip(&r2).zip(&scales) {
            assert_eq!(got.to_bits(), exp(-r * sc).to_bits());
        }
    }
}
