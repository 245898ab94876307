//! Layered settings for the binaries (`swab-agent`, `swab-coordinator`, `swabctl`), with the `config` crate.
//!
//! Three layers, later ones winning: the typed settings' built-in [`Default`], then one TOML file
//! (`--config PATH`, else `/etc/swabfleet/<binary>.toml` when present, see [`config_file`]), then
//! environment variables `SWAB__SECTION__KEY` (e.g. `SWAB__SAFETY__MAX_FORCE_N=20`,
//! `SWAB__ZENOH__CONNECT=tls/router:7447,tls/backup:7447`; lists are comma-separated).
//!
//! Unknown keys are refused by walking each layer against the schema (the serialised defaults) ourselves,
//! naming the key and where it came from (file path, or environment variable): `config` alone would
//! silently ignore them. Bad values are refused with the key and its source; [`Layered::render`] prints
//! the effective value of every key with its source, for `config check`.
//!
//! [`load`] and [`load_from`] are the one loader of every binary: a binary's checked settings type
//! implements [`BinarySettings`] (its name, its values, its checks beyond the schema).

mod check;
mod net;

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::fmt;
use std::path::{Path, PathBuf};

use config::{Config, FileFormat, Source, Value, ValueKind};
use serde::de::DeserializeOwned;
use serde::Serialize;

pub use crate::logging::{LogError, LogFormat, LogSettings, Progress};
pub use check::{limit_gaps, limits_table, Limit};
pub use net::{zenoh_config, TlsSettings, ZenohEntry, ZenohMode, ZenohSettings, ZenohSettingsError};

/// The environment prefix: `SWAB__SECTION__KEY`.
pub const ENV_PREFIX: &str = "SWAB__";
/// Separator between the sections of an environment variable's name.
pub const ENV_SEPARATOR: &str = "__";
/// Where a binary's settings file lives when `--config` is not given.
pub const SYSTEM_DIR: &str = "/etc/swabfleet";

/// Where a setting's value came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    Default,
    File {
        path: PathBuf,
    },
    Env {
        var: String,
    },
    /// A command-line flag, e.g. `--db`: the last layer, over the environment.
    Cli {
        flag: String,
    },
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::Default => write!(f, "the built-in default"),
            Origin::File { path } => write!(f, "file {}", path.display()),
            Origin::Env { var } => write!(f, "environment variable {var}"),
            Origin::Cli { flag } => write!(f, "command-line flag {flag}"),
        }
    }
}

/// Why settings were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingsError {
    #[error("cannot read settings file {path}: {detail}")]
    Read { path: PathBuf, detail: String },
    #[error("settings file {path} is not valid TOML: {detail}")]
    Parse { path: PathBuf, detail: String },
    #[error("unknown setting `{key}` in {origin}{} (known keys here: {known})", did_you_mean(.suggestion))]
    UnknownKey {
        key: String,
        origin: Origin,
        known: String,
        /// The nearest known setting, in the origin's spelling (`` `safety.max_force_n` `` or
        /// `SWAB__SAFETY__MAX_FORCE_N`).
        suggestion: Option<String>,
    },
    #[error("bad value for `{key}` from {origin}: {detail}")]
    BadValue { key: String, origin: Origin, detail: String },
    #[error("`{key}` is required: set it in the settings file or with {env_var}")]
    Missing { key: String, env_var: String },
    #[error("environment variable {var} is not valid UTF-8")]
    NonUnicodeEnv { var: String },
    #[error("logging: {0}")]
    Log(#[from] LogError),
    /// More than one problem: every one found, in the order of the layers.
    #[error("{} problems with the settings:\n{}", .0.len(), numbered(.0))]
    Several(Vec<SettingsError>),
}

fn did_you_mean(suggestion: &Option<String>) -> String {
    suggestion.as_ref().map(|s| format!("; did you mean {s}?")).unwrap_or_default()
}

fn numbered(errors: &[SettingsError]) -> String {
    let lines: Vec<String> = errors.iter().enumerate().map(|(i, e)| format!("  {}. {e}", i + 1)).collect();
    lines.join("\n")
}

impl SettingsError {
    /// `Ok` for no errors, the error itself for one, [`SettingsError::Several`] (flattened) for more.
    pub fn collect(errors: impl IntoIterator<Item = SettingsError>) -> Result<(), SettingsError> {
        let mut all: Vec<SettingsError> = Vec::new();
        for e in errors {
            match e {
                SettingsError::Several(inner) => all.extend(inner),
                e => all.push(e),
            }
        }
        match all.len() {
            0 => Ok(()),
            1 => Err(all.remove(0)),
            _ => Err(SettingsError::Several(all)),
        }
    }

    /// The errors this one holds: itself, or each of [`SettingsError::Several`].
    pub fn all(&self) -> Vec<&SettingsError> {
        match self {
            SettingsError::Several(inner) => inner.iter().collect(),
            e => vec![e],
        }
    }

    /// The setting this error is about, when it names one.
    pub fn key(&self) -> Option<&str> {
        match self {
            SettingsError::UnknownKey { key, .. }
            | SettingsError::BadValue { key, .. }
            | SettingsError::Missing { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// The environment variable that sets `key`, e.g. `safety.max_force_n` -> `SWAB__SAFETY__MAX_FORCE_N`.
pub fn env_var_for(key: &str) -> String {
    format!("{ENV_PREFIX}{}", key.replace('.', ENV_SEPARATOR).to_uppercase())
}

/// The environment variable of every setting of `T` (its defaults' keys): what a variable named in an
/// example or a document must be one of.
pub fn env_vars<T: Serialize + Default>() -> Vec<String> {
    Schema::of(&T::default()).leaves().iter().map(|k| env_var_for(k)).collect()
}

/// The settings file of `binary`: `explicit` (`--config`, which must exist), else
/// `/etc/swabfleet/<binary>.toml` when it exists, else none.
pub fn config_file(binary: &str, explicit: Option<&Path>) -> Result<Option<PathBuf>, SettingsError> {
    config_file_in(Path::new(SYSTEM_DIR), binary, explicit)
}

/// [`config_file`] with another system directory (tests, packaging).
pub fn config_file_in(
    system_dir: &Path,
    binary: &str,
    explicit: Option<&Path>,
) -> Result<Option<PathBuf>, SettingsError> {
    if let Some(p) = explicit {
        if !p.is_file() {
            return Err(SettingsError::Read {
                path: p.to_path_buf(),
                detail: "no such file (given with --config)".into(),
            });
        }
        return Ok(Some(p.to_path_buf()));
    }
    let p = system_dir.join(format!("{binary}.toml"));
    Ok(p.is_file().then_some(p))
}

/// The process environment's `SWAB_*` variables (the `SWAB__*` settings, and the single-underscore ones the
/// loader warns about); a non-UTF-8 one is an error, others are ignored.
pub fn process_env() -> Result<Vec<(String, String)>, SettingsError> {
    let mut out = Vec::new();
    for (k, v) in std::env::vars_os() {
        let Some(k) = k.to_str().map(str::to_string) else { continue };
        if !k.to_ascii_uppercase().starts_with("SWAB_") {
            continue;
        }
        let v = v.into_string().map_err(|_: OsString| SettingsError::NonUnicodeEnv { var: k.clone() })?;
        out.push((k, v));
    }
    Ok(out)
}

/// A binary's loaded and checked settings: what [`load`] builds from the layers.
pub trait BinarySettings: Sized {
    /// The typed settings; its [`Default`] is the first layer and the schema unknown keys are refused against.
    type Values: Serialize + DeserializeOwned + Default;
    /// The binary's name: its settings file is `/etc/swabfleet/<BINARY>.toml`.
    const BINARY: &'static str;
    /// The physical range of every numeric setting, checked at load (`docs/configuration.md` lists them;
    /// each binary's test asserts [`limit_gaps`] is empty, which fails on a numeric setting without one).
    const LIMITS: &'static [Limit] = &[];
    /// The checks beyond the schema (ranges, files, keys), each error naming the key and its source.
    fn from_layered(layered: Layered<Self::Values>) -> Result<Self, SettingsError>;
    /// The layers these settings were built from.
    fn layered(&self) -> &Layered<Self::Values>;

    /// The process's settings: `--config` (`explicit`) or `/etc/swabfleet/<BINARY>.toml`, then `SWAB__*`,
    /// then the command-line flags (`overrides`) over everything ([`load`]).
    fn load_with(explicit: Option<&Path>, overrides: Vec<Override>) -> Result<Self, SettingsError> {
        load(explicit, overrides)
    }

    /// Defaults, then `file`, then the `SWAB__*` entries of `env`; checked ([`load_from`]).
    fn load_from(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, SettingsError> {
        load_from(file, env, Vec::new())
    }

    /// The effective values.
    fn values(&self) -> &Self::Values {
        &self.layered().values
    }

    /// Where `key` (e.g. `safety.max_force_n`) came from.
    fn origin(&self, key: &str) -> Origin {
        self.layered().origin(key)
    }

    /// Every effective setting with its origin (`config check`).
    fn render(&self) -> String {
        self.layered().render()
    }

    /// What the loader noticed but did not refuse (ignored single-underscore `SWAB_` variables).
    fn warnings(&self) -> &[String] {
        self.layered().warnings()
    }
}

/// The process's settings of binary `S`: defaults, the settings file (`explicit`, i.e. `--config`, else
/// `/etc/swabfleet/<binary>.toml` when present), the `SWAB__*` environment, then `overrides` (command-line
/// flags); checked.
pub fn load<S: BinarySettings>(
    explicit: Option<&Path>,
    overrides: Vec<Override>,
) -> Result<S, SettingsError> {
    let file = config_file(S::BINARY, explicit)?;
    let settings: S = load_from(file.as_deref(), process_env()?, overrides)?;
    // Before logging is set up (its settings are among these): stderr, which journald keeps.
    for w in settings.warnings() {
        eprintln!("warning: {w}");
    }
    Ok(settings)
}

/// [`load`] from a given file and environment (tests, `config check` on another file).
pub fn load_from<S: BinarySettings>(
    file: Option<&Path>,
    env: impl IntoIterator<Item = (String, String)>,
    overrides: Vec<Override>,
) -> Result<S, SettingsError> {
    let (layered, mut errors) = Layered::<S::Values>::collect(file, env, overrides);
    if let Some(l) = &layered {
        errors.extend(check::check_limits(&l.values, S::LIMITS, |k| l.origin(k)));
    }
    let Some(layered) = layered else { return Err(SettingsError::collect(errors).unwrap_err()) };
    // The binary's own checks run on what loaded (a refused value replaced by its default), so that one
    // pass reports every problem; a key already refused is not reported again.
    let checked = S::from_layered(layered);
    if errors.is_empty() {
        return checked;
    }
    if let Err(e) = checked {
        let refused: Vec<String> = errors.iter().filter_map(|e| e.key().map(str::to_string)).collect();
        let fresh: Vec<SettingsError> = e
            .all()
            .into_iter()
            .filter(|e| !e.key().is_some_and(|k| refused.iter().any(|r| r == k)))
            .cloned()
            .collect();
        errors.extend(fresh);
    }
    Err(SettingsError::collect(errors).unwrap_err())
}

/// The schema: every leaf key of the serialised defaults (`section.key`), with whether it is a list.
/// `None` defaults serialise as `null` and stay leaves, so optional settings are known keys too; an empty
/// map default (a table keyed by the user) takes any key.
#[derive(Debug, Clone)]
struct Schema {
    root: serde_json::Map<String, serde_json::Value>,
}

enum Node<'a> {
    Table(&'a serde_json::Map<String, serde_json::Value>),
    Leaf { list: bool },
}

impl Schema {
    fn of<T: Serialize>(defaults: &T) -> Self {
        match serde_json::to_value(defaults) {
            Ok(serde_json::Value::Object(root)) => Schema { root },
            // Settings types are structs of sections; anything else is a programming error caught by tests.
            _ => Schema { root: serde_json::Map::new() },
        }
    }

    fn lookup(&self, key: &str) -> Option<Node<'_>> {
        let mut table = &self.root;
        let parts: Vec<&str> = key.split('.').collect();
        for (i, part) in parts.iter().enumerate() {
            match table.get(*part)? {
                serde_json::Value::Object(t) => {
                    if i + 1 == parts.len() {
                        return Some(Node::Table(t));
                    }
                    // An empty table in the defaults is a map whose keys are the user's (`[sites]`,
                    // `[http.operator_tokens]`): any key right under it is a value, typed by serde.
                    if t.is_empty() && i + 2 == parts.len() {
                        return Some(Node::Leaf { list: false });
                    }
                    table = t;
                }
                v if i + 1 == parts.len() => return Some(Node::Leaf { list: v.is_array() }),
                _ => return None,
            }
        }
        Some(Node::Table(table))
    }

    /// The known keys of the table holding `key` (for error messages).
    fn known_near(&self, key: &str) -> String {
        let parent = key.rsplit_once('.').map(|(p, _)| p).unwrap_or("");
        let table = if parent.is_empty() {
            Some(&self.root)
        } else {
            match self.lookup(parent) {
                Some(Node::Table(t)) => Some(t),
                _ => None,
            }
        };
        let table = table.unwrap_or(&self.root);
        let names: Vec<String> = table
            .keys()
            .map(|k| if parent.is_empty() { k.clone() } else { format!("{parent}.{k}") })
            .collect();
        names.join(", ")
    }

    /// Every section's path (`zenoh`, `zenoh.tls`).
    fn tables(&self) -> Vec<String> {
        fn walk(prefix: &str, t: &serde_json::Map<String, serde_json::Value>, out: &mut Vec<String>) {
            for (k, v) in t {
                if let serde_json::Value::Object(inner) = v {
                    let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    walk(&key, inner, out);
                    out.push(key);
                }
            }
        }
        let mut out = Vec::new();
        walk("", &self.root, &mut out);
        out
    }

    fn leaves(&self) -> Vec<String> {
        fn walk(prefix: &str, t: &serde_json::Map<String, serde_json::Value>, out: &mut Vec<String>) {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match v {
                    serde_json::Value::Object(inner) => walk(&key, inner, out),
                    _ => out.push(key),
                }
            }
        }
        let mut out = Vec::new();
        walk("", &self.root, &mut out);
        out
    }
}

/// A setting given on the command line: the last layer, over file and environment.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The setting, e.g. `coordinator.db`.
    pub key: String,
    /// The flag it came from, e.g. `--db` (named in errors and in `config check`).
    pub flag: String,
    pub value: OverrideValue,
}

#[derive(Debug, Clone, PartialEq)]
pub enum OverrideValue {
    /// Converted to the setting's type like an environment variable's text.
    Text(String),
    List(Vec<String>),
}

impl Override {
    pub fn text(key: &str, flag: &str, value: impl Into<String>) -> Self {
        Override { key: key.into(), flag: flag.into(), value: OverrideValue::Text(value.into()) }
    }
    pub fn list(key: &str, flag: &str, values: Vec<String>) -> Self {
        Override { key: key.into(), flag: flag.into(), value: OverrideValue::List(values) }
    }
}

/// The environment and command-line layers as a `config` source: values keep their origin's text.
#[derive(Debug, Clone)]
struct EnvLayer {
    /// (key, origin text, value).
    entries: Vec<(String, String, ValueKind)>,
}

impl Source for EnvLayer {
    fn clone_into_box(&self) -> Box<dyn Source + Send + Sync> {
        Box::new(self.clone())
    }

    fn collect(&self) -> Result<config::Map<String, Value>, config::ConfigError> {
        Ok(self
            .entries
            .iter()
            .map(|(key, origin, kind)| (key.clone(), Value::new(Some(origin), kind.clone())))
            .collect())
    }
}

fn env_origin(var: &str) -> String {
    format!("environment variable {var}")
}

/// Loaded, typed settings with the origin of every key.
#[derive(Debug, Clone)]
pub struct Layered<T> {
    pub values: T,
    origins: BTreeMap<String, Origin>,
    file: Option<PathBuf>,
    warnings: Vec<String>,
}

impl<T: Serialize + DeserializeOwned + Default> Layered<T> {
    /// Defaults, then `file` (TOML), then the `SWAB__*` entries of `env`.
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, SettingsError> {
        Self::load_with(file, env, Vec::new())
    }

    /// [`Layered::load`], then the command-line `overrides` over everything; every problem found is in the
    /// error ([`SettingsError::Several`] when there is more than one).
    pub fn load_with(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: Vec<Override>,
    ) -> Result<Self, SettingsError> {
        let (layered, errors) = Self::collect(file, env, overrides);
        SettingsError::collect(errors)?;
        layered.ok_or_else(|| SettingsError::Several(Vec::new()))
    }

    /// The layers, loaded as far as they can be: every unknown key and bad value is an error, and a refused
    /// value is replaced by its default so that the rest can still be checked. `None` when nothing could
    /// be loaded (an unreadable or malformed file).
    pub(crate) fn collect(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        overrides: Vec<Override>,
    ) -> (Option<Self>, Vec<SettingsError>) {
        let defaults = T::default();
        let schema = Schema::of(&defaults);
        let mut errors = Vec::new();
        let mut warnings = Vec::new();
        let mut origins: BTreeMap<String, Origin> =
            schema.leaves().into_iter().map(|k| (k, Origin::Default)).collect();
        let default_source = match Config::try_from(&defaults) {
            Ok(c) => c,
            Err(e) => {
                let detail = e.to_string();
                return (
                    None,
                    vec![SettingsError::BadValue {
                        key: "(defaults)".into(),
                        origin: Origin::Default,
                        detail,
                    }],
                );
            }
        };
        let mut builder = Config::builder().add_source(default_source.clone());

        if let Some(path) = file {
            let table = match std::fs::read_to_string(path) {
                Err(e) => {
                    return (
                        None,
                        vec![SettingsError::Read { path: path.to_path_buf(), detail: e.to_string() }],
                    )
                }
                Ok(text) => match config::File::from_str(&text, FileFormat::Toml).collect() {
                    Ok(t) => t,
                    Err(e) => {
                        return (
                            None,
                            vec![SettingsError::Parse { path: path.to_path_buf(), detail: e.to_string() }],
                        )
                    }
                },
            };
            let origin = Origin::File { path: path.to_path_buf() };
            let mut keys = Vec::new();
            let table = check::check_file_table(&schema, "", &table, &origin, &mut keys, &mut errors);
            for k in keys {
                origins.insert(k, origin.clone());
            }
            // Re-tag the file's values with the path so `config`'s own errors name it too.
            builder = builder.add_source(FileLayer { values: table, origin: path.display().to_string() });
        }

        let mut entries = Vec::new();
        for (var, raw) in env {
            if let Some(w) = check::single_underscore_warning(&schema, &var) {
                warnings.push(w);
            }
            if !var.to_ascii_uppercase().starts_with(ENV_PREFIX) {
                continue;
            }
            let key = var[ENV_PREFIX.len()..].to_ascii_lowercase().replace(ENV_SEPARATOR, ".");
            let origin = Origin::Env { var: var.clone() };
            let list = match schema.lookup(&key) {
                Some(Node::Leaf { list }) if !key.is_empty() => list,
                _ => {
                    errors.push(check::unknown_key(&schema, key, origin));
                    continue;
                }
            };
            let kind = if list {
                let items: Vec<Value> = raw
                    .split(',')
                    .map(str::trim)
                    .filter(|s| !s.is_empty())
                    .map(|s| Value::new(Some(&env_origin(&var)), ValueKind::String(s.to_string())))
                    .collect();
                ValueKind::Array(items)
            } else {
                // Kept as text: `config` converts it to the field's type, so "007" stays "007" for a string.
                ValueKind::String(raw)
            };
            origins.insert(key.clone(), origin);
            entries.push((key, env_origin(&var), kind));
        }
        for o in overrides {
            let origin = Origin::Cli { flag: o.flag.clone() };
            let text = origin.to_string();
            let list = match schema.lookup(&o.key) {
                Some(Node::Leaf { list }) if !o.key.is_empty() => list,
                _ => {
                    errors.push(check::unknown_key(&schema, o.key, origin));
                    continue;
                }
            };
            let kind = match (o.value, list) {
                (OverrideValue::List(items), true) => ValueKind::Array(
                    items.into_iter().map(|s| Value::new(Some(&text), ValueKind::String(s))).collect(),
                ),
                (OverrideValue::Text(t), false) => ValueKind::String(t),
                (_, list) => {
                    let detail = if list { "expects a list" } else { "expects a single value" };
                    errors.push(SettingsError::BadValue { key: o.key, origin, detail: detail.into() });
                    continue;
                }
            };
            origins.insert(o.key.clone(), origin);
            entries.push((o.key, text, kind));
        }
        builder = builder.add_source(EnvLayer { entries });

        // `config` stops at the first bad value: each one is recorded, replaced by its default, and the
        // conversion tried again, so that one pass names them all.
        let mut refused: Vec<String> = Vec::new();
        loop {
            let merged = match builder.build_cloned() {
                Ok(m) => m,
                Err(e) => {
                    errors.push(config_error::<T>(e, &origins, None));
                    return (None, errors);
                }
            };
            let e = match merged.clone().try_deserialize::<T>() {
                Ok(values) => {
                    let file = file.map(Path::to_path_buf);
                    return (Some(Layered { values, origins, file, warnings }), errors);
                }
                Err(e) => config_error::<T>(e, &origins, Some(&merged)),
            };
            let key = e.key().map(str::to_string);
            errors.push(e);
            let Some(key) = key.filter(|k| !refused.contains(k)) else { return (None, errors) };
            let Ok(default) = default_source.get::<Value>(&key) else { return (None, errors) };
            builder = match builder.set_override(&key, default) {
                Ok(b) => b,
                Err(_) => return (None, errors),
            };
            refused.push(key);
        }
    }

    /// Where `key` came from (the default for keys outside the schema).
    pub fn origin(&self, key: &str) -> Origin {
        self.origins.get(key).cloned().unwrap_or(Origin::Default)
    }

    /// What the loader noticed but did not refuse (ignored single-underscore `SWAB_` variables).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The settings file that was read, if any.
    pub fn file(&self) -> Option<&Path> {
        self.file.as_deref()
    }

    /// A bad-value error for `key`, naming where its value came from.
    pub fn bad(&self, key: &str, detail: impl Into<String>) -> SettingsError {
        SettingsError::BadValue { key: key.into(), origin: self.origin(key), detail: detail.into() }
    }

    /// A missing-value error for `key`.
    pub fn missing(&self, key: &str) -> SettingsError {
        SettingsError::Missing { key: key.into(), env_var: env_var_for(key) }
    }

    /// The effective configuration: one `key = value  # source` line per key, TOML-like.
    pub fn render(&self) -> String {
        let mut out = String::new();
        match &self.file {
            Some(p) => out.push_str(&format!("# effective settings; file: {}\n", p.display())),
            None => out.push_str("# effective settings; no settings file\n"),
        }
        for w in &self.warnings {
            out.push_str(&format!("# warning: {w}\n"));
        }
        let json = serde_json::to_value(&self.values).unwrap_or_default();
        let mut rows = Vec::new();
        for key in self.origins.keys() {
            let mut v = &json;
            for part in key.split('.') {
                v = &v[part];
            }
            let shown = if v.is_null() { "<unset>".to_string() } else { v.to_string() };
            rows.push((format!("{key} = {shown}"), self.origin(key)));
        }
        let width = rows.iter().map(|(l, _)| l.len()).max().unwrap_or(0);
        for (line, origin) in rows {
            out.push_str(&format!("{line:width$}  # {origin}\n"));
        }
        out
    }
}

/// The file layer as a `config` source, with the file's path as every value's origin.
#[derive(Debug, Clone)]
struct FileLayer {
    values: config::Map<String, Value>,
    origin: String,
}

impl Source for FileLayer {
    fn clone_into_box(&self) -> Box<dyn Source + Send + Sync> {
        Box::new(self.clone())
    }

    fn collect(&self) -> Result<config::Map<String, Value>, config::ConfigError> {
        fn retag(v: &Value, origin: &String) -> Value {
            let kind = match &v.kind {
                ValueKind::Table(t) => {
                    ValueKind::Table(t.iter().map(|(k, v)| (k.clone(), retag(v, origin))).collect())
                }
                ValueKind::Array(a) => ValueKind::Array(a.iter().map(|v| retag(v, origin)).collect()),
                other => other.clone(),
            };
            Value::new(Some(origin), kind)
        }
        Ok(self.values.iter().map(|(k, v)| (k.clone(), retag(v, &self.origin))).collect())
    }
}

/// Maps a `config` error to ours, naming the key and where its value came from; an enum's error names
/// its valid values (with `merged`, the layers the bad text is read from).
fn config_error<T: Serialize + DeserializeOwned + Default>(
    e: config::ConfigError,
    origins: &BTreeMap<String, Origin>,
    merged: Option<&Config>,
) -> SettingsError {
    use config::ConfigError as E;
    let origin_of = |key: &str| origins.get(key).cloned().unwrap_or(Origin::Default);
    let enum_detail = |key: &str, message: &str| {
        if !message.contains("does not have variant constructor") {
            return None;
        }
        let bad = merged?.get_string(key).ok()?;
        check::enum_detail::<T>(key, &bad)
    };
    match e {
        E::Type { key: Some(key), unexpected, expected, .. } => SettingsError::BadValue {
            origin: origin_of(&key),
            detail: format!("found {unexpected}, expected {expected}"),
            key,
        },
        E::At { error, key: Some(key), .. } => SettingsError::BadValue {
            origin: origin_of(&key),
            detail: match *error {
                E::Type { unexpected, expected, .. } => format!("found {unexpected}, expected {expected}"),
                E::Message(m) => enum_detail(&key, &m).unwrap_or(m),
                other => other.to_string(),
            },
            key,
        },
        E::NotFound(key) => SettingsError::Missing { env_var: env_var_for(&key), key },
        other => SettingsError::BadValue {
            key: "(unknown)".into(),
            origin: Origin::Default,
            detail: other.to_string(),
        },
    }
}

#[cfg(test)]
mod tests;
