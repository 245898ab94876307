//! The wetness-aware force estimate the loop tracks instead of the raw FSR reading: the embedded FSR for
//! bandwidth, the 16x16 pad's total force to learn the FSR's wetness-dependent gain and offset online.
//!
//! The FSR's calibration is its bench characterisation (paper, "Embedded FSR Sensor Behavior Evaluation":
//! the embedded sensor's ADC against the applied force, F = c(ADC), `[hardware] fsr_calibration`), made on
//! one sponge at one wetness. A wetter sponge is softer, so at the same contact force it is compressed
//! further and passes more of the load onto the sensor disc: c(ADC) then reads high and every law holds the
//! true force below its reference. The pad under the site measures the contact force itself, through the
//! sponge rather than inside it, so its total does not depend on the sponge's wetness; it is slow (100 Hz)
//! and noisy (the paper quotes ~20 % cell repeatability, "unsuitable for precise force control") but
//! unbiased. The estimate extends the paper's calibration with an affine correction learned from it:
//!
//!   F_hat = c(ADC) + w (F) ((a - 1) F + b),   F = c(ADC),   w(F) = min(F / F_min, 1),
//!
//! with (a, b) from recursive least squares on the pairs (F at the pad frame's stamp, pad total), in
//! information form with stabilised exponential forgetting (Kulhavy & Zarrop 1993): per accepted frame
//!
//!   Lambda <- l Lambda + (1 - l) Lambda_0 + phi phi',  eta <- l eta + (1 - l) Lambda_0 theta_0 + phi y,
//!   theta = Lambda^-1 eta,   phi = (F, 1),   y = pad total,   l = exp(-dt_frame / tau),
//!
//! so the estimate follows a splash within a few tau, and where the data do not excite a direction (a
//! constant hold determines a F + b only) it relaxes to the prior theta_0 = (1, 0) — the FSR as
//! calibrated — instead of winding up. The blend w keeps F_hat = 0 at no contact.
//!
//! What it never does: a pad frame is used only when it is fresh (the safety envelope refuses stale ones
//! before this sees them), every calibrated cell is finite and inside the pad curve's characterised range,
//! the contact lies wholly on the pad (no load on its border cells), its total exceeds F_min and an FSR
//! sample was taken within `max_skew_s` of the frame; (a, b) are clamped to their configured bounds, so
//! the estimate is never further from the FSR than `(a_max - 1) F + b_max`; and the state is reset at the
//! start of every swab. Without a pad force calibration the estimate is the FSR reading itself.

use serde::{Deserialize, Serialize};

use crate::drivers::calibration::PadCalibration;
use crate::hal::{nanos_to_secs, Nanos, PadFrame, PAD_CELLS};

/// Settings of the force estimate (`[force_estimate]`, docs/configuration.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[non_exhaustive]
pub struct ForceEstimateConfig {
    /// Learn the FSR's gain and offset from the pad (off: the loop tracks the FSR as calibrated).
    pub enabled: bool,
    /// Forgetting time constant tau, s: how fast the estimate follows a change of the sponge's wetness.
    pub forgetting_s: f64,
    /// Weight of the prior theta_0 = (1, 0), in pad frames at `prior_force_n` (its offset direction in
    /// frames of 1 N): where the data are silent, the estimate returns to the calibrated FSR.
    pub prior_frames: f64,
    /// The force that scales the prior's gain direction, N (a typical working force).
    pub prior_force_n: f64,
    /// Bounds of the learned gain a.
    pub gain_min: f64,
    pub gain_max: f64,
    /// Bound of the learned offset |b|, N.
    pub max_offset_n: f64,
    /// F_min, N: pad frames with a smaller total are not used, and below it the correction fades out.
    pub min_force_n: f64,
    /// Pad cells below this calibrated force count as unloaded, N (the pad's noise floor).
    pub cell_floor_n: f64,
    /// Largest time between a pad frame and the FSR sample paired with it, s.
    pub max_skew_s: f64,
}

impl Default for ForceEstimateConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            forgetting_s: 0.2,
            prior_frames: 1.0,
            prior_force_n: 5.0,
            gain_min: 0.7,
            gain_max: 1.4,
            max_offset_n: 1.0,
            min_force_n: 1.0,
            cell_floor_n: 0.005,
            max_skew_s: 0.003,
        }
    }
}

/// What is wrong with the estimate's settings or its pad calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    #[error("force_estimate.{field} = {value}: {reason}")]
    Setting { field: &'static str, value: f64, reason: &'static str },
    #[error("pad force curve point {index}: {reason} (a table of (calibrated cell value, newtons), both increasing)")]
    Curve { index: usize, reason: &'static str },
}

impl ForceEstimateConfig {
    /// Refuses non-finite, non-positive or inconsistent settings, naming the field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        let bad = |field, value, reason| Err(EstimateError::Setting { field, value, reason });
        for (field, v) in [
            ("forgetting_s", self.forgetting_s),
            ("prior_frames", self.prior_frames),
            ("prior_force_n", self.prior_force_n),
            ("gain_min", self.gain_min),
            ("max_offset_n", self.max_offset_n),
            ("min_force_n", self.min_force_n),
            ("max_skew_s", self.max_skew_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, v, "must be finite and > 0");
            }
        }
        if !(self.gain_max.is_finite() && self.gain_min <= 1.0 && self.gain_max >= 1.0) {
            return bad("gain_max", self.gain_max, "the gain bounds must hold 1 (gain_min <= 1 <= gain_max)");
        }
        if !(self.cell_floor_n.is_finite() && self.cell_floor_n >= 0.0) {
            return bad("cell_floor_n", self.cell_floor_n, "must be finite and >= 0");
        }
        Ok(())
    }
}

/// The pad as a force sensor: each cell's equilibration (`gain * max(raw - offset, 0)`, the commissioning
/// fit) followed by one curve from the equilibrated value to newtons on the cell, shared by every cell (an
/// FSR cell's divider is not linear in force; the equilibration at one load removes the cells' spread).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PadForceCalibration {
    pub cells: PadCalibration,
    /// (equilibrated value, newtons) points, both strictly increasing, from (0, 0).
    pub curve: Vec<(f64, f64)>,
}

impl PadForceCalibration {
    /// Refuses a curve of fewer than two finite points, not starting at (0, 0), or not increasing.
    pub fn new(cells: PadCalibration, curve: Vec<(f64, f64)>) -> Result<Self, EstimateError> {
        if curve.len() < 2 {
            return Err(EstimateError::Curve { index: curve.len(), reason: "needs at least two points" });
        }
        if curve[0] != (0.0, 0.0) {
            return Err(EstimateError::Curve { index: 0, reason: "must start at (0, 0)" });
        }
        for (i, w) in curve.windows(2).enumerate() {
            if !(w[1].0.is_finite() && w[1].1.is_finite()) {
                return Err(EstimateError::Curve { index: i + 1, reason: "non-finite value" });
            }
            if w[1].0 <= w[0].0 || w[1].1 <= w[0].1 {
                return Err(EstimateError::Curve { index: i + 1, reason: "not strictly increasing" });
            }
        }
        Ok(Self { cells, curve })
    }

    /// Newtons on a cell for an equilibrated value inside the curve (linear between its points); `None`
    /// above its last point (outside what was characterised).
    pub fn cell_newtons(&self, v: f64) -> Option<f64> {
        let c = &self.curve;
        if v.is_nan() || v > c[c.len() - 1].0 {
            return None;
        }
        let i = c.partition_point(|(x, _)| *x < v).clamp(1, c.len() - 1);
        let ((x0, y0), (x1, y1)) = (c[i - 1], c[i]);
        Some(y0 + (y1 - y0) * (v - x0) / (x1 - x0))
    }

    /// The frame's total force, N, when the contact lies wholly on the pad and every cell is inside the
    /// curve: `None` when a border cell carries load (the contact may reach past the pad), a cell is
    /// outside the characterised range (saturated) or not finite. Cells under `floor_n` count as zero.
    pub fn total(&self, frame: &PadFrame, floor_n: f64) -> Option<f64> {
        let mut sum = 0.0;
        for (r, row) in frame.cells.iter().enumerate() {
            for (c, &raw) in row.iter().enumerate() {
                let v = self.cells.gain[r][c] * (f64::from(raw) - self.cells.offset[r][c]).max(0.0);
                let f = self.cell_newtons(v)?;
                if !f.is_finite() {
                    return None;
                }
                if f < floor_n {
                    continue;
                }
                if r == 0 || c == 0 || r == PAD_CELLS - 1 || c == PAD_CELLS - 1 {
                    return None;
                }
                sum += f;
            }
        }
        Some(sum)
    }
}

/// FSR samples remembered to pair with a pad frame (500 Hz loop: 32 ms).
const FSR_HISTORY: usize = 16;

/// The online estimate (module doc). Allocation-free after construction.
#[derive(Debug, Clone)]
pub struct ForceEstimator {
    cfg: ForceEstimateConfig,
    pad: Option<PadForceCalibration>,
    /// Information matrix Lambda and vector eta of (a, b); the prior information Lambda_0.
    info: [[f64; 2]; 2],
    eta: [f64; 2],
    prior: [[f64; 2]; 2],
    theta: [f64; 2],
    /// Recent (stamp, calibrated FSR force), a ring.
    fsr: [(Nanos, f64); FSR_HISTORY],
    fsr_len: usize,
    fsr_head: usize,
    last_frame: Option<Nanos>,
    /// Pad frames used since the reset.
    pub frames_used: u64,
}

impl ForceEstimator {
    /// An estimator from validated settings; without `pad` (or when disabled) it passes the FSR through.
    pub fn new(cfg: ForceEstimateConfig, pad: Option<PadForceCalibration>) -> Result<Self, EstimateError> {
        cfg.validate()?;
        let s = cfg.prior_force_n;
        let prior = [[cfg.prior_frames * s * s, 0.0], [0.0, cfg.prior_frames]];
        let pad = pad.filter(|_| cfg.enabled);
        let mut e = Self {
            cfg,
            pad,
            info: prior,
            eta: [0.0; 2],
            prior,
            theta: [1.0, 0.0],
            fsr: [(0, 0.0); FSR_HISTORY],
            fsr_len: 0,
            fsr_head: 0,
            last_frame: None,
            frames_used: 0,
        };
        e.reset();
        Ok(e)
    }

    /// True when the estimate learns from the pad.
    pub fn active(&self) -> bool {
        self.pad.is_some()
    }

    /// Back to the calibrated FSR: theta = theta_0, the prior's information only, no history.
    pub fn reset(&mut self) {
        self.info = self.prior;
        // eta = Lambda_0 theta_0 with theta_0 = (1, 0).
        self.eta = [self.prior[0][0], self.prior[1][0]];
        self.theta = [1.0, 0.0];
        self.fsr_len = 0;
        self.fsr_head = 0;
        self.last_frame = None;
        self.frames_used = 0;
    }

    /// The learned (gain, offset), clamped to their bounds.
    pub fn parameters(&self) -> (f64, f64) {
        (self.theta[0], self.theta[1])
    }

    /// Remembers a checked FSR sample (finite, fresh) to pair with the next pad frame.
    pub fn fsr(&mut self, stamp: Nanos, f: f64) {
        if !f.is_finite() {
            return;
        }
        self.fsr[self.fsr_head] = (stamp, f);
        self.fsr_head = (self.fsr_head + 1) % FSR_HISTORY;
        self.fsr_len = (self.fsr_len + 1).min(FSR_HISTORY);
    }

    /// The FSR sample nearest `t`, within `max_skew_s`.
    fn fsr_at(&self, t: Nanos) -> Option<f64> {
        let skew = |s: Nanos| nanos_to_secs(s.abs_diff(t));
        let best = self.fsr[..self.fsr_len].iter().min_by(|a, b| skew(a.0).total_cmp(&skew(b.0)))?;
        (skew(best.0) <= self.cfg.max_skew_s).then_some(best.1)
    }

    /// A new (checked, fresh) pad frame: one least-squares update when it is usable (module doc).
    /// Returns whether it was used.
    pub fn pad_frame(&mut self, frame: &PadFrame) -> bool {
        let Some(pad) = &self.pad else { return false };
        let dt = self.last_frame.map(|t| nanos_to_secs(frame.stamp.saturating_sub(t)));
        if self.last_frame.is_some_and(|t| frame.stamp <= t) {
            return false;
        }
        self.last_frame = Some(frame.stamp);
        let Some(y) = pad.total(frame, self.cfg.cell_floor_n) else { return false };
        let Some(f) = self.fsr_at(frame.stamp) else { return false };
        if y < self.cfg.min_force_n || f < self.cfg.min_force_n {
            return false;
        }
        // The first frame after a reset has no interval: it is weighed as one at the pad's nominal 100 Hz.
        let l = (-dt.unwrap_or(0.01) / self.cfg.forgetting_s).exp();
        let phi = [f, 1.0];
        let (p, t0) = (&self.prior, [1.0, 0.0]);
        for i in 0..2 {
            for j in 0..2 {
                self.info[i][j] = l * self.info[i][j] + (1.0 - l) * p[i][j] + phi[i] * phi[j];
            }
            let prior_eta = p[i][0] * t0[0] + p[i][1] * t0[1];
            self.eta[i] = l * self.eta[i] + (1.0 - l) * prior_eta + phi[i] * y;
        }
        let [[a11, a12], [a21, a22]] = self.info;
        let det = a11 * a22 - a12 * a21;
        if !(det.is_finite() && det > 0.0) {
            return false;
        }
        let a = (a22 * self.eta[0] - a12 * self.eta[1]) / det;
        let b = (a11 * self.eta[1] - a21 * self.eta[0]) / det;
        if !(a.is_finite() && b.is_finite()) {
            return false;
        }
        let c = &self.cfg;
        self.theta = [a.clamp(c.gain_min, c.gain_max), b.clamp(-c.max_offset_n, c.max_offset_n)];
        self.frames_used += 1;
        true
    }

    /// The estimate for a calibrated FSR force `f` (module doc); `f` itself when inactive or not finite.
    pub fn estimate(&self, f: f64) -> f64 {
        if self.pad.is_none() || !f.is_finite() {
            return f;
        }
        let w = (f / self.cfg.min_force_n).clamp(0.0, 1.0);
        f + w * ((self.theta[0] - 1.0) * f + self.theta[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pad whose cells read 100 counts per newton, linearly, up to 40 N per cell.
    fn linear_pad() -> PadForceCalibration {
        PadForceCalibration::new(PadCalibration::uniform(1.0, 0.0).unwrap(), vec![(0.0, 0.0), (4000.0, 40.0)])
            .unwrap()
    }

    /// A frame with `total` N spread evenly over a 4 x 4 block in the middle of the pad.
    fn frame(stamp: Nanos, total: f64) -> PadFrame {
        let mut cells = [[0u16; PAD_CELLS]; PAD_CELLS];
        for row in cells.iter_mut().skip(6).take(4) {
            for c in row.iter_mut().skip(6).take(4) {
                *c = (total / 16.0 * 100.0).round() as u16;
            }
        }
        PadFrame { stamp, cells, seq: 0 }
    }

    const MS: Nanos = 1_000_000;

    // A sponge whose FSR reads 10 % high plus 0.2 N: over a swept force the estimate learns both, and then
    // reads the true force; reset returns to the calibrated FSR.
    #[test]
    fn learns_the_fsr_gain_and_offset_from_the_pad_and_resets() {
        let mut e = ForceEstimator::new(ForceEstimateConfig::default(), Some(linear_pad())).unwrap();
        for k in 0..300u64 {
            let t = k * 10 * MS;
            let truth = 7.0 + 5.0 * (k as f64 * 0.05).sin();
            e.fsr(t, 1.1 * truth + 0.2);
            assert!(e.pad_frame(&frame(t, truth)));
        }
        let (a, b) = e.parameters();
        // Exact data: the prior's pull against ~20 frames of memory leaves ~0.01 N at 9 N (0.9099, -0.183 and
        // 9.0075 N computed off-line from the same recursion).
        assert!((a - 1.0 / 1.1).abs() < 0.01 && (b + 0.2 / 1.1).abs() < 0.05, "a {a} b {b}");
        let f = 1.1 * 9.0 + 0.2;
        assert!((e.estimate(f) - 9.0).abs() < 0.03, "{}", e.estimate(f));
        assert_eq!(e.estimate(0.0), 0.0, "no contact reads zero");
        e.reset();
        assert_eq!(e.estimate(f), f);
    }

    // At a constant force only a F + b is seen: the estimate is right there, and the split stays bounded.
    #[test]
    fn a_constant_hold_is_corrected_without_winding_up() {
        let mut e = ForceEstimator::new(ForceEstimateConfig::default(), Some(linear_pad())).unwrap();
        for k in 0..2000u64 {
            let t = k * 10 * MS;
            e.fsr(t, 8.45);
            e.pad_frame(&frame(t, 8.0));
        }
        let (a, b) = e.parameters();
        // The prior's share along a F + b = 8 leaves 0.006 N (a 0.961, b -0.115 off-line).
        assert!((e.estimate(8.45) - 8.0).abs() < 0.02, "{}", e.estimate(8.45));
        assert!(a > 0.9 && a < 1.0 && b.abs() < 0.3, "a {a} b {b}");
    }

    // What it refuses: a frame with load on the border, a saturated cell, a stale pairing, a light contact,
    // a frame not newer than the last; the bounds hold against a pad that reads double.
    #[test]
    fn refuses_unusable_frames_and_stays_bounded() {
        let mut e = ForceEstimator::new(ForceEstimateConfig::default(), Some(linear_pad())).unwrap();
        e.fsr(0, 8.0);
        let mut edge = frame(0, 8.0);
        edge.cells[0][7] = 50;
        assert!(!e.pad_frame(&edge), "load on the border");
        let mut sat = frame(MS, 8.0);
        sat.cells[7][7] = 4095;
        assert!(!e.pad_frame(&sat), "outside the curve");
        assert!(!e.pad_frame(&frame(20 * MS, 8.0)), "no FSR sample within 3 ms");
        e.fsr(30 * MS, 0.5);
        assert!(!e.pad_frame(&frame(30 * MS, 0.5)), "light contact");
        e.fsr(40 * MS, 8.0);
        assert!(e.pad_frame(&frame(40 * MS, 8.0)));
        assert!(!e.pad_frame(&frame(40 * MS, 8.0)), "not newer");
        for k in 5..500u64 {
            e.fsr(k * 10 * MS, 8.0);
            e.pad_frame(&frame(k * 10 * MS, 24.0));
        }
        let c = ForceEstimateConfig::default();
        assert!(e.estimate(8.0) <= c.gain_max * 8.0 + c.max_offset_n + 1e-12);
        let off =
            ForceEstimator::new(ForceEstimateConfig { enabled: false, ..c.clone() }, Some(linear_pad()));
        assert_eq!(off.unwrap().estimate(8.0), 8.0);
        assert!(ForceEstimator::new(ForceEstimateConfig { forgetting_s: 0.0, ..c }, None).is_err());
        assert!(
            PadForceCalibration::new(PadCalibration::uniform(1.0, 0.0).unwrap(), vec![(0.0, 0.0)]).is_err()
        );
    }
}
