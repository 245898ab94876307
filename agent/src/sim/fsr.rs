//! Force-sensing resistor readout: power-law conductance, voltage divider, 12-bit ADC; the sponge's
//! transmission of the contact load onto the embedded sensor; the nominal calibration curve.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::config::FsrConfig;
use super::error::SimError;

/// Full scale of a 12-bit ADC.
pub const ADC_MAX: u16 = 4095;

/// The noiseless electrical model of a bare FSR and its divider.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FsrElectrical {
    supply_v: f64,
    reference_v: f64,
    divider_ohm: f64,
    g1: f64,
    alpha: f64,
}

impl FsrElectrical {
    pub fn from_config(c: &FsrConfig) -> Self {
        Self {
            supply_v: c.supply_v,
            reference_v: c.adc_reference_v,
            divider_ohm: c.divider_ohm,
            g1: c.conductance_at_1n_s,
            alpha: c.conductance_exponent,
        }
    }

    /// A divider-plus-power-law element with the given parameters (the pad's cells use this too).
    pub(crate) fn new(supply_v: f64, reference_v: f64, divider_ohm: f64, g1: f64, alpha: f64) -> Self {
        Self { supply_v, reference_v, divider_ohm, g1, alpha }
    }

    /// Conductance at force `f` newtons: G = g1 F^alpha (Interlink FSR integration guide: conductance is
    /// roughly a power of force).
    pub fn conductance(&self, force_n: f64) -> f64 {
        if force_n > 0.0 {
            self.g1 * force_n.powf(self.alpha)
        } else {
            0.0
        }
    }

    /// Divider output V = Vcc R_m G / (1 + R_m G) (FSR to supply, R_m to ground), volts.
    pub fn voltage(&self, conductance_s: f64) -> f64 {
        let rg = self.divider_ohm * conductance_s.max(0.0);
        self.supply_v * rg / (1.0 + rg)
    }

    /// Continuous (unrounded, unclipped) ADC counts for a voltage.
    pub fn counts(&self, volts: f64) -> f64 {
        volts / self.reference_v * ADC_MAX as f64
    }

    /// Noiseless ADC value for a force on the bare sensor: the "expected" curve of the paper's test.
    pub fn expected_adc(&self, force_n: f64) -> f64 {
        self.counts(self.voltage(self.conductance(force_n))).clamp(0.0, ADC_MAX as f64)
    }

    /// Nominal calibration: the inverse of [`Self::expected_adc`], ADC counts to newtons on the bare sensor.
    /// Errors: `AdcOutOfRange` above 4095, `AdcSaturated` where the divider's voltage reaches the supply
    /// (no finite force maps there).
    pub fn adc_to_newtons(&self, adc: u16) -> Result<f64, SimError> {
        if adc > ADC_MAX {
            return Err(SimError::AdcOutOfRange { adc });
        }
        let v = adc as f64 / ADC_MAX as f64 * self.reference_v;
        if v >= self.supply_v * (1.0 - 1e-9) {
            return Err(SimError::AdcSaturated { adc });
        }
        // Invert V = Vcc R G / (1 + R G): G = V / (R (Vcc - V)); then F = (G / g1)^(1/alpha).
        let g = v / (self.divider_ohm * (self.supply_v - v));
        Ok((g / self.g1).powf(1.0 / self.alpha))
    }
}

/// The sponge's load transmission onto the embedded sensor as a function of the compression ratio
/// rho = c / c_max: tau(rho) = tau0 + (tau1 - tau0) rho^q. Below the crossing the sponge carries part of the
/// load around the sensor (under-registration); near full compression the densified foam concentrates the
/// load onto the stiff sensor disc (over-registration). The paper (section "Embedded FSR Sensor Behavior
/// Evaluation") reports both phases but no curve; this form and its defaults are ours.
pub fn transmission(c: &FsrConfig, rho: f64) -> f64 {
    let r = rho.clamp(0.0, 1.0);
    c.transmission_at_zero
        + (c.transmission_at_full - c.transmission_at_zero) * r.powf(c.transmission_exponent)
}

/// A noisy, drifting FSR readout: white noise, a random-walk offset and conductance creep under load.
#[derive(Debug, Clone)]
pub struct FsrReadout {
    electrical: FsrElectrical,
    noise: f64,
    drift_per_sqrt_s: f64,
    creep_per_decade: f64,
    offset_counts: f64,
    loaded_s: f64,
}

/// Load below which the creep clock resets, newtons.
const CREEP_RESET_N: f64 = 0.2;

impl FsrReadout {
    pub fn new(c: &FsrConfig) -> Self {
        Self {
            electrical: FsrElectrical::from_config(c),
            noise: c.adc_noise_counts,
            drift_per_sqrt_s: c.drift_counts_per_sqrt_s,
            creep_per_decade: c.creep_per_decade,
            offset_counts: 0.0,
            loaded_s: 0.0,
        }
    }

    /// One conversion of `force_n` on the sensor element, `dt_s` after the previous one.
    pub fn sample(&mut self, force_n: f64, dt_s: f64, rng: &mut ChaCha8Rng) -> u16 {
        if force_n > CREEP_RESET_N {
            self.loaded_s += dt_s;
        } else {
            self.loaded_s = 0.0;
        }
        let z_drift: f64 = rng.sample(StandardNormal);
        self.offset_counts += self.drift_per_sqrt_s * dt_s.sqrt() * z_drift;
        // Creep: FSR conductance rises roughly logarithmically in time under constant load (Interlink).
        let creep = 1.0 + self.creep_per_decade * (1.0 + self.loaded_s).log10();
        let g = self.electrical.conductance(force_n) * creep;
        let z: f64 = rng.sample(StandardNormal);
        let counts = self.electrical.counts(self.electrical.voltage(g)) + self.offset_counts + self.noise * z;
        round_counts(counts, ADC_MAX as f64)
    }
}

/// ADC counts, rounded half away from zero and clamped to `0..=max` (`max` a whole number of counts): the
/// same value as `x.round().clamp(0.0, max) as u16`, without libm's `round` (a call on baseline x86-64,
/// 10 % of a simulated swab).
pub fn round_counts(x: f64, max: f64) -> u16 {
    let x = x.clamp(0.0, max);
    let t = x as u16;
    // Exact: 0 <= x - t < 1 is representable (Sterbenz for t >= 1, x itself for t = 0).
    if x - t as f64 >= 0.5 {
        t + 1
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_counts_is_round_then_clamp() {
        let reference = |x: f64, max: f64| x.round().clamp(0.0, max) as u16;
        let mut edges = vec![f64::NAN, -1e300, -0.5, -0.0, 0.0, 0.49999999999999994, 0.5, 1.5, 2.5, 4094.5];
        edges.extend([4095.0, 4095.4999999, 4095.5, 1e300, f64::INFINITY, f64::NEG_INFINITY]);
        for x in edges.into_iter().chain((-2000..900_000).map(|k| k as f64 * 0.004_999_999_9)) {
            for max in [4095.0, 3000.0] {
                assert_eq!(round_counts(x, max), reference(x, max), "x = {x:e}, max = {max}");
            }
        }
    }

    #[test]
    fn calibration_inverts_the_bare_model() {
        let e = FsrElectrical::from_config(&FsrConfig::default());
        for f in [0.2, 1.0, 5.0, 12.5, 25.0] {
            let adc = e.expected_adc(f).round() as u16;
            let back = e.adc_to_newtons(adc).unwrap();
            // One count of quantisation is at most ~1.5% of force at these loads (slope of the curve).
            assert!((back - f).abs() / f < 0.02, "f {f} adc {adc} back {back}");
        }
        assert!(matches!(e.adc_to_newtons(4096), Err(SimError::AdcOutOfRange { adc: 4096 })));
        assert!(matches!(e.adc_to_newtons(4095), Err(SimError::AdcSaturated { adc: 4095 })));
        assert_eq!(e.adc_to_newtons(0).unwrap(), 0.0);
    }

    #[test]
    fn transmission_under_then_over_registers() {
        let c = FsrConfig::default();
        assert!((transmission(&c, 0.0) - 0.55).abs() < 1e-12);
        assert!(transmission(&c, 0.3) < 1.0);
        assert!(transmission(&c, 0.9) > 1.0);
    }
}
