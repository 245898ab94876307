//! Sensor calibration: the embedded FSR's ADC counts to newtons, and the pad's per-cell gain and offset.
//!
//! The FSR inside the wet sponge under-registers at low force and over-registers near full compression
//! (paper, "Embedded FSR Sensor Behavior Evaluation"), so a single gain is wrong; the characterisation is a
//! measured table interpolated monotonically (a force must never decrease as the count rises).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::drivers::DriverError;
use crate::hal::{PadFrame, PAD_CELLS};

/// ADC counts to newtons from a characterisation table, by monotone piecewise-cubic Hermite
/// interpolation (Fritsch & Carlson 1980, with the Fritsch–Butland harmonic-mean slopes as in
/// Moler's `pchip`): it passes through every point and never overshoots, so monotone data stay monotone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForceCalibration {
    adc: Vec<f64>,
    newtons: Vec<f64>,
    slopes: Vec<f64>,
}

impl ForceCalibration {
    /// Builds from `(adc count, newtons)` points: at least two, finite, counts strictly increasing,
    /// forces non-decreasing.
    pub fn new(points: &[(f64, f64)]) -> Result<Self, DriverError> {
        if points.len() < 2 {
            return Err(DriverError::BadCalibrationTable {
                index: points.len(),
                reason: "needs at least two points",
            });
        }
        for (i, &(x, y)) in points.iter().enumerate() {
            if !x.is_finite() || !y.is_finite() {
                return Err(DriverError::BadCalibrationTable { index: i, reason: "non-finite value" });
            }
            if i > 0 {
                let (px, py) = points[i - 1];
                if x <= px {
                    return Err(DriverError::BadCalibrationTable {
                        index: i,
                        reason: "ADC counts must strictly increase",
                    });
                }
                if y < py {
                    return Err(DriverError::BadCalibrationTable {
                        index: i,
                        reason: "force decreases as the count rises",
                    });
                }
            }
        }
        let adc: Vec<f64> = points.iter().map(|p| p.0).collect();
        let newtons: Vec<f64> = points.iter().map(|p| p.1).collect();
        let slopes = pchip_slopes(&adc, &newtons);
        Ok(Self { adc, newtons, slopes })
    }

    /// Parses a CSV table with a header and columns `adc,newtons`.
    pub fn from_csv(text: &str) -> Result<Self, DriverError> {
        let mut rd =
            csv::ReaderBuilder::new().has_headers(true).trim(csv::Trim::All).from_reader(text.as_bytes());
        let mut pts = Vec::new();
        for (i, rec) in rd.records().enumerate() {
            let rec =
                rec.map_err(|_| DriverError::BadCalibrationTable { index: i, reason: "unreadable CSV row" })?;
            let field = |k: usize| rec.get(k).and_then(|s| s.parse::<f64>().ok());
            match (field(0), field(1)) {
                (Some(a), Some(n)) => pts.push((a, n)),
                _ => {
                    return Err(DriverError::BadCalibrationTable {
                        index: i,
                        reason: "row is not `adc,newtons` numbers",
                    })
                }
            }
        }
        Self::new(&pts)
    }

    /// Reads a characterisation table file (`adc,newtons` CSV, see [`from_csv`](Self::from_csv)); an
    /// unreadable or invalid file is refused naming the file and what is wrong with it.
    pub fn load(path: &Path) -> Result<Self, DriverError> {
        let text = std::fs::read_to_string(path).map_err(|e| calibration_file(path, e.to_string()))?;
        Self::from_csv(&text).map_err(|e| calibration_file(path, e.to_string()))
    }

    /// Newtons for an ADC count. Counts outside the table saturate at its ends: extrapolating a sponge's
    /// characterisation is guesswork, and [`in_range`](Self::in_range) lets the caller flag it.
    pub fn newtons(&self, adc: u16) -> f64 {
        let x = f64::from(adc).clamp(self.adc[0], self.adc[self.adc.len() - 1]);
        // The interval [x_k, x_k+1] holding x.
        let k = self.adc.partition_point(|&a| a <= x).clamp(1, self.adc.len() - 1) - 1;
        let h = self.adc[k + 1] - self.adc[k];
        let t = (x - self.adc[k]) / h;
        let (t2, t3) = (t * t, t * t * t);
        let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
        let h10 = t3 - 2.0 * t2 + t;
        let h01 = -2.0 * t3 + 3.0 * t2;
        let h11 = t3 - t2;
        h00 * self.newtons[k]
            + h10 * h * self.slopes[k]
            + h01 * self.newtons[k + 1]
            + h11 * h * self.slopes[k + 1]
    }

    /// True when `adc` lies inside the characterised range.
    pub fn in_range(&self, adc: u16) -> bool {
        let x = f64::from(adc);
        x >= self.adc[0] && x <= self.adc[self.adc.len() - 1]
    }

    /// The table's points.
    pub fn points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.adc.iter().copied().zip(self.newtons.iter().copied())
    }

    /// One line for reports.
    pub fn describe(&self) -> String {
        let n = self.adc.len();
        format!(
            "{n}-point table, ADC {:.0}..{:.0} -> {:.2}..{:.2} N (monotone cubic)",
            self.adc[0],
            self.adc[n - 1],
            self.newtons[0],
            self.newtons[n - 1]
        )
    }
}

fn calibration_file(path: &Path, reason: String) -> DriverError {
    DriverError::BadCalibrationFile { path: path.display().to_string(), reason }
}

/// Fritsch–Carlson / Fritsch–Butland derivative estimates at the knots.
fn pchip_slopes(x: &[f64], y: &[f64]) -> Vec<f64> {
    let n = x.len();
    let h: Vec<f64> = (0..n - 1).map(|k| x[k + 1] - x[k]).collect();
    let delta: Vec<f64> = (0..n - 1).map(|k| (y[k + 1] - y[k]) / h[k]).collect();
    if n == 2 {
        return vec![delta[0]; 2];
    }
    let mut d = vec![0.0; n];
    for k in 1..n - 1 {
        if delta[k - 1] * delta[k] > 0.0 {
            let w1 = 2.0 * h[k] + h[k - 1];
            let w2 = h[k] + 2.0 * h[k - 1];
            d[k] = (w1 + w2) / (w1 / delta[k - 1] + w2 / delta[k]);
        }
    }
    // One-sided three-point end slopes, limited to keep monotonicity (Moler, "Numerical Computing with
    // MATLAB", pchip).
    let end = |h0: f64, h1: f64, d0: f64, d1: f64| {
        let s = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
        if s * d0 <= 0.0 {
            0.0
        } else if d0 * d1 <= 0.0 && s.abs() > 3.0 * d0.abs() {
            3.0 * d0
        } else {
            s
        }
    };
    d[0] = end(h[0], h[1], delta[0], delta[1]);
    d[n - 1] = end(h[n - 2], h[n - 3], delta[n - 2], delta[n - 3]);
    d
}

/// Per-cell pad calibration: `value = gain * max(raw - offset, 0)` (newtons per cell, or any unit the
/// gains were fitted in).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PadCalibration {
    pub gain: [[f64; PAD_CELLS]; PAD_CELLS],
    pub offset: [[f64; PAD_CELLS]; PAD_CELLS],
}

impl PadCalibration {
    /// Parses a JSON file `{"gain": [[..16..]; 16], "offset": [[..16..]; 16]}` (row-major as the pad's
    /// frames) and validates every cell as [`new`](Self::new) does.
    pub fn from_json(text: &str) -> Result<Self, DriverError> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct File {
            gain: [[f64; PAD_CELLS]; PAD_CELLS],
            offset: [[f64; PAD_CELLS]; PAD_CELLS],
        }
        let f: File = serde_json::from_str(text).map_err(|e| DriverError::BadPadCalibrationFile {
            reason: format!("not a 16x16 gain/offset JSON table: {e}"),
        })?;
        Self::new(f.gain, f.offset)
    }

    /// Reads a per-cell calibration file (see [`from_json`](Self::from_json)); an unreadable or invalid
    /// file is refused naming the file and what is wrong with it.
    pub fn load(path: &Path) -> Result<Self, DriverError> {
        let text = std::fs::read_to_string(path).map_err(|e| calibration_file(path, e.to_string()))?;
        Self::from_json(&text).map_err(|e| calibration_file(path, e.to_string()))
    }

    /// The same gain and offset for every cell.
    pub fn uniform(gain: f64, offset: f64) -> Result<Self, DriverError> {
        Self::new([[gain; PAD_CELLS]; PAD_CELLS], [[offset; PAD_CELLS]; PAD_CELLS])
    }

    /// Validates: gains finite and >= 0, offsets finite within the 12-bit range.
    pub fn new(
        gain: [[f64; PAD_CELLS]; PAD_CELLS],
        offset: [[f64; PAD_CELLS]; PAD_CELLS],
    ) -> Result<Self, DriverError> {
        for r in 0..PAD_CELLS {
            for c in 0..PAD_CELLS {
                if !(gain[r][c].is_finite() && gain[r][c] >= 0.0) {
                    return Err(DriverError::BadPadCalibration {
                        row: r,
                        col: c,
                        reason: "gain must be finite and >= 0",
                    });
                }
                if !(offset[r][c].is_finite() && (0.0..=4095.0).contains(&offset[r][c])) {
                    return Err(DriverError::BadPadCalibration {
                        row: r,
                        col: c,
                        reason: "offset must be within 0..=4095",
                    });
                }
            }
        }
        Ok(Self { gain, offset })
    }

    /// Fits each cell from the mean of unloaded frames (offset) and of frames under a known uniform load
    /// of `load_per_cell` (gain = load / (loaded - offset)). A cell that does not respond is an error.
    pub fn fit(unloaded: &[PadFrame], loaded: &[PadFrame], load_per_cell: f64) -> Result<Self, DriverError> {
        if unloaded.is_empty() || loaded.is_empty() {
            return Err(DriverError::BadPadCalibration {
                row: 0,
                col: 0,
                reason: "needs unloaded and loaded frames",
            });
        }
        if !(load_per_cell.is_finite() && load_per_cell > 0.0) {
            return Err(DriverError::BadPadCalibration {
                row: 0,
                col: 0,
                reason: "reference load must be finite and > 0",
            });
        }
        let mean = |frames: &[PadFrame], r: usize, c: usize| {
            frames.iter().map(|f| f64::from(f.cells[r][c])).sum::<f64>() / frames.len() as f64
        };
        let mut gain = [[0.0; PAD_CELLS]; PAD_CELLS];
        let mut offset = [[0.0; PAD_CELLS]; PAD_CELLS];
        for r in 0..PAD_CELLS {
            for c in 0..PAD_CELLS {
                let (z, l) = (mean(unloaded, r, c), mean(loaded, r, c));
                // Under one count of response the cell is dead or disconnected, not just insensitive.
                if l - z < 1.0 {
                    return Err(DriverError::BadPadCalibration {
                        row: r,
                        col: c,
                        reason: "cell does not respond to the load",
                    });
                }
                offset[r][c] = z;
                gain[r][c] = load_per_cell / (l - z);
            }
        }
        Self::new(gain, offset)
    }

    /// Calibrated cell values into `out` (no allocation).
    pub fn apply(&self, frame: &PadFrame, out: &mut [[f64; PAD_CELLS]; PAD_CELLS]) {
        for (r, row) in out.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.gain[r][c] * (f64::from(frame.cells[r][c]) - self.offset[r][c]).max(0.0);
            }
        }
    }

    /// One line for reports.
    pub fn describe(&self) -> String {
        let g = self.gain.iter().flatten();
        let (lo, hi) = g.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
        let mean_off = self.offset.iter().flatten().sum::<f64>() / (PAD_CELLS * PAD_CELLS) as f64;
        format!("per-cell: gain {lo:.3e}..{hi:.3e} per count, mean offset {mean_off:.1} counts")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sponge-like curve: flat start (under-registration), steep end (over-registration).
    fn sponge() -> ForceCalibration {
        ForceCalibration::new(&[
            (0.0, 0.0),
            (400.0, 0.5),
            (1200.0, 2.0),
            (2500.0, 6.0),
            (3500.0, 9.0),
            (4095.0, 10.0),
        ])
        .unwrap()
    }

    #[test]
    fn passes_through_every_knot() {
        let c = sponge();
        for (a, n) in c.points().collect::<Vec<_>>() {
            // Knots are reproduced to rounding (1e-12 N).
            assert!((c.newtons(a as u16) - n).abs() < 1e-12, "knot {a}");
        }
    }

    #[test]
    fn is_monotone_and_bounded_by_neighbouring_knots() {
        let c = sponge();
        let mut prev = c.newtons(0);
        for adc in 1..=4095u16 {
            let f = c.newtons(adc);
            assert!(f >= prev - 1e-12, "decreases at {adc}: {f} < {prev}");
            prev = f;
        }
        // No overshoot on a flat segment: a plateau stays a plateau.
        let flat = ForceCalibration::new(&[(0.0, 0.0), (1000.0, 3.0), (2000.0, 3.0), (3000.0, 8.0)]).unwrap();
        for adc in 1000..=2000u16 {
            assert!((flat.newtons(adc) - 3.0).abs() < 1e-12, "overshoot at {adc}: {}", flat.newtons(adc));
        }
    }

    #[test]
    fn two_points_is_linear_and_ends_saturate() {
        let c = ForceCalibration::new(&[(100.0, 1.0), (1100.0, 11.0)]).unwrap();
        assert!((c.newtons(600) - 6.0).abs() < 1e-12);
        assert_eq!(c.newtons(0), 1.0);
        assert_eq!(c.newtons(4095), 11.0);
        assert!(!c.in_range(50) && c.in_range(100));
    }

    #[test]
    fn bad_tables_name_the_point() {
        let e = ForceCalibration::new(&[(0.0, 0.0), (10.0, 1.0), (10.0, 2.0)]).unwrap_err();
        assert_eq!(
            e,
            DriverError::BadCalibrationTable { index: 2, reason: "ADC counts must strictly increase" }
        );
        let e = ForceCalibration::new(&[(0.0, 1.0), (10.0, 0.5)]).unwrap_err();
        assert_eq!(
            e,
            DriverError::BadCalibrationTable { index: 1, reason: "force decreases as the count rises" }
        );
        let e = ForceCalibration::new(&[(0.0, f64::NAN), (10.0, 0.5)]).unwrap_err();
        assert!(matches!(e, DriverError::BadCalibrationTable { index: 0, .. }));
        assert!(ForceCalibration::new(&[(0.0, 0.0)]).is_err());
    }

    #[test]
    fn csv_table_parses_and_reports_bad_rows() {
        let c = ForceCalibration::from_csv("adc,newtons\n0,0\n2048,4.5\n4095,10\n").unwrap();
        assert_eq!(c.points().count(), 3);
        let e = ForceCalibration::from_csv("adc,newtons\n0,0\nx,4.5\n").unwrap_err();
        assert!(matches!(e, DriverError::BadCalibrationTable { index: 1, .. }));
    }

    #[test]
    fn pad_fit_recovers_per_cell_gain_and_offset() {
        let frame = |f: &dyn Fn(usize, usize) -> u16| {
            let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
            for (r, row) in cells.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = f(r, c);
                }
            }
            PadFrame { stamp: 0, cells, seq: 0 }
        };
        let off = |r: usize, c: usize| (50 + r + c) as u16;
        let resp = |r: usize, c: usize| (1000 + 10 * r + c) as u16;
        let zero = frame(&|r, c| off(r, c));
        let loaded = frame(&|r, c| off(r, c) + resp(r, c));
        let cal = PadCalibration::fit(&[zero], &[loaded], 2.0).unwrap();
        let mut out = [[0.0; PAD_CELLS]; PAD_CELLS];
        cal.apply(&loaded, &mut out);
        for row in &out {
            for v in row {
                assert!((v - 2.0).abs() < 1e-12, "every cell reads the reference load: {v}");
            }
        }
        cal.apply(&zero, &mut out);
        assert!(out.iter().flatten().all(|v| *v == 0.0));
        let mut dead = loaded;
        dead.cells[4][9] = off(4, 9);
        let e = PadCalibration::fit(&[zero], &[dead], 2.0).unwrap_err();
        assert!(matches!(e, DriverError::BadPadCalibration { row: 4, col: 9, .. }));
    }

    #[test]
    fn calibration_files_load_or_are_refused_naming_file_and_fault() {
        let d = tempfile::tempdir().unwrap();
        let good = d.path().join("fsr.csv");
        std::fs::write(&good, "adc,newtons\n0,0\n2048,4.5\n4095,10\n").unwrap();
        assert_eq!(ForceCalibration::load(&good).unwrap().points().count(), 3);
        let bad = d.path().join("fsr-bad.csv");
        std::fs::write(&bad, "adc,newtons\n0,0\n2048,4.5\n1000,10\n").unwrap();
        let e = ForceCalibration::load(&bad).unwrap_err();
        let DriverError::BadCalibrationFile { path, reason } = &e else { panic!("{e:?}") };
        assert_eq!(path, &bad.display().to_string());
        assert!(reason.contains("strictly increase") && reason.contains("point 2"), "{e}");
        let missing = d.path().join("nope.csv");
        let e = ForceCalibration::load(&missing).unwrap_err();
        assert!(e.to_string().contains("nope.csv"), "{e}");

        let pad = PadCalibration::uniform(0.01, 20.0).unwrap();
        let p = d.path().join("pad.json");
        std::fs::write(&p, serde_json::to_string(&pad).unwrap()).unwrap();
        assert_eq!(PadCalibration::load(&p).unwrap(), pad);
        // Values are validated as by `new`, naming the cell.
        let mut v = serde_json::to_value(&pad).unwrap();
        v["offset"][3][7] = serde_json::json!(5000.0);
        std::fs::write(&p, v.to_string()).unwrap();
        let e = PadCalibration::load(&p).unwrap_err();
        assert!(e.to_string().contains("pad.json") && e.to_string().contains("[3][7]"), "{e}");
        // A 15-row table is not a pad calibration.
        v["offset"].as_array_mut().unwrap().pop();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = PadCalibration::load(&p).unwrap_err();
        assert!(e.to_string().contains("16x16"), "{e}");
    }

    #[test]
    fn pad_calibration_validation_names_the_cell() {
        let mut g = [[1.0; PAD_CELLS]; PAD_CELLS];
        g[2][3] = f64::NAN;
        let e = PadCalibration::new(g, [[0.0; PAD_CELLS]; PAD_CELLS]).unwrap_err();
        assert!(matches!(e, DriverError::BadPadCalibration { row: 2, col: 3, .. }));
    }
}
