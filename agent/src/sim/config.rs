//! Parameters of the simulated cell, with units in every name and plausible defaults.
//!
//! Every struct is `#[non_exhaustive]` with `Default` and `#[serde(default)]`: a scenario file states only
//! what it changes, and new parameters do not break old files. [`SimConfig::validate`] checks every field;
//! [`crate::sim::SimCell::new`] refuses an invalid configuration.

use serde::{Deserialize, Serialize};

use super::error::SimError;
use super::fault::FaultEvent;

/// The whole simulated cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct SimConfig {
    /// Seed of every random stream (sensor noise, pad gains, latency jitter): same seed, same run, bit for bit.
    pub seed: u64,
    /// Control period of the arm's servo interface, seconds (UR e-Series RTDE: 2 ms = 500 Hz).
    pub control_period_s: f64,
    /// Physics sub-steps per control period (the contact is stiff near full sponge compression).
    pub substeps: u32,
    pub arm: ArmConfig,
    pub tool: ToolConfig,
    pub site: SiteConfig,
    pub fsr: FsrConfig,
    pub pad: PadConfig,
    /// Timed fault events of this run.
    pub faults: Vec<FaultEvent>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 0x5EED_CE11,
            control_period_s: 0.002,
            substeps: 4,
            arm: ArmConfig::default(),
            tool: ToolConfig::default(),
            site: SiteConfig::default(),
            fsr: FsrConfig::default(),
            pad: PadConfig::default(),
            faults: Vec::new(),
        }
    }
}

/// The UR5e-like TCP servo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct ArmConfig {
    /// Natural frequency of the second-order TCP position tracking, Hz (servoL with gain ~300: 10-20 Hz).
    pub position_bandwidth_hz: f64,
    /// Natural frequency of the orientation tracking, Hz.
    pub orientation_bandwidth_hz: f64,
    /// Damping ratio of both tracking loops (1 = critically damped).
    pub damping_ratio: f64,
    /// Cycles between `servo` and the target taking effect (UR: 1-2).
    pub latency_cycles: u32,
    /// Largest accepted jump of a servo target from the measured TCP position, metres (else `Rejected`).
    pub max_target_jump_m: f64,
    /// Largest accepted jump of a servo target's orientation from the measured one, radians.
    pub max_target_jump_rad: f64,
    /// Contact force at which the arm's safety system latches a protective stop, newtons.
    pub protective_stop_force_n: f64,
    /// Initial TCP position in the base frame, metres (default: sponge 3 cm above the site centre).
    pub home_position_m: [f64; 3],
    /// Initial roll about the tool's roll axis (tool +y), radians, from the nominal orientation.
    pub home_roll_rad: f64,
}

impl Default for ArmConfig {
    fn default() -> Self {
        let tool = ToolConfig::default();
        let site = SiteConfig::default();
        let geometry = super::tool::ToolGeometry::from_config(&tool, &site);
        let centre = [site.pad_origin_m[0] + 0.05, site.pad_origin_m[1] + 0.05];
        let home = geometry.tcp_pose_for_sponge(centre, -0.03, 0.0);
        Self {
            position_bandwidth_hz: 15.0,
            orientation_bandwidth_hz: 12.0,
            damping_ratio: 0.85,
            latency_cycles: 1,
            max_target_jump_m: 0.02,
            max_target_jump_rad: 0.2,
            protective_stop_force_n: 60.0,
            home_position_m: [home.position.x, home.position.y, home.position.z],
            home_roll_rad: 0.0,
        }
    }
}

/// The swab: an elastic handle in series with a wet sponge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct ToolConfig {
    /// Handle length from the TCP (gripper) to the sponge's back face, metres.
    pub handle_length_m: f64,
    /// Rake of the handle below the tool's -x axis at zero roll, radians (the gripper holds the swab inclined).
    pub handle_rake_rad: f64,
    /// Bending stiffness of the handle at its tip (3EI/L^3), N/m.
    pub handle_bending_stiffness_n_per_m: f64,
    /// Damping of the handle's bending, N s/m.
    pub handle_damping_n_s_per_m: f64,
    /// Lateral stiffness of handle plus sponge shear against the surface, N/m.
    pub lateral_stiffness_n_per_m: f64,
    /// Mass of sponge and handle tip, dry, kg.
    pub tip_mass_dry_kg: f64,
    /// Sponge thickness, metres.
    pub sponge_thickness_m: f64,
    /// Fraction of the thickness the sponge can be compressed to (full compression), 0..1.
    pub sponge_max_compression_ratio: f64,
    /// Small-compression stiffness of the dry sponge, N/m.
    pub sponge_stiffness_dry_n_per_m: f64,
    /// Hardening exponent n of F = k c / (1 - c/c_max)^n.
    pub sponge_hardening_exponent: f64,
    /// Sponge damping, N s/m.
    pub sponge_damping_n_s_per_m: f64,
    /// Fraction of stiffness a fully wet sponge loses, 0..1.
    pub wet_softening: f64,
    /// Footprint of the sponge along base x (the handle's direction), metres.
    pub footprint_x_m: f64,
    /// Footprint of the sponge along base y, metres.
    pub footprint_y_m: f64,
    /// Static friction coefficient of the dry sponge on the site.
    pub friction_static_dry: f64,
    /// Kinetic friction coefficient of the dry sponge.
    pub friction_kinetic_dry: f64,
    /// Multiplier of both friction coefficients when fully wet (a wet film lubricates).
    pub friction_wet_factor: f64,
    /// Gain of the pivot's pressure-centre shift against the stroke (see the module doc), dimensionless.
    pub pivot_gain: f64,
    /// Liquid the sponge holds when saturated, millilitres.
    pub absorb_capacity_ml: f64,
    /// Absorption rate on a site of wetness 1 with a dry sponge, ml/s.
    pub absorb_rate_ml_per_s: f64,
    /// Initial wetness (pre-moistened in buffer), 0..1.
    pub initial_wetness: f64,
    /// Handle deflection beyond which rolling under pivot distorts the tool, metres.
    pub distortion_deflection_m: f64,
    /// Fraction of the static friction limit that counts as pivoting for distortion.
    pub distortion_pivot_ratio: f64,
    /// Handle deflection that distorts the tool even without pivot, metres.
    pub yield_deflection_m: f64,
    /// Permanent set one distortion event leaves in the handle (tip lifted), metres.
    pub distortion_set_m: f64,
}

impl Default for ToolConfig {
    fn default() -> Self {
        Self {
            handle_length_m: 0.15,
            handle_rake_rad: 0.35,
            handle_bending_stiffness_n_per_m: 400.0,
            handle_damping_n_s_per_m: 1.5,
            lateral_stiffness_n_per_m: 800.0,
            tip_mass_dry_kg: 0.015,
            sponge_thickness_m: 0.02,
            sponge_max_compression_ratio: 0.75,
            sponge_stiffness_dry_n_per_m: 500.0,
            sponge_hardening_exponent: 1.0,
            sponge_damping_n_s_per_m: 4.0,
            wet_softening: 0.45,
            footprint_x_m: 0.04,
            footprint_y_m: 0.025,
            friction_static_dry: 0.7,
            friction_kinetic_dry: 0.55,
            friction_wet_factor: 0.75,
            pivot_gain: 1.0,
            absorb_capacity_ml: 6.0,
            absorb_rate_ml_per_s: 0.06,
            initial_wetness: 0.25,
            distortion_deflection_m: 0.04,
            distortion_pivot_ratio: 0.7,
            yield_deflection_m: 0.06,
            distortion_set_m: 0.002,
        }
    }
}

/// The sampling site: a horizontal surface with the pad on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct SiteConfig {
    /// Height of the site surface (the pad's top) in the base frame, metres.
    pub surface_z_m: f64,
    /// Base-frame (x, y) of the pad's corner cell (0, 0) outer corner, metres; the pad extends +x, +y.
    pub pad_origin_m: [f64; 2],
    /// Liquid on the site, 0 (dry) ..= 1 (wet film); scales the sponge's absorption.
    pub site_wetness: f64,
}

impl Default for SiteConfig {
    fn default() -> Self {
        Self { surface_z_m: 0.05, pad_origin_m: [0.35, -0.05], site_wetness: 0.5 }
    }
}

/// The embedded force-sensing resistor and its readout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct FsrConfig {
    /// Divider supply voltage, V.
    pub supply_v: f64,
    /// ADC reference voltage, V.
    pub adc_reference_v: f64,
    /// Measuring resistor of the divider, ohms.
    pub divider_ohm: f64,
    /// Conductance coefficient g1 of G = g1 F^alpha, siemens at 1 N.
    pub conductance_at_1n_s: f64,
    /// Power-law exponent alpha of the conductance.
    pub conductance_exponent: f64,
    /// White ADC noise, counts (1 sigma).
    pub adc_noise_counts: f64,
    /// Random-walk drift of the ADC offset, counts per sqrt(second).
    pub drift_counts_per_sqrt_s: f64,
    /// Conductance creep under sustained load, fraction per decade of seconds loaded.
    pub creep_per_decade: f64,
    /// Sponge transmission at zero compression (< 1: under-registers).
    pub transmission_at_zero: f64,
    /// Sponge transmission at full compression (> 1: over-registers).
    pub transmission_at_full: f64,
    /// Exponent of the transmission curve in the compression ratio.
    pub transmission_exponent: f64,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
}

impl Default for FsrConfig {
    fn default() -> Self {
        Self {
            supply_v: 3.3,
            adc_reference_v: 3.3,
            divider_ohm: 3300.0,
            conductance_at_1n_s: 1.0e-4,
            conductance_exponent: 0.9,
            adc_noise_counts: 2.0,
            drift_counts_per_sqrt_s: 0.3,
            creep_per_decade: 0.02,
            transmission_at_zero: 0.55,
            transmission_at_full: 1.8,
            transmission_exponent: 2.0,
            sample_rate_hz: 1000.0,
        }
    }
}

/// The 16x16 FSR matrix pad (6.25 mm pitch, 10 cm x 10 cm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct PadConfig {
    /// Frame rate, Hz.
    pub frame_rate_hz: f64,
    /// Cell repeatability, relative (1 sigma); the paper quotes about 20%.
    pub repeatability: f64,
    /// Fixed per-cell gain spread (seeded), relative (1 sigma).
    pub gain_spread: f64,
    /// Cell conductance coefficient, siemens at 1 N.
    pub cell_conductance_at_1n_s: f64,
    /// Cell conductance exponent.
    pub cell_conductance_exponent: f64,
    /// Cell divider resistor, ohms.
    pub cell_divider_ohm: f64,
    /// Raw value at which a cell saturates (the readout clips), counts.
    pub saturation_counts: u16,
    /// Additive noise floor, counts (1 sigma).
    pub noise_floor_counts: f64,
    /// Cells that always read 0, as (row, col).
    pub dead_cells: Vec<(usize, usize)>,
}

impl Default for PadConfig {
    fn default() -> Self {
        Self {
            frame_rate_hz: 100.0,
            repeatability: 0.2,
            gain_spread: 0.1,
            cell_conductance_at_1n_s: 5.0e-4,
            cell_conductance_exponent: 1.0,
            cell_divider_ohm: 2000.0,
            saturation_counts: 4000,
            noise_floor_counts: 3.0,
            dead_cells: Vec::new(),
        }
    }
}

fn finite(field: &'static str, value: f64) -> Result<f64, SimError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(SimError::NonFinite { field, value })
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), SimError> {
    if finite(field, value)? > 0.0 {
        Ok(())
    } else {
        Err(SimError::NonPositive { field, value })
    }
}

fn within(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), SimError> {
    let v = finite(field, value)?;
    if (min..=max).contains(&v) {
        Ok(())
    } else {
        Err(SimError::OutOfRange { field, value, min, max })
    }
}

impl SimConfig {
    /// Checks every parameter; the error names the first bad field.
    /// Reads a simulation config file (JSON; missing fields take their defaults) and validates it.
    pub fn load(path: &std::path::Path) -> Result<Self, SimError> {
        let file_err = |reason: String| SimError::File { path: path.display().to_string(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| file_err(e.to_string()))?;
        let cfg: SimConfig = serde_json::from_str(&text).map_err(|e| file_err(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), SimError> {
        within("control_period_s", self.control_period_s, 1e-4, 0.1)?;
        if !(1..=64).contains(&self.substeps) {
            return Err(SimError::CountOutOfRange {
                field: "substeps",
                value: self.substeps as u64,
                min: 1,
                max: 64,
            });
        }
        let a = &self.arm;
        positive("arm.position_bandwidth_hz", a.position_bandwidth_hz)?;
        positive("arm.orientation_bandwidth_hz", a.orientation_bandwidth_hz)?;
        // Explicit integration of the servo needs omega * h well below 1.
        let h = self.control_period_s / self.substeps as f64;
        let omega = 2.0 * std::f64::consts::PI * a.position_bandwidth_hz.max(a.orientation_bandwidth_hz);
        within("arm.position_bandwidth_hz (times the sub-step)", omega * h, 0.0, 0.3)?;
        within("arm.damping_ratio", a.damping_ratio, 0.1, 5.0)?;
        if a.latency_cycles > 8 {
            return Err(SimError::CountOutOfRange {
                field: "arm.latency_cycles",
                value: a.latency_cycles as u64,
                min: 0,
                max: 8,
            });
        }
        positive("arm.max_target_jump_m", a.max_target_jump_m)?;
        positive("arm.max_target_jump_rad", a.max_target_jump_rad)?;
        positive("arm.protective_stop_force_n", a.protective_stop_force_n)?;
        for (i, field) in ["arm.home_position_m[0]", "arm.home_position_m[1]", "arm.home_position_m[2]"]
            .into_iter()
            .enumerate()
        {
            finite(field, a.home_position_m[i])?;
        }
        within("arm.home_roll_rad", a.home_roll_rad, -1.0, 1.0)?;

        let t = &self.tool;
        positive("tool.handle_length_m", t.handle_length_m)?;
        within("tool.handle_rake_rad", t.handle_rake_rad, 0.0, 1.2)?;
        positive("tool.handle_bending_stiffness_n_per_m", t.handle_bending_stiffness_n_per_m)?;
        within("tool.handle_damping_n_s_per_m", t.handle_damping_n_s_per_m, 0.0, 1e3)?;
        positive("tool.lateral_stiffness_n_per_m", t.lateral_stiffness_n_per_m)?;
        positive("tool.tip_mass_dry_kg", t.tip_mass_dry_kg)?;
        positive("tool.sponge_thickness_m", t.sponge_thickness_m)?;
        within("tool.sponge_max_compression_ratio", t.sponge_max_compression_ratio, 0.05, 0.95)?;
        positive("tool.sponge_stiffness_dry_n_per_m", t.sponge_stiffness_dry_n_per_m)?;
        within("tool.sponge_hardening_exponent", t.sponge_hardening_exponent, 0.0, 4.0)?;
        within("tool.sponge_damping_n_s_per_m", t.sponge_damping_n_s_per_m, 0.0, 1e3)?;
        within("tool.wet_softening", t.wet_softening, 0.0, 0.9)?;
        within("tool.footprint_x_m", t.footprint_x_m, 1e-3, 0.1)?;
        within("tool.footprint_y_m", t.footprint_y_m, 1e-3, 0.1)?;
        within("tool.friction_static_dry", t.friction_static_dry, 0.0, 3.0)?;
        within("tool.friction_kinetic_dry", t.friction_kinetic_dry, 0.0, t.friction_static_dry)?;
        within("tool.friction_wet_factor", t.friction_wet_factor, 0.0, 2.0)?;
        within("tool.pivot_gain", t.pivot_gain, 0.0, 10.0)?;
        positive("tool.absorb_capacity_ml", t.absorb_capacity_ml)?;
        within("tool.absorb_rate_ml_per_s", t.absorb_rate_ml_per_s, 0.0, 10.0)?;
        within("tool.initial_wetness", t.initial_wetness, 0.0, 1.0)?;
        positive("tool.distortion_deflection_m", t.distortion_deflection_m)?;
        within("tool.distortion_pivot_ratio", t.distortion_pivot_ratio, 0.0, 1.0)?;
        within("tool.yield_deflection_m", t.yield_deflection_m, t.distortion_deflection_m, 1.0)?;
        within("tool.distortion_set_m", t.distortion_set_m, 0.0, 0.05)?;

        let s = &self.site;
        finite("site.surface_z_m", s.surface_z_m)?;
        finite("site.pad_origin_m[0]", s.pad_origin_m[0])?;
        finite("site.pad_origin_m[1]", s.pad_origin_m[1])?;
        within("site.site_wetness", s.site_wetness, 0.0, 1.0)?;

        let f = &self.fsr;
        positive("fsr.supply_v", f.supply_v)?;
        positive("fsr.adc_reference_v", f.adc_reference_v)?;
        positive("fsr.divider_ohm", f.divider_ohm)?;
        positive("fsr.conductance_at_1n_s", f.conductance_at_1n_s)?;
        within("fsr.conductance_exponent", f.conductance_exponent, 0.1, 3.0)?;
        within("fsr.adc_noise_counts", f.adc_noise_counts, 0.0, 500.0)?;
        within("fsr.drift_counts_per_sqrt_s", f.drift_counts_per_sqrt_s, 0.0, 100.0)?;
        within("fsr.creep_per_decade", f.creep_per_decade, 0.0, 0.5)?;
        within("fsr.transmission_at_zero", f.transmission_at_zero, 0.05, 1.0)?;
        within("fsr.transmission_at_full", f.transmission_at_full, 1.0, 5.0)?;
        within("fsr.transmission_exponent", f.transmission_exponent, 0.2, 8.0)?;
        within("fsr.sample_rate_hz", f.sample_rate_hz, 1.0, 100_000.0)?;

        let p = &self.pad;
        within("pad.frame_rate_hz", p.frame_rate_hz, 1.0, 2000.0)?;
        within("pad.repeatability", p.repeatability, 0.0, 1.0)?;
        within("pad.gain_spread", p.gain_spread, 0.0, 0.5)?;
        positive("pad.cell_conductance_at_1n_s", p.cell_conductance_at_1n_s)?;
        within("pad.cell_conductance_exponent", p.cell_conductance_exponent, 0.1, 3.0)?;
        positive("pad.cell_divider_ohm", p.cell_divider_ohm)?;
        if p.saturation_counts == 0 || p.saturation_counts > 4095 {
            return Err(SimError::CountOutOfRange {
                field: "pad.saturation_counts",
                value: p.saturation_counts as u64,
                min: 1,
                max: 4095,
            });
        }
        within("pad.noise_floor_counts", p.noise_floor_counts, 0.0, 500.0)?;
        for (index, &(row, col)) in p.dead_cells.iter().enumerate() {
            if row >= crate::hal::PAD_CELLS || col >= crate::hal::PAD_CELLS {
                return Err(SimError::DeadCellOffPad { index, row, col });
            }
        }
        for (index, fault) in self.faults.iter().enumerate() {
            fault.validate(index)?;
        }
        Ok(())
    }
}
