//! Settings of `swab-coordinator` and `swabctl`: built-in defaults, then a TOML file (`--config PATH`, else
//! `/etc/swabfleet/<binary>.toml`), then `SWAB__SECTION__KEY` environment variables (layering in
//! [`swab_common::settings`]).
//!
//! Coordinator sections: `[coordinator]` (store, key files), `[zenoh]`, `[timings]`, `[canary]` (how a new
//! bundle reaches the fleet) and `[log]`; `swabctl` has `[zenoh]`, `[ctl]` and `[log]`. Unknown keys and bad
//! values are refused naming the key and its source. `deploy/config/` has complete examples.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use swab_common::bundle::{parse_signing_key, parse_verifying_key};
use swab_common::settings::{self as layered, Layered, LogSettings, Override, SettingsError, ZenohSettings};

use crate::CoordinatorConfig;

/// `/etc/swabfleet/swab-coordinator.toml`.
pub const COORDINATOR_BINARY: &str = "swab-coordinator";
/// `/etc/swabfleet/swabctl.toml`.
pub const CTL_BINARY: &str = "swabctl";

/// `[coordinator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StoreSection {
    /// SQLite store (created if absent).
    pub db: PathBuf,
    /// Hex ed25519 signing key: re-signs bundles on rollback (rollback is refused without it).
    pub signing_key: Option<PathBuf>,
    /// Hex ed25519 public key: published bundles must carry its signature.
    pub publish_key: Option<PathBuf>,
}

impl Default for StoreSection {
    fn default() -> Self {
        StoreSection { db: PathBuf::from("swabfleet.db"), signing_key: None, publish_key: None }
    }
}

/// `[timings]`, milliseconds. Defaults are [`CoordinatorConfig::default`]'s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoordTimings {
    pub dispatch_period_ms: u64,
    pub offer_timeout_ms: u64,
    pub liveness_grace_ms: u64,
}

impl Default for CoordTimings {
    fn default() -> Self {
        CoordTimings { dispatch_period_ms: 250, offer_timeout_ms: 2000, liveness_grace_ms: 2000 }
    }
}

/// `[canary]`: a newly promoted bundle goes to a few cells of its tool type first; it reaches the rest
/// only after those cells completed enough swabs with it, and is rolled back when too many fail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CanaryPolicy {
    /// Off: a promoted bundle is announced to every cell at once.
    pub enabled: bool,
    /// Share of a tool type's live cells that get the bundle first, in (0, 1].
    pub fraction: f64,
    /// At least this many canary cells (fewer only when the fleet is smaller).
    pub min_cells: usize,
    /// Complete swabs the canary cells must report with the bundle before it goes fleet-wide.
    pub min_swabs: u32,
    /// Share of incomplete or faulted swabs on the canary cells that rolls the bundle back, in [0, 1).
    pub max_failure_ratio: f64,
    /// Longest the canary stage may last before the bundle is rolled back, seconds.
    pub max_duration_s: u64,
}

impl Default for CanaryPolicy {
    fn default() -> Self {
        CanaryPolicy {
            enabled: true,
            fraction: 0.1,
            min_cells: 1,
            min_swabs: 10,
            max_failure_ratio: 0.2,
            max_duration_s: 3600,
        }
    }
}

impl CanaryPolicy {
    /// How many of `fleet` cells are canaries: `max(min_cells, ceil(fraction * fleet))`, at most `fleet`;
    /// all of them when the canary stage is off.
    pub fn canary_cells(&self, fleet: usize) -> usize {
        if !self.enabled {
            return fleet;
        }
        let share = (self.fraction * fleet as f64).ceil() as usize;
        share.max(self.min_cells).min(fleet)
    }

    /// The canary stage's verdict after `complete` good and `failed` bad swabs on canary cells.
    pub fn verdict(&self, complete: u32, failed: u32) -> CanaryVerdict {
        let total = complete + failed;
        if total > 0 && failed as f64 / total as f64 > self.max_failure_ratio {
            return CanaryVerdict::RollBack;
        }
        if complete >= self.min_swabs {
            CanaryVerdict::Widen
        } else {
            CanaryVerdict::Wait
        }
    }

    fn check(&self) -> Result<(), (&'static str, String)> {
        if !(self.fraction.is_finite() && self.fraction > 0.0 && self.fraction <= 1.0) {
            return Err(("canary.fraction", format!("must be in (0, 1], got {}", self.fraction)));
        }
        if !(self.max_failure_ratio.is_finite() && (0.0..1.0).contains(&self.max_failure_ratio)) {
            return Err((
                "canary.max_failure_ratio",
                format!("must be in [0, 1), got {}", self.max_failure_ratio),
            ));
        }
        if self.min_cells == 0 {
            return Err(("canary.min_cells", "must be at least 1".into()));
        }
        if self.min_swabs == 0 {
            return Err(("canary.min_swabs", "must be at least 1".into()));
        }
        if self.max_duration_s == 0 {
            return Err(("canary.max_duration_s", "must be at least 1 s".into()));
        }
        Ok(())
    }
}

/// What the canary stage says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CanaryVerdict {
    /// Not enough swabs yet.
    Wait,
    /// Enough good swabs: announce the bundle to the whole fleet.
    Widen,
    /// Too many failures: roll back to the previous bundle.
    RollBack,
}

/// The settings tree of `swab-coordinator`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoordinatorSettings {
    pub coordinator: StoreSection,
    pub zenoh: ZenohSettings,
    pub timings: CoordTimings,
    pub canary: CanaryPolicy,
    pub log: LogSettings,
}

impl Default for CoordinatorSettings {
    fn default() -> Self {
        CoordinatorSettings {
            coordinator: StoreSection::default(),
            // The binary's historical default: a peer listening on loopback.
            zenoh: ZenohSettings { listen: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() },
            timings: CoordTimings::default(),
            canary: CanaryPolicy::default(),
            log: LogSettings::default(),
        }
    }
}

/// `[ctl]` of `swabctl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CtlSection {
    /// How long `swabctl` waits for the coordinator's reply, milliseconds.
    pub timeout_ms: u64,
}

impl Default for CtlSection {
    fn default() -> Self {
        CtlSection { timeout_ms: 3000 }
    }
}

/// The settings tree of `swabctl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CtlSettings {
    pub zenoh: ZenohSettings,
    pub ctl: CtlSection,
    pub log: LogSettings,
}

impl Default for CtlSettings {
    fn default() -> Self {
        CtlSettings {
            zenoh: ZenohSettings { connect: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() },
            ctl: CtlSection::default(),
            log: LogSettings { level: "warn".into(), ..Default::default() },
        }
    }
}

/// Loaded and checked settings of `swab-coordinator`.
#[derive(Debug, Clone)]
pub struct Settings {
    layered: Layered<CoordinatorSettings>,
}

fn read_key<T, E: std::fmt::Display>(
    l: &Layered<impl Serialize + serde::de::DeserializeOwned + Default>,
    key: &str,
    path: &Path,
    parse: impl Fn(&str) -> Result<T, E>,
) -> Result<T, SettingsError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| l.bad(key, format!("cannot read {}: {e}", path.display())))?;
    parse(&text).map_err(|e| l.bad(key, format!("{}: {e}", path.display())))
}

impl Settings {
    /// The process's settings: `--config` (`explicit`) or `/etc/swabfleet/swab-coordinator.toml`, then
    /// `SWAB__*`.
    pub fn load(explicit: Option<&Path>) -> Result<Self, SettingsError> {
        Self::load_with(explicit, Vec::new())
    }

    /// [`Settings::load`], then the binary's command-line flags over everything.
    pub fn load_with(explicit: Option<&Path>, overrides: Vec<Override>) -> Result<Self, SettingsError> {
        let file = layered::config_file(COORDINATOR_BINARY, explicit)?;
        Self::load_from_with(file.as_deref(), layered::process_env()?, overrides)
    }

    /// Defaults, then `file`, then the `SWAB__*` entries of `env`; checked.
    pub fn load_from(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, SettingsError> {
        Self::load_from_with(file, env, Vec::new())
    }

    /// [`Settings::load_from`], then `overrides` (command-line flags).
    pub fn load_from_with(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: Vec<Override>,
    ) -> Result<Self, SettingsError> {
        let layered = Layered::<CoordinatorSettings>::load_with(file, env, overrides)?;
        let v = &layered.values;
        for (key, ms) in [
            ("timings.dispatch_period_ms", v.timings.dispatch_period_ms),
            ("timings.offer_timeout_ms", v.timings.offer_timeout_ms),
            ("timings.liveness_grace_ms", v.timings.liveness_grace_ms),
        ] {
            if ms == 0 {
                return Err(layered.bad(key, "must be at least 1 ms"));
            }
        }
        if v.coordinator.db.as_os_str().is_empty() {
            return Err(layered.missing("coordinator.db"));
        }
        v.canary.check().map_err(|(key, detail)| layered.bad(key, detail))?;
        v.zenoh.entries().map_err(|e| layered.bad(e.key, e.detail))?;
        Ok(Settings { layered })
    }

    pub fn values(&self) -> &CoordinatorSettings {
        &self.layered.values
    }

    pub fn origin(&self, key: &str) -> layered::Origin {
        self.layered.origin(key)
    }

    /// The SQLite store's path.
    pub fn store_path(&self) -> &Path {
        &self.layered.values.coordinator.db
    }

    /// Timings and keys for [`crate::run`]; reads and parses the key files.
    pub fn coordinator_config(&self) -> Result<CoordinatorConfig, SettingsError> {
        let v = &self.layered.values;
        let mut c = CoordinatorConfig {
            dispatch_period: Duration::from_millis(v.timings.dispatch_period_ms),
            offer_timeout: Duration::from_millis(v.timings.offer_timeout_ms),
            liveness_grace: Duration::from_millis(v.timings.liveness_grace_ms),
            ..Default::default()
        };
        if let Some(p) = &v.coordinator.signing_key {
            c.signing_key = Some(read_key(&self.layered, "coordinator.signing_key", p, parse_signing_key)?);
        }
        if let Some(p) = &v.coordinator.publish_key {
            c.publish_key = Some(read_key(&self.layered, "coordinator.publish_key", p, parse_verifying_key)?);
        }
        Ok(c)
    }

    /// The canary rollout policy (checked at load).
    pub fn canary(&self) -> CanaryPolicy {
        self.layered.values.canary.clone()
    }

    /// The Zenoh session config: mode, endpoints, scouting (off by default), TLS when configured.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, SettingsError> {
        zenoh_config(&self.layered, &self.layered.values.zenoh)
    }

    pub fn render(&self) -> String {
        self.layered.render()
    }

    /// `swabctl config check` / `swab-coordinator config check`: every conversion, then the rendering.
    pub fn check(&self) -> Result<String, SettingsError> {
        self.coordinator_config()?;
        self.zenoh_config()?;
        Ok(self.render())
    }
}

/// Loaded and checked settings of `swabctl`.
#[derive(Debug, Clone)]
pub struct SwabctlSettings {
    layered: Layered<CtlSettings>,
}

impl SwabctlSettings {
    pub fn load(explicit: Option<&Path>) -> Result<Self, SettingsError> {
        Self::load_with(explicit, Vec::new())
    }

    /// [`SwabctlSettings::load`], then the command-line flags over everything.
    pub fn load_with(explicit: Option<&Path>, overrides: Vec<Override>) -> Result<Self, SettingsError> {
        let file = layered::config_file(CTL_BINARY, explicit)?;
        Self::load_from_with(file.as_deref(), layered::process_env()?, overrides)
    }

    pub fn load_from(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, SettingsError> {
        Self::load_from_with(file, env, Vec::new())
    }

    pub fn load_from_with(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: Vec<Override>,
    ) -> Result<Self, SettingsError> {
        let layered = Layered::<CtlSettings>::load_with(file, env, overrides)?;
        if layered.values.ctl.timeout_ms == 0 {
            return Err(layered.bad("ctl.timeout_ms", "must be at least 1 ms"));
        }
        layered.values.zenoh.entries().map_err(|e| layered.bad(e.key, e.detail))?;
        Ok(SwabctlSettings { layered })
    }

    pub fn values(&self) -> &CtlSettings {
        &self.layered.values
    }

    pub fn timeout(&self) -> Duration {
        Duration::from_millis(self.layered.values.ctl.timeout_ms)
    }

    pub fn zenoh_config(&self) -> Result<zenoh::Config, SettingsError> {
        zenoh_config(&self.layered, &self.layered.values.zenoh)
    }

    pub fn render(&self) -> String {
        self.layered.render()
    }

    pub fn check(&self) -> Result<String, SettingsError> {
        self.zenoh_config()?;
        Ok(self.render())
    }
}

/// Builds a `zenoh::Config` from a `[zenoh]` section; zenoh's own refusal names the setting and source.
pub fn zenoh_config<T: Serialize + serde::de::DeserializeOwned + Default>(
    l: &Layered<T>,
    z: &ZenohSettings,
) -> Result<zenoh::Config, SettingsError> {
    let mut c = zenoh::Config::default();
    for e in z.entries().map_err(|e| l.bad(e.key, e.detail))? {
        c.insert_json5(e.path, &e.json5)
            .map_err(|err| l.bad(e.setting, format!("zenoh refuses {} = {}: {err}", e.path, e.json5)))?;
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ed25519_dalek::SigningKey;
    use swab_common::bundle::signing_key_file_text;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn defaults_are_the_library_defaults_and_keys_are_read() {
        let d = tempfile::tempdir().unwrap();
        let key = d.path().join("bundle.key");
        std::fs::write(&key, signing_key_file_text(&SigningKey::from_bytes(&[9; 32]))).unwrap();
        let s = Settings::load_from(None, env(&[("SWAB__COORDINATOR__SIGNING_KEY", key.to_str().unwrap())]))
            .unwrap();
        let c = s.coordinator_config().unwrap();
        let r = CoordinatorConfig::default();
        assert_eq!(
            (c.dispatch_period, c.offer_timeout, c.liveness_grace),
            (r.dispatch_period, r.offer_timeout, r.liveness_grace)
        );
        assert_eq!(c.signing_key.unwrap().to_bytes(), [9; 32]);
        assert!(c.publish_key.is_none());
        assert_eq!(s.store_path(), Path::new("swabfleet.db"));
    }

    #[test]
    fn canary_policy_is_checked_and_sizes_the_first_wave() {
        let e = Settings::load_from(None, env(&[("SWAB__CANARY__FRACTION", "1.5")])).unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, origin: layered::Origin::Env { .. }, .. }
            if key == "canary.fraction"),
            "{e}"
        );
        let p = CanaryPolicy::default();
        // 10 % of 25 cells is 2.5 -> 3; never fewer than min_cells, never more than the fleet.
        assert_eq!((p.canary_cells(25), p.canary_cells(3), p.canary_cells(0)), (3, 1, 0));
        let off = CanaryPolicy { enabled: false, ..p.clone() };
        assert_eq!(off.canary_cells(25), 25);
        assert_eq!(p.verdict(4, 0), CanaryVerdict::Wait);
        assert_eq!(p.verdict(10, 2), CanaryVerdict::Widen, "2/12 = 0.17 <= 0.2");
        assert_eq!(p.verdict(8, 3), CanaryVerdict::RollBack, "3/11 = 0.27 > 0.2");
    }

    #[test]
    fn a_key_file_that_is_not_a_key_is_named() {
        let d = tempfile::tempdir().unwrap();
        let key = d.path().join("pub.hex");
        std::fs::write(&key, "not hex\n").unwrap();
        let s = Settings::load_from(None, env(&[("SWAB__COORDINATOR__PUBLISH_KEY", key.to_str().unwrap())]))
            .unwrap();
        let e = s.coordinator_config().unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, origin: layered::Origin::Env { var }, .. }
            if key == "coordinator.publish_key" && var == "SWAB__COORDINATOR__PUBLISH_KEY"),
            "{e}"
        );
    }
}
