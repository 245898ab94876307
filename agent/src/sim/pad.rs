//! The 16x16 FSR matrix pad: the sponge's pressure field integrated over each 6.25 mm cell, then a
//! per-cell FSR divider with fixed gain spread, ~20% repeatability noise, a noise floor, saturation and
//! dead cells.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::config::PadConfig;
use super::fsr::{round_counts, FsrElectrical, ADC_MAX};
use super::tool::Swab;
use crate::cell::estimate::PadForceCalibration;
use crate::drivers::calibration::PadCalibration;
pub use crate::hal::PAD_PITCH_M;
use crate::hal::{PadFrame, PAD_CELLS};

/// Base-frame (x, y) of the centre of cell (row, col) for a pad whose outer corner is at `origin`.
pub fn cell_centre(origin: [f64; 2], row: usize, col: usize) -> [f64; 2] {
    [origin[0] + (col as f64 + 0.5) * PAD_PITCH_M, origin[1] + (row as f64 + 0.5) * PAD_PITCH_M]
}

#[derive(Debug, Clone)]
pub struct PadModel {
    cell: FsrElectrical,
    gain: [[f64; PAD_CELLS]; PAD_CELLS],
    dead: [[bool; PAD_CELLS]; PAD_CELLS],
    repeatability: f64,
    noise_floor: f64,
    saturation: f64,
    ix: [f64; PAD_CELLS],
    iy: [f64; PAD_CELLS],
}

impl PadModel {
    /// Draws the fixed per-cell gains from `rng` (seeded: the same pad every run with the same seed).
    pub fn new(c: &PadConfig, rng: &mut ChaCha8Rng) -> Self {
        let mut gain = [[1.0; PAD_CELLS]; PAD_CELLS];
        for row in gain.iter_mut() {
            for g in row.iter_mut() {
                let z: f64 = rng.sample(StandardNormal);
                *g = (1.0 + c.gain_spread * z).max(0.05);
            }
        }
        let mut dead = [[false; PAD_CELLS]; PAD_CELLS];
        for &(r, col) in &c.dead_cells {
            dead[r][col] = true;
        }
        Self {
            cell: FsrElectrical::new(
                1.0,
                1.0,
                c.cell_divider_ohm,
                c.cell_conductance_at_1n_s,
                c.cell_conductance_exponent,
            ),
            gain,
            dead,
            repeatability: c.repeatability,
            noise_floor: c.noise_floor_counts,
            saturation: c.saturation_counts as f64,
            ix: [0.0; PAD_CELLS],
            iy: [0.0; PAD_CELLS],
        }
    }

    /// True force on each cell, newtons (the separable footprint field integrated over the cell).
    /// The footprint is taken axis-aligned with the pad (tool yaw is not rasterised; the scripted and
    /// planned strokes keep the handle along base x).
    pub fn cell_forces(&mut self, swab: &Swab, origin: [f64; 2], out: &mut [[f64; PAD_CELLS]; PAD_CELLS]) {
        let fx = swab.footprint.x;
        let fy = swab.footprint.y;
        for i in 0..PAD_CELLS {
            let x0 = origin[0] + i as f64 * PAD_PITCH_M - fx;
            self.ix[i] = swab.profile_x.integral(x0, x0 + PAD_PITCH_M);
            let y0 = origin[1] + i as f64 * PAD_PITCH_M - fy;
            self.iy[i] = swab.profile_y.integral(y0, y0 + PAD_PITCH_M);
        }
        for (r, row) in out.iter_mut().enumerate() {
            for (col, f) in row.iter_mut().enumerate() {
                *f = swab.force * self.ix[col] * self.iy[r];
            }
        }
    }

    /// One noisy 12-bit frame from the true cell forces.
    pub fn raw_frame(
        &self,
        forces: &[[f64; PAD_CELLS]; PAD_CELLS],
        rng: &mut ChaCha8Rng,
        out: &mut [[u16; PAD_CELLS]; PAD_CELLS],
    ) {
        for r in 0..PAD_CELLS {
            for c in 0..PAD_CELLS {
                if self.dead[r][c] {
                    out[r][c] = 0;
                    continue;
                }
                let f = forces[r][c];
                let mut g = 0.0;
                if f > 0.0 {
                    let z: f64 = rng.sample(StandardNormal);
                    // Repeatability: the same load reads +-20% (1 sigma) frame to frame (paper, Tactile Sensors).
                    g = self.cell.conductance(f) * self.gain[r][c] * (1.0 + self.repeatability * z).max(0.0);
                }
                let z: f64 = rng.sample(StandardNormal);
                // An unloaded cell's divider reads exactly 0 V: only its noise floor is left.
                let noise = self.noise_floor * z;
                let counts = if g > 0.0 { self.cell.counts(self.cell.voltage(g)) + noise } else { noise };
                out[r][c] = round_counts(counts, self.saturation.min(ADC_MAX as f64));
            }
        }
    }
}

/// Loads per cell of the commissioning presses, N: from the pad's noise floor to past the most a cell
/// carries under a 25 N tilted contact.
const COMMISSION_LOADS_N: [f64; 16] =
    [0.005, 0.01, 0.02, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3, 0.4, 0.55, 0.75, 1.0, 1.5, 2.2, 3.2];
/// The load the cells are equilibrated at, N per cell (a 10 N contact spreads ~0.3-0.4 N per cell).
const EQUILIBRATION_LOAD_N: f64 = 0.3;
/// Frames averaged per press.
const COMMISSION_FRAMES: usize = 64;
/// The commissioning presses' own noise stream (never a swab's).
const STREAM_COMMISSION: u64 = 7;

/// The pad's commissioning as a force sensor, as a bench does it: a flat plate loads every cell alike at
/// known loads; the unloaded frames and those at 0.3 N per cell fit each cell's offset and gain
/// ([`PadCalibration::fit`], so the cells' fixed spread is removed), and the mean equilibrated value at
/// each load gives the curve to newtons shared by every cell (a cell's divider is not linear in force).
/// The pad is the one `cfg.seed` draws for the cell ([`super::SimCell`]): the same cell gains.
pub fn pad_force_calibration(cfg: &super::SimConfig) -> Result<PadForceCalibration, super::SimError> {
    let err = |reason: String| super::SimError::PadCommissioning { reason };
    let pad = PadModel::new(&cfg.pad, &mut super::cell::stream(cfg.seed, super::cell::STREAM_PAD_GAINS));
    let mut rng = super::cell::stream(cfg.seed, STREAM_COMMISSION);
    let mut press = |load: f64| -> Vec<PadFrame> {
        let forces = [[load; PAD_CELLS]; PAD_CELLS];
        let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
        (0..COMMISSION_FRAMES)
            .map(|i| {
                pad.raw_frame(&forces, &mut rng, &mut cells);
                PadFrame { stamp: i as u64, cells, seq: i as u32 }
            })
            .collect()
    };
    let unloaded = press(0.0);
    let reference = press(EQUILIBRATION_LOAD_N);
    let cells =
        PadCalibration::fit(&unloaded, &reference, EQUILIBRATION_LOAD_N).map_err(|e| err(e.to_string()))?;
    let mut curve = vec![(0.0, 0.0)];
    let mut pressed = Vec::with_capacity(COMMISSION_LOADS_N.len());
    let mut out = [[0.0; PAD_CELLS]; PAD_CELLS];
    for load in COMMISSION_LOADS_N {
        let frames = press(load);
        let mut sum = 0.0;
        for f in &frames {
            cells.apply(f, &mut out);
            sum += out.iter().flatten().sum::<f64>();
        }
        let v = sum / (frames.len() * PAD_CELLS * PAD_CELLS) as f64;
        // A load the noise floor hides, or one past saturation, adds no usable point.
        if curve.last().is_some_and(|&(x, _)| v > x) {
            curve.push((v, load));
            pressed.push(frames);
        }
    }
    // The curve through the mean values reads high frame by frame: a cell's divider is concave, so the
    // repeatability noise lowers the mean value below the noiseless one (Jensen), ~1 % at 0.35 N. One
    // correction makes the mean of the per-frame readings the load: each point's force scaled by the load
    // over the mean reading the first curve gives at it.
    let first = PadForceCalibration::new(cells.clone(), curve.clone()).map_err(|e| err(e.to_string()))?;
    for (point, frames) in curve.iter_mut().skip(1).zip(&pressed) {
        let (mut sum, mut n) = (0.0, 0usize);
        for f in frames {
            first.cells.apply(f, &mut out);
            for v in out.iter().flatten() {
                if let Some(newtons) = first.cell_newtons(*v) {
                    sum += newtons;
                    n += 1;
                }
            }
        }
        if n > 0 && sum > 0.0 {
            point.1 *= point.1 / (sum / n as f64);
        }
    }
    // The correction keeps the loads increasing unless the noise swamped two neighbouring points: refused then.
    PadForceCalibration::new(cells, curve).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::SimConfig;

    // A contact like a swab's (0.35 N on each of 24 cells, ~8.4 N) reads within 1 % on the commissioned pad,
    // averaged over frames (each frame carries the cells' ~20 % repeatability), whatever the cells' spread.
    #[test]
    fn the_commissioned_pad_reads_a_contact_force() {
        for seed in [1, 2, 3] {
            let cfg = SimConfig { seed, ..SimConfig::default() };
            let cal = pad_force_calibration(&cfg).unwrap();
            let pad = PadModel::new(
                &cfg.pad,
                &mut crate::sim::cell::stream(seed, crate::sim::cell::STREAM_PAD_GAINS),
            );
            let mut rng = crate::sim::cell::stream(seed, 99);
            let mut forces = [[0.0; PAD_CELLS]; PAD_CELLS];
            for row in forces.iter_mut().skip(5).take(4) {
                for f in row.iter_mut().skip(4).take(6) {
                    *f = 0.35;
                }
            }
            let truth = 0.35 * 24.0;
            let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
            let (mut sum, n) = (0.0, 400);
            for i in 0..n {
                pad.raw_frame(&forces, &mut rng, &mut cells);
                sum += cal.total(&PadFrame { stamp: i, cells, seq: 0 }, 0.005).unwrap();
            }
            let mean = sum / n as f64;
            assert!((mean - truth).abs() / truth < 0.01, "seed {seed}: {mean} N for {truth} N");
        }
    }
}
