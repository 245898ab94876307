//! The fitted lifted linear model: prediction, rollout and its wire form.

use super::{check_rollout, FitReport};
use crate::koopman::metrics::Predictor;
use crate::koopman::observables::{Lifting, LiftingSpec};
use crate::koopman::{check_finite, row_count, KoopmanError};
use crate::linalg::DMat;
use faer::{Mat, MatRef};
use serde::{Deserialize, Serialize};

/// A lifted linear model `z' = A z + B u (+ d)`, `y = C z`, `z = Psi(x)`; serialises with its lifting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ModelWire", into = "ModelWire")]
pub struct KoopmanModel {
    pub(super) lifting: Lifting,
    pub(super) a: Mat<f64>,
    pub(super) b: Mat<f64>,
    pub(super) c: Mat<f64>,
    pub(super) d: Option<Vec<f64>>,
    pub(super) report: FitReport,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct ModelWire {
    lifting: LiftingSpec,
    a: DMat,
    b: DMat,
    c: DMat,
    d: Option<Vec<f64>>,
    report: FitReport,
}

impl From<KoopmanModel> for ModelWire {
    fn from(m: KoopmanModel) -> Self {
        Self {
            a: DMat::from_faer(m.a.as_ref()),
            b: DMat::from_faer(m.b.as_ref()),
            c: DMat::from_faer(m.c.as_ref()),
            lifting: m.lifting.into(),
            d: m.d,
            report: m.report,
        }
    }
}

impl TryFrom<ModelWire> for KoopmanModel {
    type Error = KoopmanError;
    fn try_from(w: ModelWire) -> Result<Self, KoopmanError> {
        let lifting = Lifting::new(w.lifting)?;
        let big_m = lifting.dim();
        let conv = |what: &'static str, d: &DMat| {
            d.to_faer().map_err(|source| KoopmanError::Matrix { what, source })
        };
        let (a, b, c) = (conv("A", &w.a)?, conv("B", &w.b)?, conv("C", &w.c)?);
        for (what, got) in
            [("A rows", a.nrows()), ("A cols", a.ncols()), ("B rows", b.nrows()), ("C cols", c.ncols())]
        {
            if got != big_m {
                return Err(KoopmanError::DimensionMismatch { what, expected: big_m, got });
            }
        }
        if let Some(d) = &w.d {
            if d.len() != big_m {
                return Err(KoopmanError::DimensionMismatch {
                    what: "affine term",
                    expected: big_m,
                    got: d.len(),
                });
            }
            check_finite("affine term", d, big_m)?;
        }
        Ok(Self { lifting, a, b, c, d: w.d, report: w.report })
    }
}

impl KoopmanModel {
    /// Builds a model from given matrices (e.g. a hand-made or externally fitted one), checking shapes.
    pub fn from_parts(
        lifting: Lifting,
        a: Mat<f64>,
        b: Mat<f64>,
        c: Mat<f64>,
        d: Option<Vec<f64>>,
        report: FitReport,
    ) -> Result<Self, KoopmanError> {
        ModelWire {
            lifting: lifting.into(),
            a: DMat::from_faer(a.as_ref()),
            b: DMat::from_faer(b.as_ref()),
            c: DMat::from_faer(c.as_ref()),
            d,
            report,
        }
        .try_into()
    }

    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    pub fn b(&self) -> MatRef<'_, f64> {
        self.b.as_ref()
    }
    pub fn c(&self) -> MatRef<'_, f64> {
        self.c.as_ref()
    }
    /// The affine term `d`, if the model has one.
    pub fn affine(&self) -> Option<&[f64]> {
        self.d.as_deref()
    }
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }
    pub fn report(&self) -> &FitReport {
        &self.report
    }
    pub fn lifted_dim(&self) -> usize {
        self.a.nrows()
    }
    pub fn input_dim(&self) -> usize {
        self.b.ncols()
    }
    pub fn output_dim(&self) -> usize {
        self.c.nrows()
    }

    /// `z_next = A z + B u (+ d)`, allocation-free.
    pub fn step_lifted_into(&self, z: &[f64], u: &[f64], z_next: &mut [f64]) -> Result<(), KoopmanError> {
        let (big_m, m) = (self.lifted_dim(), self.input_dim());
        if z.len() != big_m || z_next.len() != big_m {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifted state",
                expected: big_m,
                got: if z.len() != big_m { z.len() } else { z_next.len() },
            });
        }
        if u.len() != m {
            return Err(KoopmanError::DimensionMismatch { what: "input", expected: m, got: u.len() });
        }
        match &self.d {
            Some(d) => z_next.copy_from_slice(d),
            None => z_next.fill(0.0),
        }
        for (j, zj) in z.iter().enumerate() {
            for (i, zn) in z_next.iter_mut().enumerate() {
                *zn += self.a[(i, j)] * zj;
            }
        }
        for (j, uj) in u.iter().enumerate() {
            for (i, zn) in z_next.iter_mut().enumerate() {
                *zn += self.b[(i, j)] * uj;
            }
        }
        Ok(())
    }

    /// `y = C z`, allocation-free.
    pub fn output_into(&self, z: &[f64], y: &mut [f64]) -> Result<(), KoopmanError> {
        if z.len() != self.lifted_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "lifted state",
                expected: self.lifted_dim(),
                got: z.len(),
            });
        }
        if y.len() != self.output_dim() {
            return Err(KoopmanError::DimensionMismatch {
                what: "output",
                expected: self.output_dim(),
                got: y.len(),
            });
        }
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = z.iter().enumerate().map(|(j, zj)| self.c[(i, j)] * zj).sum();
        }
        Ok(())
    }

    /// One-step prediction `y_{k+1} = C (A Psi(x_k) + B u_k + d)`.
    pub fn predict(&self, x: &[f64], u: &[f64]) -> Result<Vec<f64>, KoopmanError> {
        self.predict_n(x, u)
    }

    /// n-step prediction from `x_0` under the inputs `us` (rows of `input_dim`, one per step): returns the
    /// outputs `y_1..y_n`, row-major. The rollout stays in the lifted space (no re-lifting), which is what the
    /// linear model promises and what an LQR acting on it assumes.
    pub fn predict_n(&self, x0: &[f64], us: &[f64]) -> Result<Vec<f64>, KoopmanError> {
        let m = self.input_dim();
        let steps = if m == 0 { 1 } else { row_count("inputs", us, m)? };
        check_finite("inputs", us, m.max(1))?;
        let mut out = vec![0.0; steps * self.output_dim()];
        self.rollout_into(x0, us, steps, &mut out)?;
        Ok(out)
    }

    fn rollout_into(
        &self,
        x0: &[f64],
        us: &[f64],
        steps: usize,
        out: &mut [f64],
    ) -> Result<(), KoopmanError> {
        let (big_m, m, ny) = (self.lifted_dim(), self.input_dim(), self.output_dim());
        check_rollout(us, m, out, ny, steps)?;
        let mut z = vec![0.0; big_m];
        let mut zn = vec![0.0; big_m];
        self.lifting.lift_checked(x0, &mut z)?;
        for k in 0..steps {
            self.step_lifted_into(&z, &us[k * m..(k + 1) * m], &mut zn)?;
            std::mem::swap(&mut z, &mut zn);
            self.output_into(&z, &mut out[k * ny..(k + 1) * ny])?;
        }
        Ok(())
    }
}

impl Predictor for KoopmanModel {
    fn input_dim(&self) -> usize {
        self.lifting.input_dim()
    }
    fn control_dim(&self) -> usize {
        self.b.ncols()
    }
    fn output_dim(&self) -> usize {
        self.c.nrows()
    }
    fn rollout(&self, x0: &[f64], us: &[f64], steps: usize, out: &mut [f64]) -> Result<(), KoopmanError> {
        self.rollout_into(x0, us, steps, out)
    }
}
