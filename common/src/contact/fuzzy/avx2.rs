//! The kernel in AVX2 and FMA intrinsics (the compiler's vectoriser splits the generic kernel's lane
//! arrays into 2-lane pieces, at a third of this speed): the same operations in the same lane layout
//! (two 4-lane registers per [`LANES`] step), with fused multiply-adds, so within an ulp or two of the
//! generic kernel per membership rather than bit-identical. For m = 1, 2, 3 the template dimension is a
//! compile-time constant: the coordinate loops unroll and the row template's broadcast coordinates stay in
//! registers across the row (the same operations in the same order as the general kernel, so the same bits).
use super::{Power, Templates, LANES, LN2_HI, LN2_LO, LOG2E, SHIFT, TAYLOR, X_FLUSH};
use std::arch::x86_64::*;

#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn pow2(k: __m256d) -> __m256d {
    let bits = _mm256_sub_epi64(
        _mm256_castpd_si256(_mm256_add_pd(k, _mm256_set1_pd(SHIFT))),
        _mm256_set1_epi64x(SHIFT.to_bits() as i64),
    );
    _mm256_castsi256_pd(_mm256_slli_epi64::<52>(_mm256_add_epi64(bits, _mm256_set1_epi64x(1023))))
}

/// [`super::exp_lanes`] on one register, with FMA.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn exp(x: __m256d) -> __m256d {
    let flush = _mm256_set1_pd(X_FLUSH);
    let below = _mm256_cmp_pd::<_CMP_LT_OQ>(x, flush);
    // maxpd returns its second operand when either is NaN: NaN passes.
    let v = _mm256_max_pd(flush, x);
    let shift = _mm256_set1_pd(SHIFT);
    let k = _mm256_sub_pd(_mm256_fmadd_pd(v, _mm256_set1_pd(LOG2E), shift), shift);
    let s = _mm256_fnmadd_pd(k, _mm256_set1_pd(LN2_LO), _mm256_fnmadd_pd(k, _mm256_set1_pd(LN2_HI), v));
    let c = |j: usize| _mm256_set1_pd(TAYLOR[j]);
    let s2 = _mm256_mul_pd(s, s);
    let s4 = _mm256_mul_pd(s2, s2);
    let s8 = _mm256_mul_pd(s4, s4);
    let e0 = _mm256_add_pd(_mm256_set1_pd(1.0), s);
    let e1 = _mm256_fmadd_pd(c(1), s, c(0));
    let e2 = _mm256_fmadd_pd(c(3), s, c(2));
    let e3 = _mm256_fmadd_pd(c(5), s, c(4));
    let e4 = _mm256_fmadd_pd(c(7), s, c(6));
    let e5 = _mm256_fmadd_pd(c(9), s, c(8));
    let e6 = _mm256_fmadd_pd(c(11), s, c(10));
    let f0 = _mm256_fmadd_pd(e1, s2, e0);
    let f1 = _mm256_fmadd_pd(e3, s2, e2);
    let f2 = _mm256_fmadd_pd(e5, s2, e4);
    let p = _mm256_fmadd_pd(_mm256_fmadd_pd(e6, s4, f2), s8, _mm256_fmadd_pd(f1, s4, f0));
    _mm256_andnot_pd(below, _mm256_mul_pd(p, pow2(k)))
}

/// Chebyshev distances of slot `i` to slots `j..j + 4` over `dim` coordinates.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn chebyshev(t: &[f64], stride: usize, dim: usize, i: usize, j: usize) -> __m256d {
    let sign = _mm256_set1_pd(-0.0);
    let mut d = _mm256_setzero_pd();
    for l in 0..dim {
        let base = l * stride;
        let b = &t[base + j..base + j + 4];
        let v =
            _mm256_andnot_pd(sign, _mm256_sub_pd(_mm256_set1_pd(t[base + i]), _mm256_loadu_pd(b.as_ptr())));
        d = _mm256_max_pd(v, d); // v > d ? v : d, the generic kernel's select
    }
    d
}

/// exp(-d^n / r) of 4 distances; POW 1, 2, 3 are the integer powers, 0 is `powf(n)`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn membership<const POW: u8>(d: __m256d, n: f64, inv_r: f64) -> __m256d {
    let dn = match POW {
        1 => d,
        2 => _mm256_mul_pd(d, d),
        3 => _mm256_mul_pd(_mm256_mul_pd(d, d), d),
        _ => {
            let mut v = [0.0; 4];
            _mm256_storeu_pd(v.as_mut_ptr(), d);
            let v = v.map(|x| x.powf(n));
            _mm256_loadu_pd(v.as_ptr())
        }
    };
    exp(_mm256_mul_pd(_mm256_xor_pd(dn, _mm256_set1_pd(-0.0)), _mm256_set1_pd(inv_r)))
}

/// The m- and (m+1)-memberships of slot `i` with slots `j..j + LANES`: (m low, m high, m+1 low, m+1 high).
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn memberships<const POW: u8>(t: &Templates, i: usize, j: usize, n: f64, inv_r: f64) -> [__m256d; 4] {
    let (s, m) = (t.stride, t.m);
    [
        membership::<POW>(chebyshev(&t.tm, s, m, i, j), n, inv_r),
        membership::<POW>(chebyshev(&t.tm, s, m, i, j + 4), n, inv_r),
        membership::<POW>(chebyshev(&t.tm1, s, m + 1, i, j), n, inv_r),
        membership::<POW>(chebyshev(&t.tm1, s, m + 1, i, j + 4), n, inv_r),
    ]
}

/// Chebyshev distances of the template whose coordinates are broadcast in `a` to slots `j..j + 4`, for a
/// dimension known at compile time (the loop unrolls, `a` stays in registers across the row).
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn chebyshev_fixed<const D: usize>(t: &[f64], stride: usize, a: &[__m256d; D], j: usize) -> __m256d {
    debug_assert!((D - 1) * stride + j + 4 <= t.len());
    let sign = _mm256_set1_pd(-0.0);
    let mut d = _mm256_setzero_pd();
    for (l, a) in a.iter().enumerate() {
        // SAFETY: slot j + 3 < stride (a kernel step starting below `count` stays in the padded row) and
        // l < D <= the number of coordinate rows, so the 4 lanes lie inside `t`.
        let b = _mm256_loadu_pd(t.as_ptr().add(l * stride + j));
        d = _mm256_max_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(*a, b)), d);
    }
    d
}

/// Coordinates `0..D` of slot `i`, each broadcast to 4 lanes.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn broadcast<const D: usize>(t: &[f64], stride: usize, i: usize) -> [__m256d; D] {
    let mut a = [_mm256_setzero_pd(); D];
    for (l, v) in a.iter_mut().enumerate() {
        *v = _mm256_set1_pd(t[l * stride + i]);
    }
    a
}

/// [`memberships`] for m = M, m + 1 = M1 known at compile time, from slot `i`'s broadcast coordinates.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn memberships_fixed<const POW: u8, const M: usize, const M1: usize>(
    t: &Templates,
    am: &[__m256d; M],
    am1: &[__m256d; M1],
    j: usize,
    n: f64,
    inv_r: f64,
) -> [__m256d; 4] {
    let s = t.stride;
    [
        membership::<POW>(chebyshev_fixed(&t.tm, s, am, j), n, inv_r),
        membership::<POW>(chebyshev_fixed(&t.tm, s, am, j + 4), n, inv_r),
        membership::<POW>(chebyshev_fixed(&t.tm1, s, am1, j), n, inv_r),
        membership::<POW>(chebyshev_fixed(&t.tm1, s, am1, j + 4), n, inv_r),
    ]
}

#[target_feature(enable = "avx2,fma")]
unsafe fn triangle_fixed<const POW: u8, const M: usize, const M1: usize>(
    t: &Templates,
    rows: std::ops::Range<usize>,
    n: f64,
    inv_r: f64,
) -> ([f64; LANES], [f64; LANES]) {
    let mut acc = [_mm256_setzero_pd(); 4];
    for i in rows {
        let (am, am1) = (broadcast::<M>(&t.tm, t.stride, i), broadcast::<M1>(&t.tm1, t.stride, i));
        for j in (i + 1..t.count).step_by(LANES) {
            let e = memberships_fixed::<POW, M, M1>(t, &am, &am1, j, n, inv_r);
            for (a, e) in acc.iter_mut().zip(e) {
                *a = _mm256_add_pd(*a, e);
            }
        }
    }
    store(acc)
}

#[target_feature(enable = "avx2,fma")]
unsafe fn add_row_fixed<const POW: u8, const M: usize, const M1: usize>(
    t: &Templates,
    i: usize,
    n: f64,
    inv_r: f64,
    acc_m: &mut [f64],
    acc_m1: &mut [f64],
) {
    let (am, am1) = (broadcast::<M>(&t.tm, t.stride, i), broadcast::<M1>(&t.tm1, t.stride, i));
    let steps = acc_m.chunks_exact_mut(LANES).zip(acc_m1.chunks_exact_mut(LANES));
    for (step, (am_acc, am1_acc)) in steps.take(t.count.div_ceil(LANES)).enumerate() {
        let e = memberships_fixed::<POW, M, M1>(t, &am, &am1, step * LANES, n, inv_r);
        add_lanes(am_acc, am1_acc, e);
    }
}

/// The four accumulators as (m lanes, m+1 lanes).
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn store(acc: [__m256d; 4]) -> ([f64; LANES], [f64; LANES]) {
    let (mut sm, mut sm1) = ([0.0; LANES], [0.0; LANES]);
    _mm256_storeu_pd(sm.as_mut_ptr(), acc[0]);
    _mm256_storeu_pd(sm[4..].as_mut_ptr(), acc[1]);
    _mm256_storeu_pd(sm1.as_mut_ptr(), acc[2]);
    _mm256_storeu_pd(sm1[4..].as_mut_ptr(), acc[3]);
    (sm, sm1)
}

/// Adds one step's memberships to a slot range's m- and (m+1)-accumulators.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn add_lanes(am: &mut [f64], am1: &mut [f64], e: [__m256d; 4]) {
    let (lo, hi) = am.split_at_mut(4);
    let (lo1, hi1) = am1.split_at_mut(4);
    for (acc, e) in [lo, hi, lo1, hi1].into_iter().zip(e) {
        _mm256_storeu_pd(acc.as_mut_ptr(), _mm256_add_pd(_mm256_loadu_pd(acc.as_ptr()), e));
    }
}

/// Runs `$kernel::<POW, M, M + 1>` for m = 1, 2, 3 and `$general::<POW>` for any other m.
macro_rules! by_dimension {
    ($m:expr, $pow:literal, $fixed:ident, $general:ident, ($($arg:expr),*)) => {
        match $m {
            1 => $fixed::<$pow, 1, 2>($($arg),*),
            2 => $fixed::<$pow, 2, 3>($($arg),*),
            3 => $fixed::<$pow, 3, 4>($($arg),*),
            _ => $general::<$pow>($($arg),*),
        }
    };
}

#[target_feature(enable = "avx2,fma")]
unsafe fn triangle_pow<const POW: u8>(
    t: &Templates,
    rows: std::ops::Range<usize>,
    n: f64,
    inv_r: f64,
) -> ([f64; LANES], [f64; LANES]) {
    let mut acc = [_mm256_setzero_pd(); 4];
    for i in rows {
        for j in (i + 1..t.count).step_by(LANES) {
            let e = memberships::<POW>(t, i, j, n, inv_r);
            for (a, e) in acc.iter_mut().zip(e) {
                *a = _mm256_add_pd(*a, e);
            }
        }
    }
    store(acc)
}

#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn triangle_rows(
    t: &Templates,
    rows: std::ops::Range<usize>,
    power: Power,
    inv_r: f64,
) -> (f64, f64) {
    let (sm, sm1) = match power {
        Power::One => by_dimension!(t.m, 1, triangle_fixed, triangle_pow, (t, rows, 1.0, inv_r)),
        Power::Two => by_dimension!(t.m, 2, triangle_fixed, triangle_pow, (t, rows, 2.0, inv_r)),
        Power::Three => by_dimension!(t.m, 3, triangle_fixed, triangle_pow, (t, rows, 3.0, inv_r)),
        Power::Real(n) => by_dimension!(t.m, 0, triangle_fixed, triangle_pow, (t, rows, n, inv_r)),
    };
    (super::lane_total(sm), super::lane_total(sm1))
}

#[target_feature(enable = "avx2,fma")]
unsafe fn add_row_pow<const POW: u8>(
    t: &Templates,
    i: usize,
    n: f64,
    inv_r: f64,
    acc_m: &mut [f64],
    acc_m1: &mut [f64],
) {
    let steps = acc_m.chunks_exact_mut(LANES).zip(acc_m1.chunks_exact_mut(LANES));
    for (step, (am, am1)) in steps.take(t.count.div_ceil(LANES)).enumerate() {
        add_lanes(am, am1, memberships::<POW>(t, i, step * LANES, n, inv_r));
    }
}

#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn add_row(
    t: &Templates,
    i: usize,
    power: Power,
    inv_r: f64,
    acc_m: &mut [f64],
    acc_m1: &mut [f64],
) {
    match power {
        Power::One => by_dimension!(t.m, 1, add_row_fixed, add_row_pow, (t, i, 1.0, inv_r, acc_m, acc_m1)),
        Power::Two => by_dimension!(t.m, 2, add_row_fixed, add_row_pow, (t, i, 2.0, inv_r, acc_m, acc_m1)),
        Power::Three => by_dimension!(t.m, 3, add_row_fixed, add_row_pow, (t, i, 3.0, inv_r, acc_m, acc_m1)),
        Power::Real(n) => by_dimension!(t.m, 0, add_row_fixed, add_row_pow, (t, i, n, inv_r, acc_m, acc_m1)),
    }
}

/// The general-dimension kernel at n = 2, for the test that the fixed-dimension ones give its bits.
#[cfg(test)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn triangle_rows_general(
    t: &Templates,
    rows: std::ops::Range<usize>,
    inv_r: f64,
) -> (f64, f64) {
    let (sm, sm1) = triangle_pow::<2>(t, rows, 2.0, inv_r);
    (super::lane_total(sm), super::lane_total(sm1))
}
