//! The centroid loop (Algorithm 2) of a swab: the pressure centre measured on each new pad frame, its
//! error D against the desired centroid C*, the Fuzzy Entropy of the D series, and the regulator's three
//! actions — a roll correction accumulated into the face tilt, a force factor, path smoothing — plus the
//! set-point lead along the motion ([`PathLead`]).
//!
//! C* is calibrated during alignment: where the pressure centre sits when the tool is aligned and at rest.
//! The pad is averaged over the alignment dwell and its offset from the sponge's nominal centre is kept for
//! the swab. (The paper leaves C* as "the ideal centroid"; a fixed geometric centre would count the tool's
//! static rake and rim as error.)

use super::{SwabConfig, SwabError};
use crate::cell::safety::{Fault, Source};
use crate::hal::PAD_CELLS;
use swab_common::contact::fuzzy::{FuzzyEnParams, SlidingFuzzyEn, Tolerance};
use swab_common::contact::regulation::{PathLead, RegulationInput, Regulator};
use swab_common::contact::{centroid_error, centroid_pad, Contact};

/// Calibrated pad forces, `[row][col]`.
pub(super) type PadForces = [[f64; PAD_CELLS]; PAD_CELLS];

/// What the centroid regulation made of one pad frame.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct RegulationStep {
    pub centroid: Option<[f64; 2]>,
    pub d: Option<f64>,
    pub roll_correction: f64,
    pub force_factor: f64,
    pub smoothing: f64,
    pub misaligned: bool,
    pub unstable: bool,
}

/// The centroid loop's state over one swab.
pub(super) struct CentroidLoop {
    enabled: bool,
    cell_floor: f64,
    contact_threshold: f64,
    max_tilt_rad: f64,
    regulator: Regulator,
    lead: PathLead,
    fuzzy: SlidingFuzzyEn,
    /// Set-point offset along the motion from the lead, m (zero without regulation).
    pub lead_offset: [f64; 2],
    /// Face tilt accumulated from roll corrections, rad.
    pub tilt: f64,
    /// The latest FuzzyEn of the D series (None until the window is full).
    pub last_fuzzy: Option<f64>,
    /// Force factor of the latest regulation decision (1 without regulation).
    pub force_scale: f64,
    /// C* - nominal centre, m, fixed at the end of alignment.
    centre_offset: [f64; 2],
    offset_sum: [f64; 2],
    offset_n: u32,
}

impl CentroidLoop {
    /// A fresh loop from a swab's configuration (every part validated here).
    pub fn new(cfg: &SwabConfig) -> Result<Self, SwabError> {
        let params = FuzzyEnParams { r: Tolerance::Absolute(cfg.fuzzy_r), ..FuzzyEnParams::default() };
        Ok(Self {
            enabled: cfg.centroid_regulation,
            cell_floor: cfg.pad_cell_floor,
            contact_threshold: cfg.pad_contact_threshold,
            max_tilt_rad: cfg.max_tilt_rad,
            regulator: Regulator::new(cfg.regulator).map_err(SwabError::Regulator)?,
            lead: PathLead::new(cfg.path_lead).map_err(SwabError::PathLead)?,
            fuzzy: SlidingFuzzyEn::new(cfg.fuzzy_window, &params).map_err(SwabError::FuzzyEn)?,
            lead_offset: [0.0; 2],
            tilt: 0.0,
            last_fuzzy: None,
            force_scale: 1.0,
            centre_offset: [0.0; 2],
            offset_sum: [0.0; 2],
            offset_n: 0,
        })
    }

    /// The lead's current length along the motion, m.
    pub fn lead_m(&self) -> f64 {
        self.lead.lead_m()
    }

    /// One alignment-dwell pad frame into the C* calibration.
    pub fn accumulate_centre(&mut self, pad: &PadForces, nominal: [f64; 2]) {
        if let Ok(Contact::Touching(c)) = centroid_pad(pad, self.cell_floor, self.contact_threshold) {
            self.offset_sum[0] += c.x - nominal[0];
            self.offset_sum[1] += c.y - nominal[1];
            self.offset_n += 1;
        }
    }

    /// Fixes C* from the dwell's frames (kept at the nominal centre when none touched).
    pub fn fix_centre(&mut self) {
        if self.offset_n > 0 {
            let n = self.offset_n as f64;
            self.centre_offset = [self.offset_sum[0] / n, self.offset_sum[1] / n];
        }
    }

    /// Centroid regulation on a new pad frame at plan position `plan_xy` moving at `plan_v`.
    pub fn regulate(
        &mut self,
        pad: &PadForces,
        plan_xy: [f64; 2],
        plan_v: [f64; 2],
    ) -> Result<RegulationStep, Fault> {
        let contact = centroid_pad(pad, self.cell_floor, self.contact_threshold)
            .map_err(|_| Fault::NonFinite { sensor: Source::Pad })?;
        let (centroid, d, error) = match contact {
            Contact::Touching(c) => {
                let target = [plan_xy[0] + self.centre_offset[0], plan_xy[1] + self.centre_offset[1]];
                let (d, e) = centroid_error(&c, target[0], target[1]);
                (Some([c.x, c.y]), Some(d), Some(e))
            }
            Contact::None { .. } => (None, None, None),
        };
        if let Some(d) = d {
            if let Ok(Some(v)) = self.fuzzy.push(d * 1e3) {
                self.last_fuzzy = Some(v);
            }
        }
        if !self.enabled {
            return Ok(RegulationStep {
                centroid,
                d,
                roll_correction: 0.0,
                force_factor: 1.0,
                smoothing: 0.0,
                misaligned: false,
                unstable: false,
            });
        }
        self.lead_offset = self.lead.step(error, plan_v).map_err(|_| Fault::Controller)?;
        // The roll axis (tool +y) lies along base -Y at nominal: psi = pi/2 from site +x.
        let target = [plan_xy[0] + self.centre_offset[0], plan_xy[1] + self.centre_offset[1]];
        let input = RegulationInput {
            contact,
            target,
            roll_axis_angle: std::f64::consts::FRAC_PI_2,
            fuzzy_en: self.last_fuzzy,
        };
        let dec = self.regulator.step(&input).map_err(|_| Fault::Controller)?;
        Ok(RegulationStep {
            centroid,
            d,
            roll_correction: dec.roll_correction,
            force_factor: dec.force_factor,
            smoothing: dec.path_smoothing,
            misaligned: dec.misaligned,
            unstable: dec.unstable,
        })
    }

    /// Accumulates a roll correction into the face tilt, bounded by `max_tilt_rad`.
    pub fn tilt_by(&mut self, roll_correction: f64) {
        self.tilt = (self.tilt + roll_correction).clamp(-self.max_tilt_rad, self.max_tilt_rad);
    }
}
