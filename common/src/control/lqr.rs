//! Discrete LQR for force tracking with integral action (the paper's eq. u_k), in deviation coordinates.
//!
//! A regional Koopman model is local: it holds for deviations dz = z - z0, du = u - u0 around the region's
//! operating point (z0, u0), with y0 = C z0: dz' = A dz + B du, y - y0 = C dz. The design augments the state
//! with the integral of the force error, xi_{k+1} = xi_k + (r - C z_k), solves one DARE for
//! [A 0; -C I], [B; 0] with weight blkdiag(Q, Q_I), and adds the model's steady-state feedforward from
//! [A - I, B; C, 0] [N_z; N_u] = [0; I]. The resulting law is
//!
//!   u = u0 - K (z - z0) + K_r (r - y0) + K_I xi,      K_r = N_u + K N_z,
//!
//! the paper's u = -K z + K_r v + K_I sum(e) written around (z0, u0). With the nominal model the integrator
//! settles at xi = 0 (the feedforward already yields y = r); it absorbs model error only.
//!
//! Reference preview (our addition; the paper's law is static in v). The nominal closed loop from r to y,
//! with impulse response h_j = C_a A_cl^(j-1) B_cl, has the low-frequency expansion
//! T(e^s) = 1 - mu1 s + (mu2 / 2) s^2 + O(s^3) (s in radians per sample), with the moments
//! mu1 = sum j h_j = C_a M^-2 B_cl and mu2 = sum j^2 h_j = C_a (I + A_cl) M^-3 B_cl, M = I - A_cl.
//! Feeding the loop r + a1 r' + a2 r'' (derivatives per sample) instead of r makes
//! T (1 + a1 s + a2 s^2) = 1 + O(s^3) for a1 = mu1, a2 = mu1^2 - mu2 / 2 ([`LqrGains::preview_steps`],
//! [`LqrGains::preview_steps2`]). With integral action and the exact steady-state feedforward, mu1 = 0 (the
//! error's area, the integrator's final value, is zero: the loop already follows ramps), so the lag it leaves
//! is the curvature term, which a2 cancels. Computed from the model, never fitted to a tracking run.

use super::dare::{solve_dare, validate_pd, validate_psd, DareOptions, DareSolution};
use super::{check_model, ControlError};
use faer::{Mat, MatRef};

/// LQR weights: Q on the lifted state (n x n, symmetric PSD), Q_I on the force-error integral (p x p,
/// symmetric PSD; it must weight every integrator or the DARE has an unobservable unit-circle mode) and R on
/// the inputs (m x m, symmetric PD).
#[derive(Debug, Clone)]
pub struct TrackingWeights {
    pub q: Mat<f64>,
    pub q_integral: Mat<f64>,
    pub r: Mat<f64>,
}

/// The gains of one operating point: everything the run-time law needs, and the certificate of the solve.
#[derive(Debug, Clone)]
pub struct LqrGains {
    /// State feedback K (m x n).
    pub k: Mat<f64>,
    /// Reference gain K_r = N_u + K N_z (m x p).
    pub k_r: Mat<f64>,
    /// Integral gain K_I (m x p), acting on xi = sum of (r - y).
    pub k_i: Mat<f64>,
    /// Steady-state state per unit reference, N_z (n x p).
    pub n_z: Mat<f64>,
    /// Steady-state input per unit reference, N_u (m x p).
    pub n_u: Mat<f64>,
    /// Operating point: lifted state z0 (n), input u0 (m), output y0 = C z0 (p).
    pub z0: Vec<f64>,
    pub u0: Vec<f64>,
    pub y0: Vec<f64>,
    /// The augmented DARE's solution (P, gain, residual, closed-loop spectral radius of the augmented loop).
    pub dare: DareSolution,
    /// Reference preview per output (module doc, "Reference preview"): a1 in control periods, the weight
    /// of r' (per second: a1 dt)...
    pub preview_steps: Vec<f64>,
    /// ... and a2 in control periods squared, the weight of r'' (per second squared: a2 dt^2).
    pub preview_steps2: Vec<f64>,
}

impl LqrGains {
    /// Lifted-state dimension n.
    pub fn n(&self) -> usize {
        self.k.ncols()
    }
    /// Number of inputs m.
    pub fn m(&self) -> usize {
        self.k.nrows()
    }
    /// Number of outputs p.
    pub fn p(&self) -> usize {
        self.k_r.ncols()
    }

    /// The constant part of the law, u0 + K z0 - K_r y0, so that u = bias - K z + K_r r + K_I xi.
    pub fn bias(&self) -> Vec<f64> {
        (0..self.m())
            .map(|i| {
                let kz0: f64 = (0..self.n()).map(|j| self.k[(i, j)] * self.z0[j]).sum();
                let kry0: f64 = (0..self.p()).map(|j| self.k_r[(i, j)] * self.y0[j]).sum();
                self.u0[i] + kz0 - kry0
            })
            .collect()
    }

    /// Evaluates the (unsaturated) law u = u0 - K (z - z0) + K_r (r - y0) + K_I xi into `u`.
    /// Slices must have lengths n, p, p, m (checked by debug assertion; run-time callers validate first).
    pub fn control(&self, z: &[f64], r: &[f64], xi: &[f64], u: &mut [f64]) {
        debug_assert!(
            z.len() == self.n() && r.len() == self.p() && xi.len() == self.p() && u.len() == self.m()
        );
        for (i, ui) in u.iter_mut().enumerate() {
            let mut acc = self.u0[i];
            for j in 0..self.n() {
                acc -= self.k[(i, j)] * (z[j] - self.z0[j]);
            }
            for j in 0..self.p() {
                acc += self.k_r[(i, j)] * (r[j] - self.y0[j]) + self.k_i[(i, j)] * xi[j];
            }
            *ui = acc;
        }
    }
}

/// Minimum-norm solution of M X = RHS by SVD, with the rank (relative tolerance max(rows, cols) eps) and the
/// relative residual ||M X - RHS||_F / ||RHS||_F.
fn svd_solve(mm: &Mat<f64>, rhs: &Mat<f64>) -> Result<(Mat<f64>, usize, f64), ControlError> {
    let svd =
        mm.thin_svd().map_err(|_| ControlError::Decomposition { what: "steady-state map [A-I B; C 0]" })?;
    let (u, s, v) = (svd.U(), svd.S().column_vector(), svd.V());
    let smax = (0..s.nrows()).map(|i| s[i]).fold(0.0, f64::max);
    let tol = smax * f64::EPSILON * (mm.nrows().max(mm.ncols()) as f64) * 10.0;
    let ut_rhs = u.transpose() * rhs;
    let mut scaled = Mat::<f64>::zeros(s.nrows(), rhs.ncols());
    let mut rank = 0;
    for i in 0..s.nrows() {
        if s[i] > tol {
            rank += 1;
            for j in 0..rhs.ncols() {
                scaled[(i, j)] = ut_rhs[(i, j)] / s[i];
            }
        }
    }
    let x = v * &scaled;
    let resid = (mm * &x - rhs).norm_l2() / rhs.norm_l2().max(f64::MIN_POSITIVE);
    Ok((x, rank, resid))
}

/// Designs the tracking LQR of the module doc for the model (A n x n, B n x m, C p x n) around the operating
/// point (z0, u0).
///
/// Errors: any shape, finiteness or weight problem (named), the DARE's errors for the augmented pair, and
/// [`ControlError::ReferenceNotTrackable`] when no steady state reaches every reference (fewer inputs than
/// outputs, or a plant zero at z = 1).
pub fn design_tracking_lqr(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    z0: &[f64],
    u0: &[f64],
    weights: &TrackingWeights,
    opts: &DareOptions,
) -> Result<LqrGains, ControlError> {
    let (n, m, p) = check_model(a, b, c)?;
    for (name, v, len) in [("z0", z0, n), ("u0", u0, m)] {
        if v.len() != len {
            return Err(ControlError::Dimension {
                name,
                rows: v.len(),
                cols: 1,
                expected_rows: len,
                expected_cols: 1,
            });
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite { name, row: i, col: 0, value: v[i] });
        }
    }
    validate_psd("Q", weights.q.as_ref(), n, opts.symmetry_tolerance)?;
    validate_psd("Q_I", weights.q_integral.as_ref(), p, opts.symmetry_tolerance)?;
    validate_pd("R", weights.r.as_ref(), m, opts.symmetry_tolerance)?;

    // Steady state first: if it does not exist, the augmented pair is not stabilisable either (the
    // integrator's mode at 1 is uncontrollable exactly when [A - I, B; C, 0] loses row rank), and this names
    // the cause better than PBH on the augmented system.
    let mm = Mat::<f64>::from_fn(n + p, n + m, |i, j| match (i < n, j < n) {
        (true, true) => a[(i, j)] - if i == j { 1.0 } else { 0.0 },
        (true, false) => b[(i, j - n)],
        (false, true) => c[(i - n, j)],
        (false, false) => 0.0,
    });
    let rhs = Mat::<f64>::from_fn(n + p, p, |i, j| if i >= n && i - n == j { 1.0 } else { 0.0 });
    let (nzu, rank, resid) = svd_solve(&mm, &rhs)?;
    // 1e-8: an exactly solvable system leaves round-off ~ cond * eps; a structurally unsolvable one leaves O(1).
    if resid > 1e-8 {
        return Err(ControlError::ReferenceNotTrackable { residual: resid, rank, needed: n + p });
    }
    let n_z = nzu.subrows(0, n).to_owned();
    let n_u = nzu.subrows(n, m).to_owned();

    // Augmented system for the integral of the force error (module doc).
    let na = n + p;
    let aa = Mat::<f64>::from_fn(na, na, |i, j| match (i < n, j < n) {
        (true, true) => a[(i, j)],
        (true, false) => 0.0,
        (false, true) => -c[(i - n, j)],
        (false, false) => {
            if i == j {
                1.0
            } else {
                0.0
            }
        }
    });
    let ba = Mat::<f64>::from_fn(na, m, |i, j| if i < n { b[(i, j)] } else { 0.0 });
    let qa = Mat::<f64>::from_fn(na, na, |i, j| match (i < n, j < n) {
        (true, true) => weights.q[(i, j)],
        (false, false) => weights.q_integral[(i - n, j - n)],
        _ => 0.0,
    });
    let dare = solve_dare(aa.as_ref(), ba.as_ref(), qa.as_ref(), weights.r.as_ref(), opts)?;
    let k = dare.k.subcols(0, n).to_owned();
    // u = -K_a [z; xi] = -K z - K_xi xi, so K_I = -K_xi.
    let k_i = Mat::<f64>::from_fn(m, p, |i, j| -dare.k[(i, n + j)]);
    let k_r = &n_u + &k * &n_z;
    let y0: Vec<f64> = (0..p).map(|i| (0..n).map(|j| c[(i, j)] * z0[j]).sum()).collect();
    let (preview_steps, preview_steps2) = closed_loop_preview(a, b, c, &k, &k_r, &k_i);
    Ok(LqrGains {
        k,
        k_r,
        k_i,
        n_z,
        n_u,
        z0: z0.to_vec(),
        u0: u0.to_vec(),
        y0,
        dare,
        preview_steps,
        preview_steps2,
    })
}

/// The preview coefficients (a1, a2) of the module doc, per output, for the law u = -K dz + K_r dr + K_I xi
/// on dz' = A dz + B du, xi' = xi + r - C dz: A_cl = [A - B K, B K_I; -C, I], B_cl = [B K_r; I], C_a = [C 0].
/// An output whose DC gain is not 1 (no steady-state tracking) or whose moments are not finite gets no
/// preview (0, 0) rather than a wrong one.
fn closed_loop_preview(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    k: &Mat<f64>,
    k_r: &Mat<f64>,
    k_i: &Mat<f64>,
) -> (Vec<f64>, Vec<f64>) {
    use faer::linalg::solvers::Solve;
    let (n, p) = (a.nrows(), c.nrows());
    let na = n + p;
    let bk = b * k;
    let bki = b * k_i;
    let bkr = b * k_r;
    let acl = Mat::<f64>::from_fn(na, na, |i, j| match (i < n, j < n) {
        (true, true) => a[(i, j)] - bk[(i, j)],
        (true, false) => bki[(i, j - n)],
        (false, true) => -c[(i - n, j)],
        (false, false) => {
            if i == j {
                1.0
            } else {
                0.0
            }
        }
    });
    let eye = Mat::<f64>::identity(na, na);
    let mm = &eye - &acl;
    let bcl = Mat::<f64>::from_fn(na, p, |i, j| {
        if i < n {
            bkr[(i, j)]
        } else if i - n == j {
            1.0
        } else {
            0.0
        }
    });
    let lu = mm.partial_piv_lu();
    let x1 = lu.solve(&bcl);
    let x2 = lu.solve(&x1);
    let x3 = lu.solve(&x2);
    let x3p = &x3 + &acl * &x3; // (I + A_cl) M^-3 B_cl
    let out = |x: &Mat<f64>, j: usize| (0..n).map(|l| c[(j, l)] * x[(l, j)]).sum::<f64>();
    let (mut p1, mut p2) = (vec![0.0; p], vec![0.0; p]);
    for j in 0..p {
        let (dc, mu1, mu2) = (out(&x1, j), out(&x2, j), out(&x3p, j));
        // 1e-6: the design's DC gain is 1 to round-off; anything else is not a tracking loop.
        if (dc - 1.0).abs() < 1e-6 && mu1.is_finite() && mu2.is_finite() {
            p1[j] = mu1;
            p2[j] = mu1 * mu1 - 0.5 * mu2;
        }
    }
    (p1, p2)
}
