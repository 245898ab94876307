//! The 16x16 FSR matrix pad: the sponge's pressure field integrated over each 6.25 mm cell, then a
//! per-cell FSR divider with fixed gain spread, ~20% repeatability noise, a noise floor, saturation and
//! dead cells.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::config::PadConfig;
use super::fsr::{round_counts, FsrElectrical, ADC_MAX};
use super::tool::Swab;
use crate::hal::PAD_CELLS;
pub use crate::hal::PAD_PITCH_M;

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
