//! The discrete algebraic Riccati equation (DARE)
//!
//!   P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA,      K = (R + B'PB)^-1 B'PA,
//!
//! solved by the structured doubling algorithm (SDA; Chu, Fan, Lin & Wang 2004, "Structure-preserving
//! algorithms for periodic discrete-time algebraic Riccati equations", and Lin & Xu 2006), then refined by
//! Newton–Hewer steps (Hewer 1971) whose Stein equations are solved by squared Smith iteration (Smith 1968).
//!
//! Honesty: the result carries its relative residual and closed-loop spectral radius, and is only returned if
//! the residual is below [`DareOptions::residual_tolerance`] and the closed loop is stable by a margin. When the
//! solve fails, a PBH rank test on A's modes names the cause (uncontrollable unstable mode, unobservable
//! unit-circle mode). The PBH diagnosis runs only on failure: a successful, stable, small-residual solve is
//! itself the proof that the pair is stabilisable, so the common path pays nothing for it.

use super::{check_finite, check_shape, ControlError};
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt;
use faer::linalg::evd;
use faer::linalg::lu::partial_pivoting as plu;
use faer::linalg::matmul::matmul;
use faer::{c64, Accum, Mat, MatMut, MatRef, Par};

/// faer's default is rayon over every core; for the small dense matrices of a Koopman model (n <= 100) the
/// fork/join overhead exceeds the work (with the preallocated workspace below, the n = 40 DARE of
/// benches/control.rs went from 4.2 ms to 2.5 ms on the shared 2-core machine), so every product,
/// factorisation and eigensolve here runs sequentially up to this dimension and with faer's global setting
/// above it.
const SEQUENTIAL_MAX_DIM: usize = 100;

fn par_for(n: usize) -> Par {
    if n <= SEQUENTIAL_MAX_DIM {
        Par::Seq
    } else {
        faer::get_global_parallelism()
    }
}

/// dst = lhs * rhs (or dst += lhs * rhs with `Accum::Add`), no allocation.
#[inline]
fn gemm(dst: MatMut<'_, f64>, accum: Accum, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>, par: Par) {
    matmul(dst, accum, lhs, rhs, 1.0, par);
}

/// A freshly allocated lhs * rhs (for the one-off products outside the doubling loop).
fn mul(lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(lhs.nrows(), rhs.ncols());
    gemm(out.as_mut(), Accum::Replace, lhs, rhs, par);
    out
}

/// X = S^-1 rhs for a symmetric S that should be positive definite (Cholesky), falling back to partially
/// pivoted LU when the Cholesky factorisation breaks down.
fn solve_spd(s: &Mat<f64>, rhs: MatRef<'_, f64>) -> Mat<f64> {
    let n = s.nrows();
    let par = par_for(n);
    let mut x = rhs.to_owned();
    let mut factor = s.clone();
    let req = StackReq::any_of(&[
        llt::factor::cholesky_in_place_scratch::<f64>(n, par, Default::default()),
        llt::solve::solve_in_place_scratch::<f64>(n, rhs.ncols(), par),
    ]);
    let mut buf = MemBuffer::new(req);
    let spd = llt::factor::cholesky_in_place(
        factor.as_mut(),
        Default::default(),
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .is_ok();
    if spd {
        llt::solve::solve_in_place(factor.as_ref(), x.as_mut(), par, MemStack::new(&mut buf));
    } else {
        let mut lu = LuWorkspace::new(n, rhs.ncols());
        lu.lu.copy_from(s);
        lu.factor();
        lu.solve(x.as_mut());
    }
    x
}

/// Workspace of an LU solve with partial pivoting (factor once, solve many right-hand sides), allocated once.
struct LuWorkspace {
    lu: Mat<f64>,
    fwd: Vec<usize>,
    bwd: Vec<usize>,
    buf: MemBuffer,
    par: Par,
}

impl LuWorkspace {
    fn new(n: usize, max_rhs: usize) -> Self {
        let par = par_for(n);
        let req = StackReq::any_of(&[
            plu::factor::lu_in_place_scratch::<usize, f64>(n, n, par, Default::default()),
            plu::solve::solve_in_place_scratch::<usize, f64>(n, max_rhs, par),
        ]);
        Self { lu: Mat::zeros(n, n), fwd: vec![0; n], bwd: vec![0; n], buf: MemBuffer::new(req), par }
    }

    /// Factors `self.lu` (filled by the caller) in place.
    fn factor(&mut self) {
        let _ = plu::factor::lu_in_place(
            self.lu.as_mut(),
            &mut self.fwd,
            &mut self.bwd,
            self.par,
            MemStack::new(&mut self.buf),
            Default::default(),
        );
    }

    /// Overwrites `rhs` with LU^-1 rhs (after [`Self::factor`]).
    fn solve(&mut self, rhs: MatMut<'_, f64>) {
        let perm = faer::perm::PermRef::new_checked(&self.fwd, &self.bwd, self.fwd.len());
        plu::solve::solve_in_place(
            self.lu.as_ref(),
            self.lu.as_ref(),
            perm,
            rhs,
            self.par,
            MemStack::new(&mut self.buf),
        );
    }
}

/// Tolerances and iteration limits of [`solve_dare`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct DareOptions {
    /// Maximum doubling steps; each squares the convergence factor, so 60 covers rho(A - BK) up to 1 - 1e-16.
    pub max_doubling_iterations: usize,
    /// Doubling stops when ||H_{k+1} - H_k||_F <= this * ||H_{k+1}||_F.
    pub doubling_tolerance: f64,
    /// Maximum Newton–Hewer refinement steps after doubling.
    pub max_newton_steps: usize,
    /// A solution whose relative residual (see [`relative_residual`]) exceeds this is an error, never returned.
    pub residual_tolerance: f64,
    /// Modes with | |lambda| - 1 | below this count as on the unit circle; the closed loop must have
    /// spectral radius below 1 - this.
    pub unit_circle_tolerance: f64,
    /// PBH: a mode is uncontrollable (unobservable) when sigma_min([A - lambda I, B]) is below this times
    /// ||[A, B]||_F.
    pub pbh_tolerance: f64,
    /// Relative asymmetry allowed in Q and R before they are rejected.
    pub symmetry_tolerance: f64,
}

impl Default for DareOptions {
    fn default() -> Self {
        Self {
            max_doubling_iterations: 60,
            doubling_tolerance: 1e-14,
            max_newton_steps: 4,
            residual_tolerance: 1e-8,
            unit_circle_tolerance: 1e-9,
            pbh_tolerance: 1e-8,
            symmetry_tolerance: 1e-10,
        }
    }
}

/// The stabilising solution of the DARE with its certificate.
#[derive(Debug, Clone)]
pub struct DareSolution {
    /// The stabilising solution P (n x n, symmetric positive semidefinite).
    pub p: Mat<f64>,
    /// The optimal gain K = (R + B'PB)^-1 B'PA (m x n); u = -K x.
    pub k: Mat<f64>,
    /// ||DARE(P)||_F divided by the sum of the Frobenius norms of its terms (see [`relative_residual`]).
    pub relative_residual: f64,
    /// Spectral radius of A - BK.
    pub spectral_radius: f64,
    /// Doubling steps taken.
    pub doubling_iterations: usize,
    /// Newton–Hewer steps that were accepted (each must lower the residual).
    pub newton_steps: usize,
}

/// Checks that `m` is symmetric (relative to its largest entry), naming the worst pair.
pub(crate) fn check_symmetric(name: &'static str, m: MatRef<'_, f64>, tol: f64) -> Result<(), ControlError> {
    let scale = m.norm_max().max(f64::MIN_POSITIVE);
    let mut worst = (0.0, 0, 0);
    for j in 0..m.ncols() {
        for i in (j + 1)..m.nrows() {
            let d = (m[(i, j)] - m[(j, i)]).abs();
            if d > worst.0 {
                worst = (d, i, j);
            }
        }
    }
    if worst.0 > tol * scale {
        return Err(ControlError::NotSymmetric { name, row: worst.1, col: worst.2, difference: worst.0 });
    }
    Ok(())
}

/// Smallest eigenvalue of a symmetric matrix.
fn min_eigenvalue(name: &'static str, m: MatRef<'_, f64>) -> Result<f64, ControlError> {
    if m.nrows() == 0 {
        return Ok(f64::INFINITY);
    }
    let n = m.nrows();
    let par = par_for(n);
    let mut s = Diag::<f64>::zeros(n);
    let req = evd::self_adjoint_evd_scratch::<f64>(n, evd::ComputeEigenvectors::No, par, Default::default());
    evd::self_adjoint_evd(
        m,
        s.as_mut(),
        None,
        par,
        MemStack::new(&mut MemBuffer::new(req)),
        Default::default(),
    )
    .map_err(|_| ControlError::Decomposition { what: name })?;
    Ok(s.column_vector().iter().copied().fold(f64::INFINITY, f64::min))
}

/// Whether the symmetric `m` + shift I admits a Cholesky factorisation, i.e. (up to the backward error of
/// Cholesky, O(n eps ||m||)) lambda_min(m) > -shift. A cheap sufficient test that spares the eigensolver on
/// the common, valid path; a failure is always re-decided by the eigenvalues.
fn cholesky_ok_shifted(m: MatRef<'_, f64>, shift: f64) -> bool {
    let n = m.nrows();
    let par = par_for(n);
    let mut f = m.to_owned();
    for i in 0..n {
        f[(i, i)] += shift;
    }
    let req = llt::factor::cholesky_in_place_scratch::<f64>(n, par, Default::default());
    llt::factor::cholesky_in_place(
        f.as_mut(),
        Default::default(),
        par,
        MemStack::new(&mut MemBuffer::new(req)),
        Default::default(),
    )
    .is_ok()
}

/// Validates a state weight: finite, square n x n, symmetric, positive semidefinite (eigenvalues may dip to
/// -n eps ||Q|| from round-off).
pub fn validate_psd(
    name: &'static str,
    q: MatRef<'_, f64>,
    n: usize,
    sym_tol: f64,
) -> Result<(), ControlError> {
    check_shape(name, q, n, n)?;
    check_finite(name, q)?;
    check_symmetric(name, q, sym_tol)?;
    let slack = (n.max(1) as f64) * f64::EPSILON * 10.0 * q.norm_max();
    // Fast path: Cholesky of Q + slack/2 I succeeding proves lambda_min(Q) > -slack/2 - O(n eps ||Q||) >= -slack
    // (the halved shift absorbs Cholesky's backward error), which is exactly what the eigenvalue test accepts.
    if n > 0 && slack > 0.0 && cholesky_ok_shifted(q, slack * 0.5) {
        return Ok(());
    }
    let lo = min_eigenvalue(name, q)?;
    if lo < -slack {
        return Err(ControlError::NotPositiveSemidefinite { name, min_eigenvalue: lo });
    }
    Ok(())
}

/// Validates an input weight: finite, square m x m, symmetric, positive definite (smallest eigenvalue above
/// m eps ||R||, i.e. numerically invertible).
pub fn validate_pd(
    name: &'static str,
    r: MatRef<'_, f64>,
    m: usize,
    sym_tol: f64,
) -> Result<(), ControlError> {
    check_shape(name, r, m, m)?;
    check_finite(name, r)?;
    check_symmetric(name, r, sym_tol)?;
    let lo = min_eigenvalue(name, r)?;
    if lo <= (m.max(1) as f64) * f64::EPSILON * 10.0 * r.norm_max() || lo <= 0.0 {
        return Err(ControlError::NotPositiveDefinite { name, min_eigenvalue: lo });
    }
    Ok(())
}

fn symmetrize(m: &mut Mat<f64>) {
    let n = m.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

fn all_finite(m: &Mat<f64>) -> bool {
    (0..m.ncols()).all(|j| m.col_as_slice(j).iter().all(|v| v.is_finite()))
}

/// Solves (R + B'PB) K = B'PA; R + B'PB is symmetric positive definite for R > 0, P >= 0.
fn optimal_gain(a: MatRef<'_, f64>, b: MatRef<'_, f64>, r: MatRef<'_, f64>, p: &Mat<f64>) -> Mat<f64> {
    let par = par_for(a.nrows());
    let pb = mul(p.as_ref(), b, par);
    let mut s = mul(b.transpose(), pb.as_ref(), par);
    s += r;
    let rhs = mul(pb.transpose(), a, par);
    solve_spd(&s, rhs.as_ref())
}

/// The DARE residual Q + A'PA - A'PB (R + B'PB)^-1 B'PA - P at (P, K(P)), and the relative residual
/// ||residual||_F / (||Q||_F + ||A'PA||_F + ||A'PB K||_F + ||P||_F): the backward-error-style normalisation
/// of Sun (1998, "Residual bounds of approximate solutions of the algebraic Riccati equation"), invariant to
/// scaling Q, R, P together.
fn residual_at(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    p: &Mat<f64>,
    k: &Mat<f64>,
) -> (Mat<f64>, f64) {
    let par = par_for(a.nrows());
    let pa = mul(p.as_ref(), a, par);
    let apa = mul(a.transpose(), pa.as_ref(), par);
    let bk = mul(b, k.as_ref(), par);
    let apbk = mul(pa.transpose(), bk.as_ref(), par); // (PA)' BK = A'PBK, P symmetric
    let mut res = &apa - &apbk;
    res += q;
    res -= p;
    symmetrize(&mut res);
    let denom = q.norm_l2() + apa.norm_l2() + apbk.norm_l2() + p.norm_l2();
    let rel = if denom > 0.0 { res.norm_l2() / denom } else { 0.0 };
    (res, rel)
}

/// Relative residual of a candidate solution P of the DARE (A, B, Q, R), as defined at [`DareSolution`].
pub fn relative_residual(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    p: MatRef<'_, f64>,
) -> f64 {
    let p = p.to_owned();
    let k = optimal_gain(a, b, r, &p);
    residual_at(a, b, q, &p, &k).1
}

/// Spectral radius of a square matrix (faer's real Schur based eigenvalues).
pub fn spectral_radius(m: MatRef<'_, f64>) -> Result<f64, ControlError> {
    if m.nrows() == 0 {
        return Ok(0.0);
    }
    let what = "closed-loop eigenvalues";
    let ev = eigenvalues(m).map_err(|_| ControlError::Decomposition { what })?;
    Ok(ev.iter().map(|z| z.norm()).fold(0.0, f64::max))
}

/// Eigenvalues of a real square matrix (faer's real Schur QR algorithm), sequential for small n.
fn eigenvalues(m: MatRef<'_, f64>) -> Result<Vec<c64>, evd::EvdError> {
    let n = m.nrows();
    let par = par_for(n);
    let (mut re, mut im) = (Diag::<f64>::zeros(n), Diag::<f64>::zeros(n));
    let no = evd::ComputeEigenvectors::No;
    let req = evd::evd_scratch::<f64>(n, no, no, par, Default::default());
    evd::evd_real(
        m,
        re.as_mut(),
        im.as_mut(),
        None,
        None,
        par,
        MemStack::new(&mut MemBuffer::new(req)),
        Default::default(),
    )?;
    Ok(re.column_vector().iter().zip(im.column_vector().iter()).map(|(&r, &i)| c64::new(r, i)).collect())
}

/// Squared Smith iteration for the Stein equation X = T' X T + M, rho(T) < 1 (Smith 1968): X_0 = M, T_0 = T,
/// X_{j+1} = X_j + T_j' X_j T_j, T_{j+1} = T_j^2, so X_j sums the first 2^j terms of sum_k (T')^k M T^k.
fn stein_smith(t: &Mat<f64>, m: &Mat<f64>, max_iter: usize) -> Result<Mat<f64>, ControlError> {
    let n = t.nrows();
    let par = par_for(n);
    let mut x = m.clone();
    let mut tj = t.clone();
    let mut xt = Mat::<f64>::zeros(n, n);
    let mut inc = Mat::<f64>::zeros(n, n);
    let mut t2 = Mat::<f64>::zeros(n, n);
    let mut change = f64::INFINITY;
    for _ in 0..max_iter {
        gemm(xt.as_mut(), Accum::Replace, x.as_ref(), tj.as_ref(), par);
        gemm(inc.as_mut(), Accum::Replace, tj.transpose(), xt.as_ref(), par);
        x += &inc;
        change = inc.norm_l2() / x.norm_l2().max(f64::MIN_POSITIVE);
        if !change.is_finite() {
            break;
        }
        if change <= f64::EPSILON {
            symmetrize(&mut x);
            return Ok(x);
        }
        gemm(t2.as_mut(), Accum::Replace, tj.as_ref(), tj.as_ref(), par);
        std::mem::swap(&mut tj, &mut t2);
    }
    Err(ControlError::NotConverged { stage: "Newton-Hewer Stein solve", iterations: max_iter, change })
}

/// Solves the DARE for the stabilising P and the gain K; see the module doc for the method and guarantees.
///
/// Errors: shape mismatch, non-finite entries, Q not symmetric PSD, R not symmetric PD, a non-stabilisable pair
/// or an unobservable unit-circle mode (both named by PBH), non-convergence, a residual above tolerance, or a
/// closed loop that is not stable by the margin.
pub fn solve_dare(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    opts: &DareOptions,
) -> Result<DareSolution, ControlError> {
    let n = a.nrows();
    let m = b.ncols();
    check_shape("A", a, n, n)?;
    check_shape("B", b, n, m)?;
    check_finite("A", a)?;
    check_finite("B", b)?;
    validate_psd("Q", q, n, opts.symmetry_tolerance)?;
    validate_pd("R", r, m, opts.symmetry_tolerance)?;
    if !(opts.residual_tolerance > 0.0 && opts.unit_circle_tolerance >= 0.0 && opts.doubling_tolerance > 0.0)
    {
        return Err(ControlError::InvalidParameter {
            name: "DareOptions tolerances",
            value: opts.residual_tolerance,
            reason: "tolerances must be positive",
        });
    }

    match solve_unchecked(a, b, q, r, opts) {
        Ok(sol) => Ok(sol),
        // The solve failed: name the structural cause if there is one, else report the numerical failure.
        Err(failure) => Err(diagnose(a, b, q, opts).err().unwrap_or(failure)),
    }
}

fn solve_unchecked(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    r: MatRef<'_, f64>,
    opts: &DareOptions,
) -> Result<DareSolution, ControlError> {
    let n = a.nrows();
    let par = par_for(n);
    // SDA initial values (Chu et al. 2004, eq. 2.3): A_0 = A, G_0 = B R^-1 B', H_0 = Q.
    let r_inv_bt = solve_spd(&r.to_owned(), b.transpose());
    let mut ak = a.to_owned();
    let mut gk = mul(b, r_inv_bt.as_ref(), par);
    symmetrize(&mut gk);
    let mut hk = q.to_owned();
    // Every buffer of the loop, allocated once: W's LU, the right-hand side [A_k, G_k] that the solve turns
    // into [X, Y] = W^-1 [A_k, G_k], one product temporary and the H increment.
    let mut lu = LuWorkspace::new(n, 2 * n);
    let mut xy = Mat::<f64>::zeros(n, 2 * n);
    let mut t = Mat::<f64>::zeros(n, n);
    let mut h_inc = Mat::<f64>::zeros(n, n);
    let mut iterations = 0;
    let mut change = f64::INFINITY;
    let mut predicted_converged = false;
    while iterations < opts.max_doubling_iterations {
        iterations += 1;
        // W = I + G_k H_k is invertible for G, H >= 0 (the eigenvalues of GH are real and nonnegative).
        gemm(lu.lu.as_mut(), Accum::Replace, gk.as_ref(), hk.as_ref(), par);
        for i in 0..n {
            lu.lu[(i, i)] += 1.0;
        }
        lu.factor();
        xy.as_mut().subcols_mut(0, n).copy_from(&ak);
        xy.as_mut().subcols_mut(n, n).copy_from(&gk);
        lu.solve(xy.as_mut());
        let (x, y) = xy.as_ref().split_at_col(n); // X = W^-1 A_k, Y = W^-1 G_k
                                                  // A_{k+1} = A_k W^-1 A_k; G_{k+1} = G_k + A_k W^-1 G_k A_k'; H_{k+1} = H_k + A_k' H_k W^-1 A_k, where
                                                  // H_k W^-1 = W^-T H_k (push-through identity, G and H symmetric) so the last term is (W^-1 A_k)' H_k A_k.
        gemm(t.as_mut(), Accum::Replace, ak.as_ref(), y, par);
        gemm(gk.as_mut(), Accum::Add, t.as_ref(), ak.transpose(), par);
        gemm(t.as_mut(), Accum::Replace, hk.as_ref(), ak.as_ref(), par);
        gemm(h_inc.as_mut(), Accum::Replace, x.transpose(), t.as_ref(), par);
        hk += &h_inc;
        gemm(t.as_mut(), Accum::Replace, ak.as_ref(), x, par);
        std::mem::swap(&mut ak, &mut t);
        symmetrize(&mut gk);
        symmetrize(&mut hk);
        if !all_finite(&hk) || !all_finite(&ak) || !all_finite(&gk) {
            return Err(ControlError::NotConverged {
                stage: "structured doubling",
                iterations,
                change: f64::INFINITY,
            });
        }
        let prev_change = change;
        change = h_inc.norm_l2() / hk.norm_l2().max(f64::MIN_POSITIVE);
        if change <= opts.doubling_tolerance || ak.norm_l2() == 0.0 {
            break;
        }
        // SDA converges quadratically (Lin & Xu 2006, Thm 3.1: ||H_k - P|| = O(rho(A_c)^(2^k))), so once in
        // that regime the next increment is predicted by c_{k+1} ~ c_k^2 (c_k / c_{k-1}^2) = c_k^3 / c_{k-1}^2.
        // When that prediction is already below the tolerance, the step that would only confirm it is skipped
        // (saves one of ~9 steps at n = 40). The regime guard c_k <= 1e-6 keeps linear (critical) convergence,
        // where the prediction is c_k / 4, iterating; the residual check below certifies the result either way.
        if change <= 1e-6
            && prev_change.is_finite()
            && change.powi(3) <= opts.doubling_tolerance * prev_change.powi(2)
        {
            predicted_converged = true;
            break;
        }
    }
    if !predicted_converged && change > opts.doubling_tolerance.max(1e-8) && ak.norm_l2() != 0.0 {
        return Err(ControlError::NotConverged { stage: "structured doubling", iterations, change });
    }

    // Newton–Hewer refinement in correction form: with K = K(P), A_c = A - BK, the Newton step dP solves
    // dP = A_c' dP A_c + DARE(P) (Hewer 1971); accept it only if it lowers the residual.
    let mut p = hk;
    let mut k = optimal_gain(a, b, r, &p);
    let (mut res, mut rel) = residual_at(a, b, q, &p, &k);
    let mut newton_steps = 0;
    for _ in 0..opts.max_newton_steps {
        // Doubling usually lands within 1e-13 already; a Newton step there only buys round-off.
        if rel <= 1e-13 {
            break;
        }
        let acl = a - mul(b, k.as_ref(), par);
        let Ok(dp) = stein_smith(&acl, &res, 64) else { break };
        let p_new = &p + &dp;
        let k_new = optimal_gain(a, b, r, &p_new);
        let (res_new, rel_new) = residual_at(a, b, q, &p_new, &k_new);
        if !(rel_new < rel) {
            break;
        }
        (p, k, res, rel) = (p_new, k_new, res_new, rel_new);
        newton_steps += 1;
    }
    let _ = res;
    if !rel.is_finite() || rel > opts.residual_tolerance {
        return Err(ControlError::ResidualTooLarge { residual: rel, tolerance: opts.residual_tolerance });
    }
    let acl = a - mul(b, k.as_ref(), par);
    let rho = spectral_radius(acl.as_ref())?;
    if !(rho < 1.0 - opts.unit_circle_tolerance) {
        return Err(ControlError::ClosedLoopNotStable {
            spectral_radius: rho,
            tolerance: opts.unit_circle_tolerance,
        });
    }
    Ok(DareSolution {
        p,
        k,
        relative_residual: rel,
        spectral_radius: rho,
        doubling_iterations: iterations,
        newton_steps,
    })
}

/// Smallest singular value of [A - lambda I, B] (`stacked = false`) or [A - lambda I; Q] (`stacked = true`).
fn pbh_sigma_min(
    a: MatRef<'_, f64>,
    other: MatRef<'_, f64>,
    lambda: c64,
    stacked: bool,
) -> Result<f64, ControlError> {
    let n = a.nrows();
    let k = if stacked { other.nrows() } else { other.ncols() };
    let shift = |i: usize, j: usize| {
        let d = if i == j { lambda } else { c64::new(0.0, 0.0) };
        c64::new(a[(i, j)], 0.0) - d
    };
    let mat = if stacked {
        Mat::<c64>::from_fn(
            n + k,
            n,
            |i, j| if i < n { shift(i, j) } else { c64::new(other[(i - n, j)], 0.0) },
        )
    } else {
        Mat::<c64>::from_fn(
            n,
            n + k,
            |i, j| if j < n { shift(i, j) } else { c64::new(other[(i, j - n)], 0.0) },
        )
    };
    let par = par_for(mat.nrows().max(mat.ncols()));
    let (rows, cols) = (mat.nrows(), mat.ncols());
    let mut sv = Diag::<c64>::zeros(rows.min(cols));
    let no = faer::linalg::svd::ComputeSvdVectors::No;
    let req = faer::linalg::svd::svd_scratch::<c64>(rows, cols, no, no, par, Default::default());
    let mut buf = MemBuffer::new(req);
    faer::linalg::svd::svd(
        mat.as_ref(),
        sv.as_mut(),
        None,
        None,
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| ControlError::Decomposition { what: "PBH test" })?;
    // Singular values are real; faer stores them in the complex scalar type of the matrix.
    Ok(sv.column_vector().iter().map(|z| z.re).fold(f64::INFINITY, f64::min))
}

/// PBH diagnosis of the two structural obstructions to a stabilising solution: an uncontrollable mode with
/// |lambda| >= 1 - tol, and a mode on the unit circle unobservable through Q.
pub fn diagnose(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    q: MatRef<'_, f64>,
    opts: &DareOptions,
) -> Result<(), ControlError> {
    let n = a.nrows();
    if n == 0 {
        return Ok(());
    }
    let ev = eigenvalues(a).map_err(|_| ControlError::Decomposition { what: "eigenvalues of A" })?;
    let scale_b = (a.norm_l2() + b.norm_l2()).max(f64::MIN_POSITIVE);
    let scale_q = (a.norm_l2() + q.norm_l2()).max(f64::MIN_POSITIVE);
    for (index, &lambda) in ev.iter().enumerate() {
        let modulus = lambda.norm();
        if modulus >= 1.0 - opts.unit_circle_tolerance {
            let pbh_sigma = pbh_sigma_min(a, b, lambda, false)?;
            if pbh_sigma <= opts.pbh_tolerance * scale_b {
                return Err(ControlError::NotStabilisable {
                    index,
                    re: lambda.re,
                    im: lambda.im,
                    modulus,
                    pbh_sigma,
                });
            }
        }
        if (modulus - 1.0).abs() <= opts.unit_circle_tolerance.max(opts.pbh_tolerance) {
            let pbh_sigma = pbh_sigma_min(a, q, lambda, true)?;
            if pbh_sigma <= opts.pbh_tolerance * scale_q {
                return Err(ControlError::UnobservableUnitCircleMode {
                    index,
                    re: lambda.re,
                    im: lambda.im,
                    modulus,
                    pbh_sigma,
                });
            }
        }
    }
    Ok(())
}
