//! The paper's Algorithm 2 (centroid-based fuzzy force regulation) as a pure state machine.
//!
//! Each tick the caller passes the pad's [`Contact`], the desired centroid (the sponge centre on the
//! site at this set-point), the tool's roll axis and the latest FuzzyEn of the D series; the
//! [`Regulator`] returns a [`Decision`] and applies nothing itself.
//!
//! - D > `d_on` enters *misaligned*, D < `d_off` leaves it (hysteresis, `d_off < d_on`). While
//!   misaligned, every `correction_interval` ticks a roll correction is issued, and the force
//!   reference is scaled down (Algorithm 2, "modulate force application") in proportion to D - d_off,
//!   rate-limited so the force loop sees no step.
//! - FuzzyEn > `fuzzy_on` enters *unstable*, < `fuzzy_off` leaves it: the correction interval drops
//!   from `interval_nominal` to `interval_unstable` ticks and the path smoothing factor rises from 0 to
//!   `smoothing_unstable` (Algorithm 2, "increase correction frequency", "modify trajectory").
//!
//! Sign convention of the roll correction. The tool points down (-z of the site frame) with the sponge
//! face on the site; its roll axis is the unit vector a = (cos psi, sin psi) in the site plane. A
//! positive roll (right-hand rule about a) lowers the sponge edge on the side w = (a_y, -a_x)
//! (a turned by -90 deg), so the pressure, and the centroid, move towards +w. The correction therefore
//! is `delta_roll = -roll_gain * (e . w)` with e = C - C*: for a roll axis along site +y (psi = 90 deg),
//! w = +x and a centroid too far towards +x gives a negative roll. The paper feeds this correction
//! through Algorithm 1. The agent accumulates the corrections into a *tilt* of the face about its own
//! centre (the pressing depth, which the force loop sets through the same roll, is held by the TCP height),
//! so the force loop does not undo them: roll then has two jobs, depth for the force and contact angle for
//! the centroid, on two independent motions.
//!
//! A roll moves the pressure centre only across its axis. The component of the centroid error along the roll
//! axis — on the simulated and the real tool, the sponge trailing the stroke by its friction-loaded lateral
//! compliance and its pivot — is Algorithm 2's other lever, "modify trajectory": [`PathLead`] leads the
//! sponge's set-point along the planned motion by an adaptively estimated lag, so the pressure centre,
//! not the rigid tool, follows the plan (our reading of the paper's outer position loop, which it leaves
//! unspecified).

use super::{centroid_error, Contact, ContactError};

/// Which way the roll axis lies, for callers that only use the two site axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum RollAxis {
    SiteX,
    SiteY,
}

impl RollAxis {
    /// The axis angle psi from site +x (rad).
    pub fn angle(self) -> f64 {
        match self {
            RollAxis::SiteX => 0.0,
            RollAxis::SiteY => std::f64::consts::FRAC_PI_2,
        }
    }
}

/// Thresholds and gains of the regulation. Defaults suit the 6.25 mm pad at 500 Hz.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[non_exhaustive]
pub struct RegulatorConfig {
    /// D above which the contact is misaligned (m). Default one pad cell, 6.25 mm.
    pub d_on: f64,
    /// D below which it is aligned again (m), < d_on. Default 3 mm.
    pub d_off: f64,
    /// FuzzyEn above which the contact is unstable. Default 1.0 (for D in mm, r = 0.2 SD of a calm
    /// alignment phase; tune on recorded swabs).
    pub fuzzy_on: f64,
    /// FuzzyEn below which it is stable again, < fuzzy_on. Default 0.7.
    pub fuzzy_off: f64,
    /// Roll correction per metre of centroid offset across the roll axis (rad/m). Default 2.
    pub roll_gain: f64,
    /// Largest single roll correction (rad). Default 0.01 rad.
    pub max_roll_step: f64,
    /// Force-factor reduction per metre of D beyond d_off (1/m). Default 20.
    pub force_gain: f64,
    /// Lowest force factor, in (0, 1]. Default 0.7.
    pub min_force_factor: f64,
    /// Largest change of the force factor per tick. Default 0.002 (0.15 s from 1 to 0.7 at 500 Hz).
    pub force_factor_rate: f64,
    /// Ticks between roll corrections when stable. Default 25 (20 Hz at 500 Hz).
    pub interval_nominal: u32,
    /// Ticks between roll corrections when unstable, <= interval_nominal. Default 5 (100 Hz).
    pub interval_unstable: u32,
    /// Path smoothing factor when unstable, in [0, 1). Default 0.8.
    pub smoothing_unstable: f64,
}

impl Default for RegulatorConfig {
    fn default() -> Self {
        Self {
            d_on: 0.00625,
            d_off: 0.003,
            fuzzy_on: 1.0,
            fuzzy_off: 0.7,
            roll_gain: 2.0,
            max_roll_step: 0.01,
            force_gain: 20.0,
            min_force_factor: 0.7,
            force_factor_rate: 0.002,
            interval_nominal: 25,
            interval_unstable: 5,
            smoothing_unstable: 0.8,
        }
    }
}

impl RegulatorConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ContactError> {
        let bad = |name, value, reason| Err(ContactError::InvalidParameter { name, value, reason });
        let fields = [
            ("d_on", self.d_on),
            ("d_off", self.d_off),
            ("fuzzy_on", self.fuzzy_on),
            ("fuzzy_off", self.fuzzy_off),
            ("roll_gain", self.roll_gain),
            ("max_roll_step", self.max_roll_step),
            ("force_gain", self.force_gain),
            ("min_force_factor", self.min_force_factor),
            ("force_factor_rate", self.force_factor_rate),
            ("smoothing_unstable", self.smoothing_unstable),
        ];
        for (name, v) in fields {
            if !v.is_finite() || v < 0.0 {
                return bad(name, v, "must be finite and >= 0");
            }
        }
        if self.d_off >= self.d_on {
            return bad("d_off", self.d_off, "must be < d_on (hysteresis)");
        }
        if self.fuzzy_off >= self.fuzzy_on {
            return bad("fuzzy_off", self.fuzzy_off, "must be < fuzzy_on (hysteresis)");
        }
        if self.min_force_factor <= 0.0 || self.min_force_factor > 1.0 {
            return bad("min_force_factor", self.min_force_factor, "must be in (0, 1]");
        }
        if self.force_factor_rate == 0.0 {
            return bad("force_factor_rate", 0.0, "must be > 0");
        }
        if self.smoothing_unstable >= 1.0 {
            return bad("smoothing_unstable", self.smoothing_unstable, "must be in [0, 1)");
        }
        if self.interval_unstable == 0 {
            return bad("interval_unstable", 0.0, "must be >= 1 tick");
        }
        if self.interval_nominal < self.interval_unstable {
            return bad("interval_nominal", self.interval_nominal as f64, "must be >= interval_unstable");
        }
        Ok(())
    }
}

/// One tick's input to the regulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegulationInput {
    /// The pad's centroid (eq. C), or no contact.
    pub contact: Contact,
    /// The desired centroid C* in the site frame (m).
    pub target: [f64; 2],
    /// The roll axis angle psi from site +x (rad); see the module doc.
    pub roll_axis_angle: f64,
    /// The latest FuzzyEn of the D series (D in mm, see [`super::fuzzy`]), if the window is full.
    pub fuzzy_en: Option<f64>,
}

/// What the agent's loop should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// Whether the pad sees contact.
    pub in_contact: bool,
    /// Eq. D, when in contact (m).
    pub d: Option<f64>,
    /// The misaligned state (D hysteresis).
    pub misaligned: bool,
    /// The unstable state (FuzzyEn hysteresis).
    pub unstable: bool,
    /// Roll increment to add to the roll reference this tick (rad); 0 except on correction ticks.
    pub roll_correction: f64,
    /// Factor on the force reference, in [min_force_factor, 1].
    pub force_factor: f64,
    /// Ticks between roll corrections in the current state.
    pub correction_interval: u32,
    /// Set-point smoothing factor alpha in [0, 1): p_cmd <- alpha p_cmd + (1 - alpha) p_plan.
    pub path_smoothing: f64,
}

/// The regulation state machine (Algorithm 2).
#[derive(Debug, Clone)]
pub struct Regulator {
    cfg: RegulatorConfig,
    misaligned: bool,
    unstable: bool,
    ticks_since_correction: u32,
    force_factor: f64,
}

impl Regulator {
    pub fn new(cfg: RegulatorConfig) -> Result<Self, ContactError> {
        cfg.validate()?;
        Ok(Self { cfg, misaligned: false, unstable: false, ticks_since_correction: 0, force_factor: 1.0 })
    }

    pub fn config(&self) -> &RegulatorConfig {
        &self.cfg
    }

    /// Back to aligned, stable, factor 1 (between swabs).
    pub fn reset(&mut self) {
        self.misaligned = false;
        self.unstable = false;
        self.ticks_since_correction = 0;
        self.force_factor = 1.0;
    }

    /// One tick. Non-finite target, axis or FuzzyEn are rejected and leave the state unchanged.
    pub fn step(&mut self, input: &RegulationInput) -> Result<Decision, ContactError> {
        let c = &self.cfg;
        for (name, v) in [
            ("target.x", input.target[0]),
            ("target.y", input.target[1]),
            ("roll_axis_angle", input.roll_axis_angle),
        ] {
            if !v.is_finite() {
                return Err(ContactError::InvalidParameter { name, value: v, reason: "not finite" });
            }
        }
        if let Some(f) = input.fuzzy_en {
            if !f.is_finite() {
                return Err(ContactError::InvalidParameter {
                    name: "fuzzy_en",
                    value: f,
                    reason: "not finite",
                });
            }
            if !self.unstable && f > c.fuzzy_on {
                self.unstable = true;
            } else if self.unstable && f < c.fuzzy_off {
                self.unstable = false;
            }
        }
        let interval = if self.unstable { c.interval_unstable } else { c.interval_nominal };
        let path_smoothing = if self.unstable { c.smoothing_unstable } else { 0.0 };
        self.ticks_since_correction = self.ticks_since_correction.saturating_add(1);

        let (d, roll_correction, factor_target) = match input.contact.centroid() {
            None => {
                // No contact: nothing to align; the alignment phase (not this regulation) restores it.
                self.misaligned = false;
                (None, 0.0, 1.0)
            }
            Some(centroid) => {
                let (d, e) = centroid_error(&centroid, input.target[0], input.target[1]);
                if !self.misaligned && d > c.d_on {
                    self.misaligned = true;
                } else if self.misaligned && d < c.d_off {
                    self.misaligned = false;
                }
                let mut roll = 0.0;
                let mut factor = 1.0;
                if self.misaligned {
                    if self.ticks_since_correction >= interval {
                        let (s, co) = input.roll_axis_angle.sin_cos();
                        let across = e[0] * s - e[1] * co; // e . w, w = (a_y, -a_x)
                        roll = (-c.roll_gain * across).clamp(-c.max_roll_step, c.max_roll_step);
                        self.ticks_since_correction = 0;
                    }
                    factor = (1.0 - c.force_gain * (d - c.d_off).max(0.0)).clamp(c.min_force_factor, 1.0);
                }
                (Some(d), roll, factor)
            }
        };
        let step = (factor_target - self.force_factor).clamp(-c.force_factor_rate, c.force_factor_rate);
        self.force_factor += step;
        Ok(Decision {
            in_contact: d.is_some(),
            d,
            misaligned: self.misaligned,
            unstable: self.unstable,
            roll_correction,
            force_factor: self.force_factor,
            correction_interval: interval,
            path_smoothing,
        })
    }
}

/// Settings of [`PathLead`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[non_exhaustive]
pub struct PathLeadConfig {
    /// Adaptation gain: the lead moves by this fraction of the along-motion centroid error per pad frame.
    /// Default 0.05 (a ~20-frame, 0.2 s at the pad's 100 Hz, time constant).
    pub gain: f64,
    /// Largest lead (m). Default 0.02 (the sponge's half length plus margin: a lag beyond it is not a
    /// friction lag but a stuck or lost sponge, which the safety envelope handles).
    pub max_lead_m: f64,
    /// Speed (m/s) below which the lead is scaled down in proportion, so it passes smoothly through zero where
    /// the plan stops or reverses, and below which it does not adapt. Default 0.005.
    pub speed_ref_m_s: f64,
}

impl Default for PathLeadConfig {
    fn default() -> Self {
        Self { gain: 0.05, max_lead_m: 0.02, speed_ref_m_s: 0.005 }
    }
}

impl PathLeadConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ContactError> {
        for (name, v) in
            [("gain", self.gain), ("max_lead_m", self.max_lead_m), ("speed_ref_m_s", self.speed_ref_m_s)]
        {
            if !v.is_finite() || v <= 0.0 {
                return Err(ContactError::InvalidParameter {
                    name,
                    value: v,
                    reason: "must be finite and > 0",
                });
            }
        }
        if self.gain > 1.0 {
            return Err(ContactError::InvalidParameter {
                name: "gain",
                value: self.gain,
                reason: "must be <= 1 (a larger step overshoots the measured lag)",
            });
        }
        Ok(())
    }
}

/// Algorithm 2's trajectory modification for the centroid error the roll cannot reach: while the plan moves,
/// the sponge's pressure centre trails its set-point by a lag L along the motion (Coulomb friction over the
/// lateral compliance, plus the pivot; both independent of speed once sliding). The lead estimate is adapted
/// from the centroid error e = C - C* projected on the motion direction v/|v|:
///   L <- clamp(L - gain (e . v/|v|), 0, max_lead),
/// and the set-point is offset by L v / max(|v|, v_ref). Pure: it returns the offset and applies nothing.
#[derive(Debug, Clone)]
pub struct PathLead {
    cfg: PathLeadConfig,
    lead_m: f64,
}

impl PathLead {
    pub fn new(cfg: PathLeadConfig) -> Result<Self, ContactError> {
        cfg.validate()?;
        Ok(Self { cfg, lead_m: 0.0 })
    }

    /// The current lag estimate L (m).
    pub fn lead_m(&self) -> f64 {
        self.lead_m
    }

    /// Back to no lead (between swabs).
    pub fn reset(&mut self) {
        self.lead_m = 0.0;
    }

    /// The set-point offset (m, site frame) for the planned velocity `velocity` (m/s, site frame), after
    /// adapting on this pad frame's centroid error `error` = C - C* (m), if the pad sees contact.
    /// Non-finite inputs are rejected and leave the estimate unchanged.
    pub fn step(&mut self, error: Option<[f64; 2]>, velocity: [f64; 2]) -> Result<[f64; 2], ContactError> {
        let named = [("velocity.x", velocity[0]), ("velocity.y", velocity[1])];
        let errs = error.map(|e| [("error.x", e[0]), ("error.y", e[1])]);
        for (name, v) in named.iter().chain(errs.iter().flatten()) {
            if !v.is_finite() {
                return Err(ContactError::InvalidParameter { name, value: *v, reason: "not finite" });
            }
        }
        let speed = velocity[0].hypot(velocity[1]);
        if let (Some(e), true) = (error, speed >= self.cfg.speed_ref_m_s) {
            let along = (e[0] * velocity[0] + e[1] * velocity[1]) / speed;
            self.lead_m = (self.lead_m - self.cfg.gain * along).clamp(0.0, self.cfg.max_lead_m);
        }
        let scale = self.lead_m / speed.max(self.cfg.speed_ref_m_s);
        Ok([scale * velocity[0], scale * velocity[1]])
    }
}

#[cfg(test)]
mod path_lead_tests {
    use super::*;

    // A sponge that trails its set-point by a fixed 12 mm along a +y stroke: the lead converges to the lag
    // (the error decays by (1 - gain) per frame; 200 frames leave 0.95^200 ~ 4e-5 of it, < 1 um), and the
    // offset flips with the motion's direction.
    #[test]
    fn lead_converges_to_a_constant_lag_and_follows_the_direction() {
        let mut lead = PathLead::new(PathLeadConfig::default()).unwrap();
        let lag = 0.012;
        let v = [0.0, 0.02];
        let mut offset = [0.0; 2];
        for _ in 0..200 {
            // The pressure centre sits at set-point + offset - lag along v; C* is the plan point.
            let e = [offset[0], offset[1] - lag];
            offset = lead.step(Some(e), v).unwrap();
        }
        assert!((lead.lead_m() - lag).abs() < 1e-6, "lead {}", lead.lead_m());
        assert!((offset[1] - lag).abs() < 1e-6 && offset[0] == 0.0, "{offset:?}");
        let back = lead.step(None, [0.0, -0.02]).unwrap();
        assert!((back[1] + lag).abs() < 1e-6, "reversed stroke leads the other way: {back:?}");
        // Half the reference speed: half the offset (smooth through a stop), and no adaptation.
        let slow = lead.step(Some([0.0, 0.05]), [0.0025, 0.0]).unwrap();
        assert!((slow[0] - 0.5 * lag).abs() < 1e-6 && (lead.lead_m() - lag).abs() < 1e-6, "{slow:?}");
    }

    #[test]
    fn lead_is_bounded_and_rejects_bad_input() {
        let mut lead = PathLead::new(PathLeadConfig::default()).unwrap();
        for _ in 0..1000 {
            lead.step(Some([0.0, -1.0]), [0.0, 0.02]).unwrap();
        }
        assert_eq!(lead.lead_m(), 0.02, "clamped at max_lead_m");
        for _ in 0..1000 {
            lead.step(Some([0.0, 1.0]), [0.0, 0.02]).unwrap();
        }
        assert_eq!(lead.lead_m(), 0.0, "never negative: a lead, not a lag");
        let err = lead.step(Some([f64::NAN, 0.0]), [0.0, 0.02]).unwrap_err();
        assert!(matches!(err, ContactError::InvalidParameter { name: "error.x", .. }), "{err:?}");
        assert!(PathLead::new(PathLeadConfig { gain: 1.5, ..PathLeadConfig::default() }).is_err());
        assert!(PathLead::new(PathLeadConfig { max_lead_m: f64::NAN, ..PathLeadConfig::default() }).is_err());
    }
}
