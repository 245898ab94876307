//! Settings of `swab-coordinator` and `swabctl`: built-in defaults, then a TOML file (`--config PATH`, else
//! `/etc/swabfleet/<binary>.toml`), then `SWAB__SECTION__KEY` environment variables (layering in
//! [`swab_host::settings`], one loader for both).
//!
//! Coordinator sections: `[coordinator]` (store, key files), `[zenoh]`, `[timings]`, `[learning]` (fleet
//! learning and canary rollout) and `[log]`; `swabctl` has `[zenoh]`, `[ctl]` and `[log]`. Unknown keys and bad
//! values are refused naming the key and its source. `deploy/config/` has complete examples.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use swab_common::bundle::{parse_signing_key, parse_verifying_key};
use swab_host::settings::{
    zenoh_config, BinarySettings, Layered, Limit, LogSettings, SettingsError, ZenohSettings,
};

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
    pub offer_expiry_ms: u64,
    pub stuck_after_ms: u64,
}

impl Default for CoordTimings {
    fn default() -> Self {
        CoordTimings {
            dispatch_period_ms: 250,
            offer_timeout_ms: 2000,
            liveness_grace_ms: 2000,
            offer_expiry_ms: 30_000,
            stuck_after_ms: 30 * 60 * 1000,
        }
    }
}

/// `[dispatch]`: what a sampling round may ask of the cells ([`crate::DispatchLimits`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DispatchSection {
    /// Contact force range a round may ask for, N (the safety envelope faults at 25 N).
    pub min_target_force_n: f64,
    pub max_target_force_n: f64,
    /// Sites in one round.
    pub max_round_tasks: usize,
}

impl Default for DispatchSection {
    fn default() -> Self {
        let d = crate::DispatchLimits::default();
        DispatchSection {
            min_target_force_n: d.min_target_force_n,
            max_target_force_n: d.max_target_force_n,
            max_round_tasks: d.max_round_tasks,
        }
    }
}

/// `[api]`: the per-peer rate limit on the coordinator's API ([`crate::ratelimit`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApiSection {
    /// Sustained queries per second one peer (one sealing key; every unsealed peer together) may make.
    pub rate_per_s: f64,
    /// Queries one peer may make at once after a quiet spell.
    pub burst: f64,
}

impl Default for ApiSection {
    fn default() -> Self {
        let r = crate::ratelimit::RateLimit::default();
        ApiSection { rate_per_s: r.per_s, burst: r.burst }
    }
}

/// The safety envelope's default force fault limit, N: no round may ask for it or more.
const ENVELOPE_FORCE_LIMIT_N: f64 = 25.0;

/// What is wrong with a plant's site list in `[sites]`, if anything: the plant's or a site's id, no site,
/// a site listed twice.
fn sites_problem(plant: &str, sites: &[String]) -> Result<(), String> {
    swab_common::proto::validate_id("plant", plant).map_err(|e| e.to_string())?;
    if sites.is_empty() {
        return Err("lists no site: list the plant's sites or leave the plant out".into());
    }
    let mut seen = std::collections::BTreeSet::new();
    for (i, s) in sites.iter().enumerate() {
        swab_common::proto::validate_id("site", s).map_err(|e| format!("[{i}]: {e}"))?;
        if !seen.insert(s) {
            return Err(format!("[{i}]: site {s} is listed twice"));
        }
    }
    Ok(())
}

/// The range of every numeric setting of `swab-coordinator`, checked at load (`docs/configuration.md`
/// lists them). Timings: a dispatch period of at least 10 ms (the store is written each one) and timeouts
/// within the Zenoh lease's order (10 s) where they wait for a cell; forces below the envelope's 25 N.
/// `[api]`: below 0.1/s an operator waits 10 s per command after a burst; above 10,000/s the limit no
/// longer protects a coordinator that answers a few thousand queries a second.
const COORDINATOR_LIMITS: &[Limit] = &[
    Limit::new("timings.dispatch_period_ms", 10.0, 60_000.0, "ms"),
    Limit::new("timings.offer_timeout_ms", 100.0, 60_000.0, "ms"),
    Limit::new("timings.liveness_grace_ms", 100.0, 60_000.0, "ms"),
    Limit::new("timings.offer_expiry_ms", 1_000.0, 3_600_000.0, "ms"),
    Limit::new("timings.stuck_after_ms", 1_000.0, 86_400_000.0, "ms"),
    Limit::new("learning.refit_after_samples", 1.0, 1e9, "transitions"),
    Limit::new("learning.min_region_samples", 1.0, 1e8, "transitions"),
    Limit::new("learning.refit_prior_weight", 0.0, 1e3, "weight"),
    Limit::new("learning.held_out_every", 2.0, 1_000.0, "swabs"),
    Limit::new("learning.canary_results", 1.0, 1_000.0, "swabs"),
    Limit::new("learning.regression_tolerance", 0.0, 1.0, "fraction"),
    Limit::new("learning.baseline_results", 1.0, 10_000.0, "results"),
    Limit::new("learning.bundle_lifetime_days", 1.0, 365.0, "days"),
    Limit::new("dispatch.min_target_force_n", 0.5, 24.0, "N"),
    Limit::new("dispatch.max_target_force_n", 0.5, 24.0, "N"),
    Limit::new("dispatch.max_round_tasks", 1.0, 100_000.0, "tasks"),
    Limit::new("api.rate_per_s", 0.1, 10_000.0, "queries/s"),
    Limit::new("api.burst", 1.0, 100_000.0, "queries"),
];

/// The range of every numeric setting of `swabctl`.
const CTL_LIMITS: &[Limit] = &[Limit::new("ctl.timeout_ms", 100.0, 600_000.0, "ms")];

/// `[learning]`: fleet learning and canary rollout ([`crate::learning`]): when the cells' pooled statistics
/// have grown enough, refit, sign, send to one canary cell, and promote or roll back from its swabs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearningSection {
    /// Off: statistics are not merged and no refit is made (bundles change only by hand).
    pub enabled: bool,
    /// New training transitions (500 Hz control cycles in contact) between refits.
    pub refit_after_samples: u64,
    /// A region is refitted only with at least this many pooled transitions.
    pub min_region_samples: u64,
    /// How strongly a refit is held to the current model (standardised ridge weight, 0 = free fit): regressor
    /// directions the swabs excite less than this keep their current values.
    pub refit_prior_weight: f64,
    /// One swab in this many goes to the held-out pool that gates each region's refit.
    pub held_out_every: u64,
    /// Complete canary swabs before the decision.
    pub canary_results: usize,
    /// Promote when the canary's mean force RMSE is at most the fleet's x (1 + this).
    pub regression_tolerance: f64,
    /// How many of the fleet's recent results make the baseline.
    pub baseline_results: usize,
    /// Lifetime of a refitted bundle, days.
    pub bundle_lifetime_days: u32,
}

impl Default for LearningSection {
    fn default() -> Self {
        let l = crate::learning::LearningConfig::default();
        LearningSection {
            enabled: l.enabled,
            refit_after_samples: l.refit_after_samples,
            min_region_samples: l.refit.min_region_samples,
            refit_prior_weight: l.refit.prior_weight,
            held_out_every: l.held_out_every,
            canary_results: l.canary_results,
            regression_tolerance: l.regression_tolerance,
            baseline_results: l.baseline_results,
            bundle_lifetime_days: (l.bundle_lifetime_s / 86_400) as u32,
        }
    }
}

impl LearningSection {
    fn check(&self) -> Result<(), (&'static str, String)> {
        let at_least_one = [
            ("learning.refit_after_samples", self.refit_after_samples),
            ("learning.min_region_samples", self.min_region_samples),
            ("learning.held_out_every", self.held_out_every),
            ("learning.canary_results", self.canary_results as u64),
            ("learning.baseline_results", self.baseline_results as u64),
            ("learning.bundle_lifetime_days", u64::from(self.bundle_lifetime_days)),
        ];
        if let Some((key, _)) = at_least_one.iter().find(|(_, v)| *v == 0) {
            return Err((key, "must be at least 1".into()));
        }
        if self.held_out_every < 2 {
            return Err(("learning.held_out_every", "must be at least 2 (one swab in N is held out)".into()));
        }
        if !(self.refit_prior_weight.is_finite() && self.refit_prior_weight >= 0.0) {
            return Err((
                "learning.refit_prior_weight",
                format!("must be finite and >= 0, got {}", self.refit_prior_weight),
            ));
        }
        if !(self.regression_tolerance.is_finite() && self.regression_tolerance >= 0.0) {
            return Err((
                "learning.regression_tolerance",
                format!("must be a finite fraction >= 0, got {}", self.regression_tolerance),
            ));
        }
        Ok(())
    }

    /// The [`crate::learning::LearningConfig`] these settings describe.
    pub fn config(&self) -> crate::learning::LearningConfig {
        let d = crate::learning::LearningConfig::default();
        crate::learning::LearningConfig {
            enabled: self.enabled,
            refit_after_samples: self.refit_after_samples,
            refit: swab_common::region_stats::RefitOptions {
                min_region_samples: self.min_region_samples,
                prior_weight: self.refit_prior_weight,
                ..d.refit
            },
            held_out_every: self.held_out_every,
            canary_results: self.canary_results,
            regression_tolerance: self.regression_tolerance,
            baseline_results: self.baseline_results,
            bundle_lifetime_s: i64::from(self.bundle_lifetime_days) * 86_400,
            ..d
        }
    }
}

/// `[http]`: the plant manager's dashboard (off unless `listen` is set).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSection {
    /// Address the dashboard listens on, e.g. `127.0.0.1:8080` (`--http`); unset: no dashboard.
    pub listen: Option<String>,
    /// Allow a non-loopback `listen` (the dashboard speaks plain HTTP: put it behind a TLS reverse proxy).
    pub allow_remote: bool,
    /// Operators who may log in: enrolled operator name = hex SHA-256 of their token
    /// (`swab-coordinator operators token NAME` makes one).
    pub operator_tokens: std::collections::BTreeMap<String, String>,
}

/// The settings tree of `swab-coordinator`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoordinatorSettings {
    pub coordinator: StoreSection,
    pub zenoh: ZenohSettings,
    pub timings: CoordTimings,
    pub learning: LearningSection,
    pub dispatch: DispatchSection,
    pub api: ApiSection,
    /// The site map of each plant: `plant = ["site", ...]`. When any plant is listed, a round may name only
    /// listed plants and their listed sites; empty, any site a dispatch names is taken.
    pub sites: std::collections::BTreeMap<String, Vec<String>>,
    pub http: HttpSection,
    pub log: LogSettings,
}

impl Default for CoordinatorSettings {
    fn default() -> Self {
        CoordinatorSettings {
            coordinator: StoreSection::default(),
            // The binary's historical default: a peer listening on loopback.
            zenoh: ZenohSettings { listen: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() },
            timings: CoordTimings::default(),
            learning: LearningSection::default(),
            dispatch: DispatchSection::default(),
            api: ApiSection::default(),
            sites: Default::default(),
            http: HttpSection::default(),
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
    /// The operator's ed25519 secret key (hex, `swabctl keygen`): seals the commands that change the fleet
    /// (dispatch, retry, bundles). Reads (status, results, reports) need none.
    pub operator_key: Option<PathBuf>,
}

impl Default for CtlSection {
    fn default() -> Self {
        CtlSection { timeout_ms: 3000, operator_key: None }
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

impl BinarySettings for Settings {
    type Values = CoordinatorSettings;
    const BINARY: &'static str = COORDINATOR_BINARY;
    const LIMITS: &'static [Limit] = COORDINATOR_LIMITS;
    fn layered(&self) -> &Layered<CoordinatorSettings> {
        &self.layered
    }
    fn from_layered(layered: Layered<CoordinatorSettings>) -> Result<Self, SettingsError> {
        let v = &layered.values;
        let mut errors = Vec::new();
        let d = &v.dispatch;
        if !(d.max_target_force_n >= d.min_target_force_n && d.max_target_force_n < ENVELOPE_FORCE_LIMIT_N) {
            errors.push(layered.bad(
                "dispatch.max_target_force_n",
                format!(
                    "must be at least dispatch.min_target_force_n ({} N) and below the safety envelope's \
                     {ENVELOPE_FORCE_LIMIT_N} N fault limit",
                    d.min_target_force_n
                ),
            ));
        }
        for (plant, sites) in &v.sites {
            let key = format!("sites.{plant}");
            if let Err(e) = sites_problem(plant, sites) {
                errors.push(layered.bad(&key, e));
            }
        }
        if v.coordinator.db.as_os_str().is_empty() {
            errors.push(layered.missing("coordinator.db"));
        }
        errors.extend(v.learning.check().err().map(|(key, detail)| layered.bad(key, detail)));
        errors.extend(v.zenoh.entries().err().map(|e| layered.bad(e.key, e.detail)));
        SettingsError::collect(errors)?;
        Ok(Settings { layered })
    }
}

impl Settings {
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
            offer_expiry: Duration::from_millis(v.timings.offer_expiry_ms),
            stuck_after: Duration::from_millis(v.timings.stuck_after_ms),
            learning: v.learning.config(),
            dispatch: crate::DispatchLimits {
                min_target_force_n: v.dispatch.min_target_force_n,
                max_target_force_n: v.dispatch.max_target_force_n,
                max_round_tasks: v.dispatch.max_round_tasks,
            },
            api_rate: crate::ratelimit::RateLimit { per_s: v.api.rate_per_s, burst: v.api.burst },
            sites: crate::SiteRegistry::new(
                v.sites.iter().map(|(p, s)| (p.clone(), s.iter().cloned().collect())).collect(),
            ),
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

    /// The dashboard of `[http]`, bound, or `None` when `http.listen` is unset.
    pub fn dashboard(&self) -> Result<Option<crate::web::Dashboard>, SettingsError> {
        let l = &self.layered;
        let h = &l.values.http;
        let Some(listen) = &h.listen else { return Ok(None) };
        let addr: std::net::SocketAddr = listen
            .parse()
            .map_err(|e| l.bad("http.listen", format!("{listen:?} is not an IP:port address: {e}")))?;
        let mut operators = Vec::new();
        for (name, digest) in &h.operator_tokens {
            let key = format!("http.operator_tokens.{name}");
            swab_common::proto::validate_id("operator", name).map_err(|e| l.bad(&key, e.to_string()))?;
            let mut sha256 = [0u8; 32];
            hex::decode_to_slice(digest.trim(), &mut sha256)
                .map_err(|e| l.bad(&key, format!("must be the token's SHA-256 as 64 hex digits: {e}")))?;
            operators.push(crate::web::OperatorToken { operator: name.clone(), sha256 });
        }
        crate::web::Dashboard::bind(addr, h.allow_remote, operators)
            .map(Some)
            .map_err(|e| l.bad("http.listen", e.to_string()))
    }

    /// Fleet learning and canary rollout (checked at load).
    pub fn learning(&self) -> crate::learning::LearningConfig {
        self.layered.values.learning.config()
    }

    /// The Zenoh session config: mode, endpoints, scouting (off by default), TLS when configured.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, SettingsError> {
        zenoh_config(&self.layered, &self.layered.values.zenoh)
    }

    /// `swabctl config check` / `swab-coordinator config check`: every conversion, then the rendering.
    pub fn check(&self) -> Result<String, SettingsError> {
        SettingsError::collect(
            [self.coordinator_config().err(), self.zenoh_config().err()].into_iter().flatten(),
        )?;
        Ok(self.render())
    }
}

/// Loaded and checked settings of `swabctl`.
#[derive(Debug, Clone)]
pub struct SwabctlSettings {
    layered: Layered<CtlSettings>,
}

impl BinarySettings for SwabctlSettings {
    type Values = CtlSettings;
    const BINARY: &'static str = CTL_BINARY;
    const LIMITS: &'static [Limit] = CTL_LIMITS;
    fn layered(&self) -> &Layered<CtlSettings> {
        &self.layered
    }
    fn from_layered(layered: Layered<CtlSettings>) -> Result<Self, SettingsError> {
        layered.values.zenoh.entries().map_err(|e| layered.bad(e.key, e.detail))?;
        Ok(SwabctlSettings { layered })
    }
}

impl SwabctlSettings {
    pub fn timeout(&self) -> Duration {
        Duration::from_millis(self.layered.values.ctl.timeout_ms)
    }

    /// The operator's key, when `ctl.operator_key` names one; read and parsed.
    pub fn operator_key(&self) -> Result<Option<ed25519_dalek::SigningKey>, SettingsError> {
        self.layered
            .values
            .ctl
            .operator_key
            .as_ref()
            .map(|p| read_key(&self.layered, "ctl.operator_key", p, parse_signing_key))
            .transpose()
    }

    pub fn zenoh_config(&self) -> Result<zenoh::Config, SettingsError> {
        zenoh_config(&self.layered, &self.layered.values.zenoh)
    }

    pub fn render(&self) -> String {
        self.layered.render()
    }

    pub fn check(&self) -> Result<String, SettingsError> {
        SettingsError::collect([self.zenoh_config().err(), self.operator_key().err()].into_iter().flatten())?;
        Ok(self.render())
    }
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
            (c.dispatch_period, c.offer_timeout, c.liveness_grace, c.offer_expiry, c.stuck_after),
            (r.dispatch_period, r.offer_timeout, r.liveness_grace, r.offer_expiry, r.stuck_after)
        );
        assert_eq!(c.signing_key.unwrap().to_bytes(), [9; 32]);
        assert!(c.publish_key.is_none());
        assert_eq!(s.store_path(), Path::new("swabfleet.db"));
    }

    #[test]
    fn the_api_rate_limit_is_a_bounded_setting_that_reaches_the_coordinator() {
        for (var, value, key) in [
            ("SWAB__API__RATE_PER_S", "0", "api.rate_per_s"),
            ("SWAB__API__RATE_PER_S", "nan", "api.rate_per_s"),
            ("SWAB__API__RATE_PER_S", "20000", "api.rate_per_s"),
            ("SWAB__API__BURST", "0.5", "api.burst"),
            ("SWAB__API__BURST", "1e9", "api.burst"),
        ] {
            let e = Settings::load_from(None, env(&[(var, value)])).unwrap_err();
            assert!(matches!(&e, SettingsError::BadValue { key: k, .. } if k == key), "{var}={value}: {e}");
        }
        let s = Settings::load_from(None, env(&[("SWAB__API__RATE_PER_S", "5"), ("SWAB__API__BURST", "12")]))
            .unwrap();
        let c = s.coordinator_config().unwrap();
        assert_eq!(c.api_rate, crate::ratelimit::RateLimit { per_s: 5.0, burst: 12.0 });
        let d = Settings::load_from(None, env(&[])).unwrap().coordinator_config().unwrap();
        assert_eq!(d.api_rate, crate::ratelimit::RateLimit::default());
    }

    #[test]
    fn the_site_map_is_checked_at_load_and_reaches_the_coordinator() {
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("c.toml");
        let load = |text: &str| {
            std::fs::write(&file, text).unwrap();
            Settings::load_from(Some(&file), env(&[]))
        };
        for (text, key) in [
            ("[sites]\np1 = []\n", "sites.p1"),
            ("[sites]\np1 = [\"a\", \"a\"]\n", "sites.p1"),
            ("[sites]\np1 = [\"a b\"]\n", "sites.p1"),
        ] {
            let e = load(text).unwrap_err();
            assert!(matches!(&e, SettingsError::BadValue { key: k, .. } if k == key), "{text}: {e}");
        }
        let c = load("[sites]\np1 = [\"drain-1\", \"belt-2\"]\n").unwrap().coordinator_config().unwrap();
        assert!(c.sites.is_configured());
        assert_eq!(c.sites.refusal("p1", "belt-2"), None);
        assert!(c.sites.refusal("p1", "belt-3").is_some_and(|w| w.contains("belt-3")));
        assert!(!Settings::load_from(None, env(&[]))
            .unwrap()
            .coordinator_config()
            .unwrap()
            .sites
            .is_configured());
    }

    #[test]
    fn dispatch_limits_are_bounded_by_the_safety_envelope_and_reach_the_coordinator() {
        for (var, value, key) in [
            ("SWAB__DISPATCH__MAX_TARGET_FORCE_N", "250", "dispatch.max_target_force_n"),
            ("SWAB__DISPATCH__MIN_TARGET_FORCE_N", "0", "dispatch.min_target_force_n"),
            ("SWAB__DISPATCH__MAX_ROUND_TASKS", "0", "dispatch.max_round_tasks"),
        ] {
            let e = Settings::load_from(None, env(&[(var, value)])).unwrap_err();
            assert!(matches!(&e, SettingsError::BadValue { key: k, .. } if k == key), "{var}={value}: {e}");
        }
        let s = Settings::load_from(None, env(&[("SWAB__DISPATCH__MAX_TARGET_FORCE_N", "12.5")])).unwrap();
        let c = s.coordinator_config().unwrap();
        assert_eq!(c.dispatch.max_target_force_n, 12.5);
        assert_eq!(
            Settings::load_from(None, env(&[])).unwrap().coordinator_config().unwrap().dispatch,
            crate::DispatchLimits::default()
        );
    }

    #[test]
    fn learning_settings_are_checked_and_reach_the_coordinator() {
        let e = Settings::load_from(None, env(&[("SWAB__LEARNING__HELD_OUT_EVERY", "1")])).unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, origin: swab_host::settings::Origin::Env { .. }, .. }
            if key == "learning.held_out_every"),
            "{e}"
        );
        let e =
            Settings::load_from(None, env(&[("SWAB__LEARNING__REGRESSION_TOLERANCE", "-0.1")])).unwrap_err();
        assert!(
            matches!(&e, SettingsError::BadValue { key, .. } if key == "learning.regression_tolerance"),
            "{e}"
        );
        // The defaults are the library's.
        let s = Settings::load_from(None, env(&[])).unwrap();
        assert_eq!(s.learning(), crate::learning::LearningConfig::default());
        let s = Settings::load_from(
            None,
            env(&[("SWAB__LEARNING__CANARY_RESULTS", "5"), ("SWAB__LEARNING__MIN_REGION_SAMPLES", "800")]),
        )
        .unwrap();
        let c = s.coordinator_config().unwrap().learning;
        assert_eq!((c.canary_results, c.refit.min_region_samples), (5, 800));
    }

    #[test]
    fn every_numeric_setting_has_a_range_and_the_docs_list_them() {
        use swab_host::settings::{limit_gaps, limits_table};
        assert_eq!(limit_gaps(&CoordinatorSettings::default(), COORDINATOR_LIMITS), Vec::<String>::new());
        assert_eq!(limit_gaps(&CtlSettings::default(), CTL_LIMITS), Vec::<String>::new());
        let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/configuration.md"))
            .unwrap();
        for (binary, limits) in [("swab-coordinator", COORDINATOR_LIMITS), ("swabctl", CTL_LIMITS)] {
            let table = limits_table(limits);
            assert!(
                doc.contains(&format!("#### `{binary}`\n\n{table}")),
                "docs/configuration.md lacks:\n{table}"
            );
        }
        let e = SwabctlSettings::load_from(None, env(&[("SWAB__CTL__TIMEOUT_MS", "5")])).unwrap_err();
        assert!(e.to_string().contains("5 is outside its range, 100 to 600000 ms"), "{e}");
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
            matches!(&e, SettingsError::BadValue { key, origin: swab_host::settings::Origin::Env { var }, .. }
            if key == "coordinator.publish_key" && var == "SWAB__COORDINATOR__PUBLISH_KEY"),
            "{e}"
        );
    }
}
