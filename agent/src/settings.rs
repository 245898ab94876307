//! `swab-agent`'s settings: built-in defaults, then a TOML file (`--config PATH`, else
//! `/etc/swabfleet/swab-agent.toml`), then `SWAB__SECTION__KEY` environment variables
//! (layering and the loader in [`swab_host::settings`]).
//!
//! Sections: `[agent]` (identity, sites, state, pinned bundle key), `[zenoh]` (mode, endpoints, TLS),
//! `[hardware]` (simulated cell, or UR RTDE + serial FSR and pad), `[safety]` ([`SafetyConfig`]),
//! `[timings]` (the fleet link's periods) and `[log]`. [`Settings::load_from`] refuses unknown keys and bad
//! values naming the key and its source; the conversions ([`Settings::agent_config`],
//! [`Settings::zenoh_config`], [`Settings::hardware`]) give the library's own config types.
//! `deploy/config/swab-agent.toml` is a complete example.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use swab_common::bundle::{parse_signing_key, parse_verifying_key};
use swab_common::proto;
use swab_host::settings::{
    self as layered, zenoh_config, BinarySettings, Layered, LogSettings, SettingsError, ZenohSettings,
};

use crate::cell::estimate::{EstimateError, ForceEstimateConfig, PadForceCalibration};
use crate::cell::safety::{SafetyConfig, SafetyConfigError};
use crate::drivers::calibration::{ForceCalibration, PadCalibration};
use crate::drivers::doctor::{DoctorConfig, DoctorOverrides, DoctorSetupError};
use crate::drivers::rtde::RtdeConfig;
use crate::drivers::serial::SerialConfig;
use crate::fleet::AgentConfig;

mod limits;

/// The binary whose settings file this is: `/etc/swabfleet/swab-agent.toml`.
pub const BINARY: &str = "swab-agent";

/// `[agent]`: who the cell is and what it can do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CellSection {
    /// Plant id (required), a key-expression chunk: `swab/<plant>/<cell>/...`.
    pub plant: String,
    /// Cell id within the plant (required).
    pub cell: String,
    /// Tool type the cell holds (required); bundles are per tool type.
    pub tool_type: String,
    /// Site ids this cell can reach.
    pub sites: Vec<String>,
    /// Durable queue, outbox and current bundle.
    pub state_dir: PathBuf,
    /// Hex ed25519 public key of the coordinator, pinned: it signs bundles and seals assignments and
    /// acknowledgements (required; `deploy/dev-ca.sh` makes one).
    pub pinned_key: Option<PathBuf>,
    /// Hex ed25519 secret key of this cell: it seals everything the cell sends; the coordinator enrols its
    /// public half (required; `swab-agent keygen` or `deploy/dev-ca.sh` makes one). Readable by the
    /// service's user only.
    pub identity_key: Option<PathBuf>,
    pub queue_capacity: usize,
}

impl Default for CellSection {
    fn default() -> Self {
        CellSection {
            plant: String::new(),
            cell: String::new(),
            tool_type: String::new(),
            sites: Vec::new(),
            state_dir: PathBuf::from("/var/lib/swabfleet/agent"),
            pinned_key: None,
            identity_key: None,
            queue_capacity: 64,
        }
    }
}

/// Which hardware the cell drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HardwareMode {
    /// The simulated cell (CI, demos).
    Sim,
    /// A UR e-Series arm over RTDE, the FSR and the pad on serial lines.
    Rtde,
}

/// `[hardware]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareSection {
    pub mode: HardwareMode,
    /// Simulation config (JSON, as `swab-agent experiments --sim-config`); defaults when unset.
    pub sim_config: Option<PathBuf>,
    /// The controller's RTDE address, e.g. `192.0.2.10:30004` (mode `rtde`).
    pub rtde_address: Option<String>,
    /// Serial device of the sponge's FSR (mode `rtde`).
    pub fsr_device: Option<String>,
    /// Serial device of the 16x16 pad (mode `rtde`).
    pub pad_device: Option<String>,
    /// Line rate of both serial devices; the drivers' default (921600) when unset.
    pub serial_baud: Option<u32>,
    /// The sponge FSR's characterisation table, `adc,newtons` CSV (docs/protocols.md, "Calibration").
    pub fsr_calibration: Option<PathBuf>,
    /// The pad's per-cell gain and offset, JSON `{"gain": 16x16, "offset": 16x16}`.
    pub pad_calibration: Option<PathBuf>,
    /// The pad as a force sensor for the force estimate (`[force_estimate]`), JSON `{"cells": {"gain":
    /// 16x16, "offset": 16x16}, "curve": [[value, newtons], ...]}`; without it (mode `rtde`) the loop
    /// tracks the FSR as calibrated. Mode `sim` commissions the simulated pad itself.
    pub pad_force_calibration: Option<PathBuf>,
}

impl Default for HardwareSection {
    fn default() -> Self {
        HardwareSection {
            mode: HardwareMode::Sim,
            sim_config: None,
            rtde_address: None,
            fsr_device: None,
            pad_device: None,
            serial_baud: None,
            fsr_calibration: None,
            pad_calibration: None,
            pad_force_calibration: None,
        }
    }
}

/// `[timings]`: the fleet link's periods, milliseconds. Defaults are [`AgentConfig::new`]'s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimingsSection {
    pub status_period_ms: u64,
    pub outbox_retry_ms: u64,
    pub bundle_poll_ms: u64,
    pub reconcile_timeout_ms: u64,
    pub query_timeout_ms: u64,
    /// On SIGTERM/SIGINT, how long the swab in flight may go on before it is retracted.
    pub stop_timeout_ms: u64,
    /// On SIGTERM/SIGINT, how long to wait for the outbox's acknowledgements once the worker is done.
    pub stop_flush_ms: u64,
    /// A queued offer older than this is confirmed with the coordinator before it starts.
    pub offer_recheck_ms: u64,
}

impl Default for TimingsSection {
    fn default() -> Self {
        TimingsSection {
            status_period_ms: 1000,
            outbox_retry_ms: 500,
            bundle_poll_ms: 5000,
            reconcile_timeout_ms: 2000,
            query_timeout_ms: 2000,
            stop_timeout_ms: 20_000,
            stop_flush_ms: 3000,
            offer_recheck_ms: 5000,
        }
    }
}

/// The whole settings tree of `swab-agent`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentSettings {
    pub agent: CellSection,
    pub zenoh: ZenohSettings,
    pub hardware: HardwareSection,
    pub safety: SafetyConfig,
    pub timings: TimingsSection,
    pub log: LogSettings,
    /// `swab-agent identify`'s plan: operating points, excitation, LQR weights (docs/configuration.md).
    pub identify: crate::identify::IdentifyConfig,
    /// The wetness-aware force estimate the swab's force loop tracks (docs/configuration.md).
    pub force_estimate: ForceEstimateConfig,
}

impl Default for AgentSettings {
    fn default() -> Self {
        AgentSettings {
            agent: CellSection::default(),
            // The coordinator's default listener (a peer on loopback); deployments connect to a router.
            zenoh: ZenohSettings { connect: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() },
            hardware: HardwareSection::default(),
            safety: SafetyConfig::default(),
            timings: TimingsSection::default(),
            log: LogSettings::default(),
            identify: crate::identify::IdentifyConfig::default(),
            force_estimate: ForceEstimateConfig::default(),
        }
    }
}

/// The hardware a cell runs on, with the drivers' configs.
// Built once at start-up and matched once: the size difference between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Hardware {
    Sim { config: Option<PathBuf> },
    Rtde { arm: RtdeConfig, fsr: SerialConfig, pad: SerialConfig },
}

/// The sensor calibrations named in `[hardware]`, loaded and checked, with the file each came from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Calibrations {
    pub fsr: Option<(PathBuf, ForceCalibration)>,
    pub pad: Option<(PathBuf, PadCalibration)>,
}

/// Loaded and checked settings of `swab-agent`.
#[derive(Debug, Clone)]
pub struct Settings {
    layered: Layered<AgentSettings>,
}

impl BinarySettings for Settings {
    type Values = AgentSettings;
    const BINARY: &'static str = BINARY;
    const LIMITS: &'static [layered::Limit] = limits::LIMITS;
    fn layered(&self) -> &Layered<AgentSettings> {
        &self.layered
    }
    fn from_layered(layered: Layered<AgentSettings>) -> Result<Self, SettingsError> {
        let s = Settings { layered };
        s.validate()?;
        Ok(s)
    }
}

impl Settings {
    /// The process's settings: `--config` (`explicit`) or `/etc/swabfleet/swab-agent.toml`, then `SWAB__*`.
    pub fn load(explicit: Option<&Path>) -> Result<Self, SettingsError> {
        layered::load(explicit, Vec::new())
    }

    /// The checks beyond the schema and the ranges, every problem reported.
    fn validate(&self) -> Result<(), SettingsError> {
        let v = &self.layered.values;
        let l = &self.layered;
        let mut errors = Vec::new();
        for (key, value) in [
            ("agent.plant", &v.agent.plant),
            ("agent.cell", &v.agent.cell),
            ("agent.tool_type", &v.agent.tool_type),
        ] {
            if value.is_empty() {
                errors.push(l.missing(key));
            } else if let Err(e) = proto::validate_id("id", value) {
                errors.push(l.bad(key, e.to_string()));
            }
        }
        for (i, s) in v.agent.sites.iter().enumerate() {
            if let Err(e) = proto::validate_id("site", s) {
                errors.push(l.bad("agent.sites", format!("[{i}]: {e}")));
            }
        }
        if v.agent.pinned_key.is_none() {
            errors.push(l.missing("agent.pinned_key"));
        }
        if v.agent.identity_key.is_none() {
            errors.push(l.missing("agent.identity_key"));
        }
        if let Err(e) = v.safety.validate() {
            let key = match &e {
                SafetyConfigError::NotPositive { field, .. } | SafetyConfigError::ZeroCount { field } => {
                    format!("safety.{field}")
                }
                SafetyConfigError::EmptyWorkspace { .. } => "safety.workspace_min_m".into(),
            };
            // The workspace is a pair of keys: name the one that was set, if either was.
            let key = if key == "safety.workspace_min_m" && l.origin(&key) == layered::Origin::Default {
                "safety.workspace_max_m".to_string()
            } else {
                key
            };
            errors.push(l.bad(&key, e.to_string()));
        }
        if let Err(e) = v.force_estimate.validate() {
            let key = match &e {
                EstimateError::Setting { field, .. } => format!("force_estimate.{field}"),
                EstimateError::Curve { .. } => "hardware.pad_force_calibration".into(),
            };
            errors.push(l.bad(&key, e.to_string()));
        }
        errors.extend(self.hardware().err());
        // One FSR curve (docs/configuration.md): a real cell's is its characterisation file.
        if v.hardware.mode == HardwareMode::Rtde && v.hardware.fsr_calibration.is_none() {
            errors.push(l.missing("hardware.fsr_calibration"));
        }
        errors.extend(v.zenoh.entries().err().map(|e| l.bad(e.key, e.detail)));
        SettingsError::collect(errors)
    }

    /// Reads the key file the setting `key` names and parses it with `parse`.
    fn key_file<K, E: std::fmt::Display>(
        &self,
        key: &str,
        path: Option<&PathBuf>,
        parse: impl FnOnce(&str) -> Result<K, E>,
    ) -> Result<K, SettingsError> {
        let path = path.ok_or_else(|| self.layered.missing(key))?;
        let text = std::fs::read_to_string(path)
            .map_err(|e| self.layered.bad(key, format!("cannot read {}: {e}", path.display())))?;
        parse(&text).map_err(|e| self.layered.bad(key, format!("{}: {e}", path.display())))
    }

    /// The fleet link's config; reads and parses the pinned public key and the cell's identity key.
    pub fn agent_config(&self) -> Result<AgentConfig, SettingsError> {
        let v = &self.layered.values;
        let pinned = self.key_file("agent.pinned_key", v.agent.pinned_key.as_ref(), parse_verifying_key)?;
        let identity =
            self.key_file("agent.identity_key", v.agent.identity_key.as_ref(), parse_signing_key)?;
        let mut c = AgentConfig::new(
            &v.agent.plant,
            &v.agent.cell,
            &v.agent.tool_type,
            v.agent.sites.clone(),
            v.agent.state_dir.clone(),
            pinned,
            identity,
        );
        let ms = Duration::from_millis;
        c.queue_capacity = v.agent.queue_capacity;
        c.status_period = ms(v.timings.status_period_ms);
        c.outbox_retry = ms(v.timings.outbox_retry_ms);
        c.bundle_poll = ms(v.timings.bundle_poll_ms);
        c.reconcile_timeout = ms(v.timings.reconcile_timeout_ms);
        c.query_timeout = ms(v.timings.query_timeout_ms);
        c.stop_timeout = ms(v.timings.stop_timeout_ms);
        c.stop_flush = ms(v.timings.stop_flush_ms);
        c.offer_recheck = ms(v.timings.offer_recheck_ms);
        Ok(c)
    }

    /// The safety envelope (checked at load).
    pub fn safety_config(&self) -> SafetyConfig {
        self.layered.values.safety.clone()
    }

    /// The hardware and its drivers' configs.
    pub fn hardware(&self) -> Result<Hardware, SettingsError> {
        let h = &self.layered.values.hardware;
        let l = &self.layered;
        match h.mode {
            HardwareMode::Sim => Ok(Hardware::Sim { config: h.sim_config.clone() }),
            HardwareMode::Rtde => {
                let need = |key: &str, v: &Option<String>| v.clone().ok_or_else(|| l.missing(key));
                let addr: SocketAddr = need("hardware.rtde_address", &h.rtde_address)?
                    .parse()
                    .map_err(|e| l.bad("hardware.rtde_address", format!("not an IP:port address: {e}")))?;
                let mut fsr = SerialConfig::fsr(need("hardware.fsr_device", &h.fsr_device)?);
                let mut pad = SerialConfig::pad(need("hardware.pad_device", &h.pad_device)?);
                if let Some(baud) = h.serial_baud {
                    if baud == 0 {
                        return Err(l.bad("hardware.serial_baud", "must be positive"));
                    }
                    fsr.baud = baud;
                    pad.baud = baud;
                }
                Ok(Hardware::Rtde { arm: RtdeConfig::new(addr), fsr, pad })
            }
        }
    }

    /// Reads and checks the calibration files of `[hardware]`; a bad one is refused naming the key, where
    /// it was set, the file and what is wrong with it.
    pub fn calibrations(&self) -> Result<Calibrations, SettingsError> {
        Ok(Calibrations { fsr: self.fsr_calibration()?, pad: self.pad_calibration()? })
    }

    /// `hardware.fsr_calibration`, read and checked (see [`calibrations`](Self::calibrations)).
    pub fn fsr_calibration(&self) -> Result<Option<(PathBuf, ForceCalibration)>, SettingsError> {
        self.calibration_file("hardware.fsr_calibration", &self.values().hardware.fsr_calibration, |p| {
            ForceCalibration::load(p)
        })
    }

    /// Which FSR curve `run`, `identify` and `doctor` use and where it came from, one line (`config check`
    /// and `doctor` print it): the cell's characterisation file when `[hardware] fsr_calibration` is set
    /// (required on a real cell), else, on the simulated cell, the bundle's.
    pub fn fsr_curve_in_use(&self) -> Result<String, SettingsError> {
        Ok(match self.fsr_calibration()? {
            Some((path, c)) => format!(
                "FSR curve in use: {} ({}), hardware.fsr_calibration from {}; a bundle whose curve differs \
                 is warned about and swabs with this one",
                path.display(),
                c.describe(),
                self.origin("hardware.fsr_calibration")
            ),
            None => "FSR curve in use: the bundle's (no hardware.fsr_calibration; the simulated cell's \
                     sensor is the one identify characterised)"
                .into(),
        })
    }

    /// `hardware.pad_calibration`, read and checked (see [`calibrations`](Self::calibrations)).
    pub fn pad_calibration(&self) -> Result<Option<(PathBuf, PadCalibration)>, SettingsError> {
        self.calibration_file("hardware.pad_calibration", &self.values().hardware.pad_calibration, |p| {
            PadCalibration::load(p)
        })
    }

    /// `hardware.pad_force_calibration`, read and checked: the cells' equilibration as
    /// [`PadCalibration::new`] checks it, the curve as [`PadForceCalibration::new`] does.
    pub fn pad_force_calibration(&self) -> Result<Option<(PathBuf, PadForceCalibration)>, SettingsError> {
        let key = "hardware.pad_force_calibration";
        let Some(p) = &self.values().hardware.pad_force_calibration else { return Ok(None) };
        let bad = |e: String| self.layered.bad(key, format!("{}: {e}", p.display()));
        let text = std::fs::read_to_string(p).map_err(|e| bad(e.to_string()))?;
        let c: PadForceCalibration = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let cells = PadCalibration::new(c.cells.gain, c.cells.offset).map_err(|e| bad(e.to_string()))?;
        let c = PadForceCalibration::new(cells, c.curve).map_err(|e| bad(e.to_string()))?;
        Ok(Some((p.clone(), c)))
    }

    fn calibration_file<T>(
        &self,
        key: &str,
        path: &Option<PathBuf>,
        load: impl FnOnce(&Path) -> Result<T, crate::drivers::DriverError>,
    ) -> Result<Option<(PathBuf, T)>, SettingsError> {
        match path {
            None => Ok(None),
            Some(p) => match load(p) {
                Ok(c) => Ok(Some((p.clone(), c))),
                Err(e) => Err(self.layered.bad(key, e.to_string())),
            },
        }
    }

    /// The Zenoh session config: mode, endpoints, scouting (off by default), TLS when configured.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, SettingsError> {
        zenoh_config(&self.layered, &self.layered.values.zenoh)
    }

    /// The effective settings, one key per line with its source.
    pub fn render(&self) -> String {
        self.layered.render()
    }

    /// `swab-agent config check`: every conversion (key and calibration files, Zenoh config), then the
    /// rendering.
    pub fn check(&self) -> Result<String, SettingsError> {
        SettingsError::collect(
            [
                self.agent_config().err(),
                self.zenoh_config().err(),
                self.calibrations().err(),
                self.pad_force_calibration().err(),
            ]
            .into_iter()
            .flatten(),
        )?;
        Ok(format!("{}# {}\n", self.render(), self.fsr_curve_in_use()?))
    }
}

/// What `swab-agent doctor` probes: the `[hardware]` section of `settings` when given (mode `rtde`: the
/// controller's address and both serial devices with their line rate; the calibration files in any mode,
/// each read unless its flag replaces it), then the flags ([`DoctorConfig::with_overrides`]).
pub fn doctor_config(
    settings: Option<&Settings>,
    o: &DoctorOverrides,
    observe: Duration,
) -> Result<DoctorConfig, DoctorSetupError> {
    let mut cfg = DoctorConfig { observe, ..DoctorConfig::default() };
    if let Some(s) = settings {
        if let Hardware::Rtde { arm, fsr, pad } = s.hardware()? {
            (cfg.arm, cfg.force, cfg.pad) = (Some(arm), Some(fsr), Some(pad));
        }
        if o.fsr_calibration.is_none() {
            if let Some((file, c)) = s.fsr_calibration()? {
                (cfg.force_calibration_file, cfg.force_calibration) = (Some(file), Some(c));
            }
        }
        if o.pad_calibration.is_none() {
            if let Some((file, c)) = s.pad_calibration()? {
                (cfg.pad_calibration_file, cfg.pad_calibration) = (Some(file), Some(c));
            }
        }
    }
    cfg.with_overrides(o)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ed25519_dalek::SigningKey;
    use swab_common::bundle::{signing_key_file_text, verifying_key_file_text};

    fn with_key() -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bundle.pub");
        std::fs::write(&p, verifying_key_file_text(&SigningKey::from_bytes(&[7; 32]).verifying_key()))
            .unwrap();
        std::fs::write(d.path().join("cell.key"), signing_key_file_text(&SigningKey::from_bytes(&[8; 32])))
            .unwrap();
        (d, p)
    }

    fn env(key: &Path, extra: &[(&str, &str)]) -> Vec<(String, String)> {
        let mut v = vec![
            ("SWAB__AGENT__PLANT".to_string(), "p1".to_string()),
            ("SWAB__AGENT__CELL".into(), "c1".into()),
            ("SWAB__AGENT__TOOL_TYPE".into(), "sponge-std".into()),
            ("SWAB__AGENT__PINNED_KEY".into(), key.display().to_string()),
            ("SWAB__AGENT__IDENTITY_KEY".into(), key.with_file_name("cell.key").display().to_string()),
        ];
        v.extend(extra.iter().map(|(k, x)| (k.to_string(), x.to_string())));
        v
    }

    #[test]
    fn timing_defaults_are_the_fleet_links() {
        let (_d, key) = with_key();
        let s = Settings::load_from(None, env(&key, &[])).unwrap();
        let c = s.agent_config().unwrap();
        let reference = AgentConfig::new(
            "p1",
            "c1",
            "sponge-std",
            vec![],
            PathBuf::new(),
            c.pinned_key,
            c.identity.clone(),
        );
        assert_eq!(
            (
                c.status_period,
                c.outbox_retry,
                c.bundle_poll,
                c.reconcile_timeout,
                c.query_timeout,
                c.queue_capacity,
                c.stop_timeout,
                c.stop_flush,
                c.offer_recheck
            ),
            (
                reference.status_period,
                reference.outbox_retry,
                reference.bundle_poll,
                reference.reconcile_timeout,
                reference.query_timeout,
                reference.queue_capacity,
                reference.stop_timeout,
                reference.stop_flush,
                reference.offer_recheck
            )
        );
        assert_eq!(c.pinned_key, SigningKey::from_bytes(&[7; 32]).verifying_key());
        assert_eq!(c.identity.to_bytes(), [8; 32]);
        assert_eq!(s.safety_config(), SafetyConfig::default());
    }

    #[test]
    fn identity_safety_and_hardware_are_checked_naming_key_and_source() {
        let (d, key) = with_key();
        let e = Settings::load_from(None, env(&key, &[("SWAB__AGENT__CELL", "_coord")])).unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, origin: layered::Origin::Env { var }, .. }
                if key == "agent.cell" && var == "SWAB__AGENT__CELL"),
            "{e}"
        );
        let e = Settings::load_from(None, env(&key, &[("SWAB__SAFETY__MAX_FORCE_N", "-3")])).unwrap_err();
        assert!(matches!(&e, SettingsError::BadValue { key, .. } if key == "safety.max_force_n"), "{e}");
        // A real cell without its address nor its FSR curve: both named at once.
        let e = Settings::load_from(None, env(&key, &[("SWAB__HARDWARE__MODE", "rtde")])).unwrap_err();
        let missing: Vec<_> = e
            .all()
            .into_iter()
            .map(|e| match e {
                SettingsError::Missing { key, .. } => key.as_str(),
                other => panic!("expected missing settings, got {other:?}"),
            })
            .collect();
        assert_eq!(missing, ["hardware.rtde_address", "hardware.fsr_calibration"], "{e}");
        let csv = d.path().join("fsr.csv");
        std::fs::write(&csv, "adc,newtons\n0,0\n4095,20\n").unwrap();
        let e = Settings::load_from(
            None,
            env(
                &key,
                &[
                    ("SWAB__HARDWARE__MODE", "rtde"),
                    ("SWAB__HARDWARE__RTDE_ADDRESS", "robot-7"),
                    ("SWAB__HARDWARE__FSR_DEVICE", "/dev/ttyACM0"),
                    ("SWAB__HARDWARE__PAD_DEVICE", "/dev/ttyACM1"),
                    ("SWAB__HARDWARE__FSR_CALIBRATION", csv.to_str().unwrap()),
                ],
            ),
        )
        .unwrap_err();
        assert!(matches!(&e, SettingsError::BadValue { key, .. } if key == "hardware.rtde_address"), "{e}");
        let no_plant: Vec<_> =
            env(&key, &[]).into_iter().filter(|(k, _)| k != "SWAB__AGENT__PLANT").collect();
        let e = Settings::load_from(None, no_plant).unwrap_err();
        assert_eq!(
            e,
            SettingsError::Missing { key: "agent.plant".into(), env_var: "SWAB__AGENT__PLANT".into() }
        );
    }

    #[test]
    fn rtde_hardware_gives_the_drivers_configs() {
        let (d, key) = with_key();
        let csv = d.path().join("fsr.csv");
        std::fs::write(&csv, "adc,newtons\n0,0\n4095,20\n").unwrap();
        let s = Settings::load_from(
            None,
            env(
                &key,
                &[
                    ("SWAB__HARDWARE__MODE", "rtde"),
                    ("SWAB__HARDWARE__RTDE_ADDRESS", "192.0.2.10:30004"),
                    ("SWAB__HARDWARE__FSR_DEVICE", "/dev/ttyACM0"),
                    ("SWAB__HARDWARE__PAD_DEVICE", "/dev/ttyACM1"),
                    ("SWAB__HARDWARE__SERIAL_BAUD", "460800"),
                    ("SWAB__HARDWARE__FSR_CALIBRATION", csv.to_str().unwrap()),
                ],
            ),
        )
        .unwrap();
        match s.hardware().unwrap() {
            Hardware::Rtde { arm, fsr, pad } => {
                assert_eq!(arm.addr, "192.0.2.10:30004".parse().unwrap());
                assert_eq!((fsr.path.as_str(), fsr.baud), ("/dev/ttyACM0", 460800));
                assert_eq!((pad.path.as_str(), pad.baud), ("/dev/ttyACM1", 460800));
            }
            other => panic!("expected RTDE hardware, got {other:?}"),
        }
    }

    #[test]
    fn staleness_limits_are_per_device_and_the_shared_key_is_refused() {
        let (d, key) = with_key();
        let s = Settings::load_from(None, env(&key, &[])).unwrap();
        let safety = s.safety_config();
        assert_eq!(
            (
                safety.max_arm_staleness_cycles,
                safety.max_fsr_staleness_cycles,
                safety.max_pad_staleness_cycles
            ),
            (3, 3, 15)
        );
        let file = d.path().join("agent.toml");
        std::fs::write(&file, "[safety]\nmax_arm_staleness_cycles = 4\nmax_fsr_staleness_cycles = 6\n")
            .unwrap();
        let s =
            Settings::load_from(Some(&file), env(&key, &[("SWAB__SAFETY__MAX_FSR_STALENESS_CYCLES", "5")]))
                .unwrap();
        let safety = s.safety_config();
        // The file sets both; the environment overrides the FSR's.
        assert_eq!((safety.max_arm_staleness_cycles, safety.max_fsr_staleness_cycles), (4, 5));
        let e = Settings::load_from(None, env(&key, &[("SWAB__SAFETY__MAX_ARM_STALENESS_CYCLES", "0")]))
            .unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, .. } if key == "safety.max_arm_staleness_cycles"),
            "{e}"
        );
        // The former shared key is unknown now: a file written for it must say which device it means.
        std::fs::write(&file, "[safety]\nmax_staleness_cycles = 3\n").unwrap();
        let e = Settings::load_from(Some(&file), env(&key, &[])).unwrap_err();
        assert!(
            matches!(&e, SettingsError::UnknownKey { key, .. } if key.contains("max_staleness_cycles")),
            "{e}"
        );
    }

    #[test]
    fn calibration_files_are_loaded_or_refused_naming_key_and_file() {
        let (d, key) = with_key();
        let csv = d.path().join("fsr.csv");
        std::fs::write(&csv, "adc,newtons\n0,0\n1000,2\n4095,20\n").unwrap();
        let pad = d.path().join("pad.json");
        let pad_cal = PadCalibration::uniform(0.02, 30.0).unwrap();
        std::fs::write(&pad, serde_json::to_string(&pad_cal).unwrap()).unwrap();
        let file = d.path().join("agent.toml");
        std::fs::write(
            &file,
            format!("[hardware]\nfsr_calibration = {:?}\npad_calibration = {:?}\n", csv, pad),
        )
        .unwrap();
        let s = Settings::load_from(Some(&file), env(&key, &[])).unwrap();
        let c = s.calibrations().unwrap();
        let (path, fsr) = c.fsr.expect("the FSR table");
        assert_eq!(path, csv);
        assert_eq!(fsr.points().collect::<Vec<_>>(), vec![(0.0, 0.0), (1000.0, 2.0), (4095.0, 20.0)]);
        assert_eq!(c.pad, Some((pad.clone(), pad_cal)));
        s.check().expect("config check loads the calibrations");

        // A table whose force falls: refused at `calibrations()` and by `config check`, naming all.
        std::fs::write(&csv, "adc,newtons\n0,0\n1000,2\n4095,1\n").unwrap();
        let s = Settings::load_from(Some(&file), env(&key, &[])).unwrap();
        for e in [s.calibrations().unwrap_err(), s.check().unwrap_err()] {
            let SettingsError::BadValue { key, origin, detail } = &e else { panic!("{e:?}") };
            assert_eq!(key, "hardware.fsr_calibration");
            assert!(matches!(origin, layered::Origin::File { .. }), "{origin:?}");
            assert!(detail.contains("fsr.csv") && detail.contains("force decreases"), "{e}");
        }
    }

    #[test]
    fn every_numeric_setting_has_a_range_and_the_docs_list_them() {
        assert_eq!(layered::limit_gaps(&AgentSettings::default(), limits::LIMITS), Vec::<String>::new());
        let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/configuration.md"))
            .unwrap();
        let table = layered::limits_table(limits::LIMITS);
        assert!(
            doc.contains(&format!("#### `swab-agent`\n\n{table}")),
            "docs/configuration.md lacks:\n{table}"
        );
    }

    #[test]
    fn a_force_limit_past_the_characterised_span_is_refused_with_every_other_problem() {
        let (_d, key) = with_key();
        let e = Settings::load_from(None, env(&key, &[("SWAB__SAFETY__MAX_FORCE_N", "250")])).unwrap_err();
        assert!(e.to_string().contains("250 is outside its range, 1 to 25 N"), "{e}");
        let e = Settings::load_from(
            None,
            env(
                &key,
                &[
                    ("SWAB__SAFETY__MAX_FORCE_N", "250"),
                    ("SWAB__TIMINGS__STATUS_PERIOD_MS", "0"),
                    ("SWAB__HARDWARE__MODE", "ur"),
                    ("SWAB__AGENT__CELL", "_c"),
                ],
            ),
        )
        .unwrap_err();
        let keys: Vec<&str> = e.all().into_iter().filter_map(|e| e.key()).collect();
        assert_eq!(
            keys,
            ["hardware.mode", "safety.max_force_n", "timings.status_period_ms", "agent.cell"],
            "{e}"
        );
        assert!(e.to_string().contains("expected `sim` or `rtde`"), "{e}");
    }

    #[test]
    fn the_fsr_curve_in_use_and_its_source_are_named_and_a_real_cell_needs_one() {
        let (d, key) = with_key();
        let s = Settings::load_from(None, env(&key, &[])).unwrap();
        assert!(s.fsr_curve_in_use().unwrap().contains("the bundle's"), "the simulated cell without a file");
        let csv = d.path().join("fsr.csv");
        std::fs::write(&csv, "adc,newtons\n0,0\n1000,2\n4095,20\n").unwrap();
        let var = ("SWAB__HARDWARE__FSR_CALIBRATION", csv.to_str().unwrap());
        let s = Settings::load_from(None, env(&key, &[var])).unwrap();
        let line = s.fsr_curve_in_use().unwrap();
        assert!(
            line.contains(csv.to_str().unwrap())
                && line.contains("3-point table")
                && line.contains("environment variable SWAB__HARDWARE__FSR_CALIBRATION"),
            "{line}"
        );
        assert!(s.check().unwrap().ends_with(&format!("# {line}\n")), "config check prints it");
        let rtde = [
            ("SWAB__HARDWARE__MODE", "rtde"),
            ("SWAB__HARDWARE__RTDE_ADDRESS", "192.0.2.10:30004"),
            ("SWAB__HARDWARE__FSR_DEVICE", "/dev/ttyACM0"),
            ("SWAB__HARDWARE__PAD_DEVICE", "/dev/ttyACM1"),
        ];
        let e = Settings::load_from(None, env(&key, &rtde)).unwrap_err();
        assert_eq!(e.key(), Some("hardware.fsr_calibration"), "{e}");
        let mut with_file = rtde.to_vec();
        with_file.push(var);
        Settings::load_from(None, env(&key, &with_file)).expect("a real cell with its characterisation");
    }

    #[test]
    fn a_bad_pinned_key_file_is_named() {
        let (d, _) = with_key();
        let bad = d.path().join("bad.pub");
        std::fs::write(&bad, "abcd\n").unwrap();
        let s = Settings::load_from(None, env(&bad, &[])).unwrap();
        let e = s.agent_config().unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, detail, .. }
            if key == "agent.pinned_key" && detail.contains("2 bytes")),
            "{e}"
        );
    }
}
