//! Constrained reference preview for SA-KLQR: the region's own LQR cost, minimised over a finite horizon
//! that sees the known future reference, under the input bounds.
//!
//! Why: the paper's law u = -K z + K_r v + K_I sum(e) is static in the reference and blind to the input
//! limits. On the cell the roll increment is bounded (the arm's roll-rate limit), and at 2 Hz the reference
//! asks for more roll rate than the arm has for a good part of each cycle; a static law then turns late at
//! every reversal, because it only reverses once the error has. Knowing the reference ahead (a sampling plan
//! or an experiment's wave is known in advance), the optimal input under the bound starts turning early.
//!
//! What is solved each cycle, in the deviation coordinates of [`super::lqr`] (dz = z - z0, dr = r - y0,
//! du = u - u0, augmented state x = [dz; xi] with xi' = xi + dr - C dz), is
//!
//!   min over du_0..du_{N-1}   sum_{j<N} [ xt_j' Q_a xt_j + (du_j - N_u dr_j)' R (du_j - N_u dr_j) ]
//!                             + xt_N' P xt_N,        xt_j = x_j - [N_z dr_j; 0],
//!   subject to                u_min <= u0 + du_j <= u_max,
//!
//! with Q_a = blkdiag(Q, Q_I), R the region's weights and P the stabilising solution of the region's DARE
//! (the same design that gave K, K_r and K_I). With P as the terminal weight the unconstrained minimiser's
//! first move is exactly the region's LQR law when the reference is constant over the horizon (dynamic
//! programming: P is the cost-to-go of the infinite-horizon problem), so this is SA-KLQR wherever the bounds
//! are slack and the reference is steady — the receding-horizon form of constrained LQR (Scokaert & Rawlings
//! 1998, "Constrained linear quadratic regulation", IEEE TAC 43(8); Chmielewski & Manousiouthakis 1996) — and
//! an LQ preview law (Tomizuka 1975) where it is not. Only the first move is applied; the next cycle solves
//! again from the measured state.
//!
//! Condensed, the problem is the box-constrained QP min v' H v + 2 g' v over the inputs v (N m, absolute,
//! u_j = u0 + du_j), with H fixed per region and g = F_z z + F_xi xi + F_r [r_0; ..; r_N] + g0 linear in the
//! lifted state, the integrator and the reference over the horizon ([`PreviewDesign`], computed offline).
//! [`BoxQp`] solves it on line with a primal active-set method (Nocedal & Wright 2006, Algorithm 16.3, for
//! bound constraints), warm-started from the previous cycle's shifted solution; every iterate is feasible, so
//! an iteration cap bounds the time and still yields an input within the bounds.

use super::dare::validate_pd;
use super::lqr::{LqrGains, TrackingWeights};
use super::{check_model, check_shape, ControlError, DareOptions};
use faer::{Mat, MatRef};

/// Largest preview horizon accepted (steps): H is (N m)^2 and each active-set iteration factors it.
pub const MAX_PREVIEW_HORIZON: usize = 400;

/// One region's condensed preview QP (module doc): H (nv x nv), F_z (nv x n), F_xi (nv x p),
/// F_r (nv x (N + 1) p) and g0 (nv), all row-major, nv = N m.
#[derive(Debug, Clone, PartialEq)]
pub struct PreviewDesign {
    pub horizon: usize,
    pub n: usize,
    pub m: usize,
    pub p: usize,
    pub h: Vec<f64>,
    pub f_z: Vec<f64>,
    pub f_xi: Vec<f64>,
    pub f_r: Vec<f64>,
    pub g0: Vec<f64>,
}

impl PreviewDesign {
    /// Number of decision variables, N m.
    pub fn nv(&self) -> usize {
        self.horizon * self.m
    }
}

/// Designs the preview QP of one region from its model (A n x n, B n x m, C p x n), weights and the LQR
/// gains [`super::design_tracking_lqr`] computed for them (their DARE solution is the terminal weight).
pub fn design_preview(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    weights: &TrackingWeights,
    gains: &LqrGains,
    horizon: usize,
) -> Result<PreviewDesign, ControlError> {
    let (n, m, p) = (gains.n(), gains.m(), gains.p());
    if horizon == 0 || horizon > MAX_PREVIEW_HORIZON {
        return Err(ControlError::InvalidParameter {
            name: "preview_horizon",
            value: horizon as f64,
            reason: "the preview horizon must be between 1 and 400 steps",
        });
    }
    check_model(a, b, c)?;
    check_shape("A", a, n, n)?;
    check_shape("B", b, n, m)?;
    check_shape("C", c, p, n)?;
    check_shape("Q", weights.q.as_ref(), n, n)?;
    check_shape("Q_I", weights.q_integral.as_ref(), p, p)?;
    validate_pd("R", weights.r.as_ref(), m, DareOptions::default().symmetry_tolerance)?;
    let na = n + p;
    check_shape("P", gains.dare.p.as_ref(), na, na)?;
    let nv = horizon * m;
    let nr = (horizon + 1) * p;

    // Augmented model (super::lqr): x' = A_a x + B_a du + E_a dr.
    let aa = Mat::<f64>::from_fn(na, na, |i, j| match (i < n, j < n) {
        (true, true) => a[(i, j)],
        (true, false) => 0.0,
        (false, true) => -c[(i - n, j)],
        (false, false) => (i == j) as u8 as f64,
    });
    let qa = Mat::<f64>::from_fn(na, na, |i, j| match (i < n, j < n) {
        (true, true) => weights.q[(i, j)],
        (false, false) => weights.q_integral[(i - n, j - n)],
        _ => 0.0,
    });
    let pt = &gains.dare.p;

    // Sensitivities of x_j: to x_0 (Phi_j = A_a^j), to the inputs (S_j, na x nv) and to the reference
    // (G_j, na x nr); the stage's error subtracts the target [N_z dr_j; 0] (D_j = G_j - T at block j).
    let mut phi = Mat::<f64>::identity(na, na);
    let mut s = Mat::<f64>::zeros(na, nv);
    let mut g = Mat::<f64>::zeros(na, nr);
    let mut h = Mat::<f64>::zeros(nv, nv);
    let mut f_x = Mat::<f64>::zeros(nv, na);
    let mut f_r = Mat::<f64>::zeros(nv, nr);
    for j in 0..=horizon {
        let w = if j < horizon { &qa } else { pt };
        let mut d = g.clone();
        for row in 0..n {
            for k in 0..p {
                d[(row, j * p + k)] -= gains.n_z[(row, k)];
            }
        }
        let ws = w * &s;
        h += s.transpose() * &ws;
        f_x += ws.transpose() * &phi;
        f_r += ws.transpose() * &d;
        if j == horizon {
            break;
        }
        // Step j -> j + 1.
        let mut s_next = &aa * &s;
        for row in 0..n {
            for k in 0..m {
                s_next[(row, j * m + k)] += b[(row, k)];
            }
        }
        let mut g_next = &aa * &g;
        for k in 0..p {
            g_next[(n + k, j * p + k)] += 1.0;
        }
        phi = &aa * &phi;
        s = s_next;
        g = g_next;
    }
    // Input stages: (du_j - N_u dr_j)' R (du_j - N_u dr_j).
    let rnu = &weights.r * &gains.n_u; // m x p
    for j in 0..horizon {
        for i in 0..m {
            for k in 0..m {
                h[(j * m + i, j * m + k)] += weights.r[(i, k)];
            }
            for k in 0..p {
                f_r[(j * m + i, j * p + k)] -= rnu[(i, k)];
            }
        }
    }
    // Symmetrise H against round-off.
    for i in 0..nv {
        for j in 0..i {
            let v = 0.5 * (h[(i, j)] + h[(j, i)]);
            h[(i, j)] = v;
            h[(j, i)] = v;
        }
    }
    // From deviations to absolute z, r and u: g = F_x [z - z0; xi] + F_r (R - 1 y0) + H (v - 1 u0) terms.
    let mut g0 = vec![0.0; nv];
    for (row, g0r) in g0.iter_mut().enumerate() {
        let mut acc = 0.0;
        for col in 0..n {
            acc -= f_x[(row, col)] * gains.z0[col];
        }
        for jj in 0..=horizon {
            for k in 0..p {
                acc -= f_r[(row, jj * p + k)] * gains.y0[k];
            }
        }
        for jj in 0..horizon {
            for k in 0..m {
                acc -= h[(row, jj * m + k)] * gains.u0[k];
            }
        }
        *g0r = acc;
    }
    let flat = |mat: &Mat<f64>, c0: usize, cols: usize| -> Vec<f64> {
        let mut out = Vec::with_capacity(mat.nrows() * cols);
        for row in 0..mat.nrows() {
            out.extend((c0..c0 + cols).map(|col| mat[(row, col)]));
        }
        out
    };
    let design = PreviewDesign {
        horizon,
        n,
        m,
        p,
        h: flat(&h, 0, nv),
        f_z: flat(&f_x, 0, n),
        f_xi: flat(&f_x, n, p),
        f_r: flat(&f_r, 0, nr),
        g0,
    };
    for (name, v) in [
        ("preview H", &design.h),
        ("preview F_z", &design.f_z),
        ("preview F_xi", &design.f_xi),
        ("preview F_r", &design.f_r),
        ("preview g0", &design.g0),
    ] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(ControlError::NonFinite { name, row: i, col: 0, value: v[i] });
        }
    }
    Ok(design)
}

/// How a [`BoxQp::solve`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QpOutcome {
    /// Active-set iterations (each one factorisation of the free block).
    pub iterations: usize,
    /// Whether the KKT conditions hold to tolerance; if not, the returned point is the last (feasible) iterate.
    pub converged: bool,
    /// Variables at a bound at the solution.
    pub active: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bound {
    Free,
    Lower,
    Upper,
}

/// Preallocated primal active-set solver of min v' H v + 2 g' v subject to lo <= v <= hi, H symmetric
/// positive definite (module doc). [`BoxQp::solve`] never allocates.
#[derive(Debug, Clone)]
pub struct BoxQp {
    nv: usize,
    max_iter: usize,
    status: Vec<Bound>,
    free: Vec<usize>,
    chol: Vec<f64>,
    rhs: Vec<f64>,
    grad: Vec<f64>,
}

impl BoxQp {
    /// A solver for `nv` variables that stops after `max_iter` active-set iterations.
    pub fn new(nv: usize, max_iter: usize) -> Self {
        Self {
            nv,
            max_iter: max_iter.max(1),
            status: vec![Bound::Free; nv],
            free: Vec::with_capacity(nv),
            chol: vec![0.0; nv * nv],
            rhs: vec![0.0; nv],
            grad: vec![0.0; nv],
        }
    }

    /// Number of variables.
    pub fn nv(&self) -> usize {
        self.nv
    }

    /// Solves from the warm start in `v` (clamped into the bounds first); the solution overwrites `v`.
    /// `h` is nv x nv row-major; every slice has the solver's size (debug-asserted; the caller sizes them
    /// once). lo <= hi is the caller's to guarantee.
    pub fn solve(&mut self, h: &[f64], g: &[f64], lo: &[f64], hi: &[f64], v: &mut [f64]) -> QpOutcome {
        let nv = self.nv;
        debug_assert!(
            h.len() == nv * nv && g.len() == nv && lo.len() == nv && hi.len() == nv && v.len() == nv
        );
        let scale = lo.iter().chain(hi).map(|x| x.abs()).filter(|x| x.is_finite()).fold(0.0, f64::max);
        let tol = 1e-12 + 1e-9 * scale;
        for i in 0..nv {
            v[i] = v[i].clamp(lo[i], hi[i]);
            self.status[i] = if v[i] <= lo[i] {
                Bound::Lower
            } else if v[i] >= hi[i] {
                Bound::Upper
            } else {
                Bound::Free
            };
        }
        let mut out = QpOutcome::default();
        while out.iterations < self.max_iter {
            out.iterations += 1;
            // Equality-constrained step: H_FF v_F = -(g_F + H_FB v_B).
            self.free.clear();
            self.free.extend((0..nv).filter(|&i| self.status[i] == Bound::Free));
            let nf = self.free.len();
            if nf > 0 {
                for (a, &i) in self.free.iter().enumerate() {
                    let mut r = -g[i];
                    for j in 0..nv {
                        if self.status[j] != Bound::Free {
                            r -= h[i * nv + j] * v[j];
                        }
                    }
                    self.rhs[a] = r;
                    for (bb, &j) in self.free.iter().enumerate().take(a + 1) {
                        self.chol[a * nv + bb] = h[i * nv + j];
                    }
                }
                if !cholesky_solve(&mut self.chol, nv, nf, &mut self.rhs) {
                    return out; // not positive definite to round-off: keep the feasible iterate
                }
                // Step toward the equality solution, as far as the bounds allow.
                let (mut alpha, mut block) = (1.0f64, None);
                let mut step = 0.0f64;
                for (a, &i) in self.free.iter().enumerate() {
                    let d = self.rhs[a] - v[i];
                    step = step.max(d.abs());
                    let t = if d < 0.0 {
                        (lo[i] - v[i]) / d
                    } else if d > 0.0 {
                        (hi[i] - v[i]) / d
                    } else {
                        f64::INFINITY
                    };
                    if t < alpha {
                        alpha = t.max(0.0);
                        block = Some((i, d < 0.0));
                    }
                }
                if step > tol {
                    for (a, &i) in self.free.iter().enumerate() {
                        v[i] = (v[i] + alpha * (self.rhs[a] - v[i])).clamp(lo[i], hi[i]);
                    }
                    if let Some((i, at_lower)) = block {
                        v[i] = if at_lower { lo[i] } else { hi[i] };
                        self.status[i] = if at_lower { Bound::Lower } else { Bound::Upper };
                        continue;
                    }
                }
            }
            // At the minimiser on this working set: check the bound multipliers (the gradient's sign).
            for i in 0..nv {
                let mut acc = g[i];
                for j in 0..nv {
                    acc += h[i * nv + j] * v[j];
                }
                self.grad[i] = acc;
            }
            let mut worst = (0.0, None);
            for i in 0..nv {
                let lambda = match self.status[i] {
                    Bound::Free => continue,
                    Bound::Lower => self.grad[i],
                    Bound::Upper => -self.grad[i],
                };
                let gscale = tol * (1.0 + h[i * nv + i].abs());
                if lambda < -gscale && lambda < worst.0 {
                    worst = (lambda, Some(i));
                }
            }
            match worst.1 {
                Some(i) => self.status[i] = Bound::Free,
                None => {
                    out.converged = true;
                    break;
                }
            }
        }
        out.active = self.status.iter().filter(|s| **s != Bound::Free).count();
        out
    }
}

/// In-place Cholesky of the leading nf x nf block of `a` (lower triangle, row stride `stride`) and solve
/// of a x = b into `b`. False if a pivot is not positive (not positive definite to round-off).
fn cholesky_solve(a: &mut [f64], stride: usize, nf: usize, b: &mut [f64]) -> bool {
    for j in 0..nf {
        let mut d = a[j * stride + j];
        for k in 0..j {
            d -= a[j * stride + k] * a[j * stride + k];
        }
        if !(d > 0.0) || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[j * stride + j] = d;
        for i in j + 1..nf {
            let mut s = a[i * stride + j];
            for k in 0..j {
                s -= a[i * stride + k] * a[j * stride + k];
            }
            a[i * stride + j] = s / d;
        }
    }
    for i in 0..nf {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * stride + k] * b[k];
        }
        b[i] = s / a[i * stride + i];
    }
    for i in (0..nf).rev() {
        let mut s = b[i];
        for k in i + 1..nf {
            s -= a[k * stride + i] * b[k];
        }
        b[i] = s / a[i * stride + i];
    }
    true
}
