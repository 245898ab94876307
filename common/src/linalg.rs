//! A serialisable dense matrix (row-major) for files and the wire, converting to and from `faer::Mat`.
//!
//! Numerics work on `faer::Mat<f64>`; anything that crosses a process boundary (bundles, learning
//! statistics) goes through [`DMat`] so that its JSON form is plain and checkable by any client.

use faer::Mat;
use serde::{Deserialize, Serialize};

/// A row-major dense matrix with its shape; `data.len() == rows * cols` is checked by [`DMat::validate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DMat {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

/// What is wrong with a [`DMat`] read from outside.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DMatError {
    #[error("matrix declares {rows}x{cols} = {} entries but carries {len}", rows * cols)]
    Shape { rows: usize, cols: usize, len: usize },
    #[error("matrix entry ({row}, {col}) is not finite ({value})")]
    NonFinite { row: usize, col: usize, value: f64 },
}

impl DMat {
    /// Checks shape and finiteness of every entry.
    pub fn validate(&self) -> Result<(), DMatError> {
        if self.rows.checked_mul(self.cols) != Some(self.data.len()) {
            return Err(DMatError::Shape { rows: self.rows, cols: self.cols, len: self.data.len() });
        }
        if let Some(i) = self.data.iter().position(|v| !v.is_finite()) {
            return Err(DMatError::NonFinite {
                row: i / self.cols.max(1),
                col: i % self.cols.max(1),
                value: self.data[i],
            });
        }
        Ok(())
    }

    /// Copies a faer matrix.
    pub fn from_faer(m: faer::MatRef<'_, f64>) -> Self {
        let (rows, cols) = (m.nrows(), m.ncols());
        let mut data = Vec::with_capacity(rows * cols);
        for i in 0..rows {
            for j in 0..cols {
                data.push(m[(i, j)]);
            }
        }
        Self { rows, cols, data }
    }

    /// Converts to a faer matrix after validating shape and finiteness.
    pub fn to_faer(&self) -> Result<Mat<f64>, DMatError> {
        self.validate()?;
        Ok(Mat::from_fn(self.rows, self.cols, |i, j| self.data[i * self.cols + j]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_validation() {
        let m = Mat::from_fn(2, 3, |i, j| (i * 3 + j) as f64);
        let d = DMat::from_faer(m.as_ref());
        assert_eq!(d.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(d.to_faer().unwrap(), m);
        let bad = DMat { rows: 2, cols: 2, data: vec![1.0; 3] };
        assert!(matches!(bad.validate(), Err(DMatError::Shape { len: 3, .. })));
        let nan = DMat { rows: 1, cols: 2, data: vec![1.0, f64::NAN] };
        assert!(matches!(nan.validate(), Err(DMatError::NonFinite { row: 0, col: 1, .. })));
    }
}
