//! What the loader checks beyond `config`'s own conversion: a file's keys against the schema (with a
//! suggestion for a misspelt one), the physical range of every numeric setting ([`Limit`]), environment
//! variables that look like settings but are ignored, and the valid values of an enum.

use std::collections::BTreeSet;

use config::{Value, ValueKind};
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::{env_var_for, Node, Origin, Schema, SettingsError, ENV_PREFIX};

/// The physical range of a numeric setting (both ends included), checked at load; a list's every element
/// must lie in it; an unset optional setting is not checked. `docs/configuration.md` lists every binary's
/// ranges as [`limits_table`] renders them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    /// The setting, e.g. `safety.max_force_n`.
    pub key: &'static str,
    pub min: f64,
    pub max: f64,
    /// The unit, e.g. `N`, `ms`, `cycles`.
    pub unit: &'static str,
}

impl Limit {
    pub const fn new(key: &'static str, min: f64, max: f64, unit: &'static str) -> Self {
        Limit { key, min, max, unit }
    }

    fn range_text(&self) -> String {
        format!("{} to {} {}", self.min, self.max, self.unit).trim_end().to_string()
    }

    /// `value` (the setting's serialised value) against the range: the problem, if any.
    fn check(&self, value: &serde_json::Value, default: &serde_json::Value) -> Option<String> {
        let outside = |x: f64| !(self.min..=self.max).contains(&x);
        match value {
            serde_json::Value::Number(n) => {
                let x = n.as_f64()?;
                outside(x).then(|| format!("{x} is outside its range, {}", self.range_text()))
            }
            serde_json::Value::Array(items) => {
                items.iter().enumerate().find_map(|(i, item)| match item.as_f64() {
                    Some(x) if outside(x) => {
                        Some(format!("[{i}] = {x} is outside its range, {}", self.range_text()))
                    }
                    Some(_) => None,
                    None => Some(format!("[{i}] is not a finite number (range {})", self.range_text())),
                })
            }
            // NaN and infinities serialise as null: a null where the default is a number is one of them.
            serde_json::Value::Null if !default.is_null() => {
                Some(format!("is not a finite number (range {})", self.range_text()))
            }
            _ => None,
        }
    }
}

/// The Markdown table of `limits` that `docs/configuration.md` carries for each binary.
pub fn limits_table(limits: &[Limit]) -> String {
    let mut out = String::from("| setting | range | unit |\n|---|---|---|\n");
    for l in limits {
        out.push_str(&format!("| `{}` | {} to {} | {} |\n", l.key, l.min, l.max, l.unit));
    }
    out
}

/// The numeric settings of `defaults` that `limits` leaves without a range, and the limits that name no
/// setting: what each binary's test asserts is empty. An optional number whose default is unset cannot be
/// seen as numeric here; its limit is still checked to name a known key.
pub fn limit_gaps<T: Serialize>(defaults: &T, limits: &[Limit]) -> Vec<String> {
    let schema = Schema::of(defaults);
    let json = serde_json::to_value(defaults).unwrap_or_default();
    let named: BTreeSet<&str> = limits.iter().map(|l| l.key).collect();
    let mut out = Vec::new();
    for key in schema.leaves() {
        let v = value_at(&json, &key);
        let numeric =
            v.is_number() || v.as_array().is_some_and(|a| !a.is_empty() && a.iter().all(|x| x.is_number()));
        if numeric && !named.contains(key.as_str()) {
            out.push(format!("{key} has no range"));
        }
    }
    for l in limits {
        if !matches!(schema.lookup(l.key), Some(Node::Leaf { .. })) {
            out.push(format!("limit {} names no setting", l.key));
        }
        if l.min.is_nan() || l.max.is_nan() || l.min > l.max {
            out.push(format!("limit {}: min {} above max {}", l.key, l.min, l.max));
        }
    }
    out
}

pub(super) fn value_at<'a>(json: &'a serde_json::Value, key: &str) -> &'a serde_json::Value {
    key.split('.').fold(json, |v, part| &v[part])
}

/// Every limit's problem with `values`, as bad-value errors naming the key and its source.
pub(super) fn check_limits<T: Serialize + Default>(
    values: &T,
    limits: &[Limit],
    origin_of: impl Fn(&str) -> Origin,
) -> Vec<SettingsError> {
    let json = serde_json::to_value(values).unwrap_or_default();
    let defaults = serde_json::to_value(T::default()).unwrap_or_default();
    limits
        .iter()
        .filter_map(|l| {
            let detail = l.check(value_at(&json, l.key), value_at(&defaults, l.key))?;
            Some(SettingsError::BadValue { key: l.key.into(), origin: origin_of(l.key), detail })
        })
        .collect()
}

/// The setting most like the unknown `key`, if one is close: a key of the same name in another section,
/// else the known key or section nearest in spelling.
pub(super) fn suggest(schema: &Schema, key: &str) -> Option<String> {
    let leaves = schema.leaves();
    let last = key.rsplit('.').next().unwrap_or(key);
    let same_name: Vec<&String> = leaves.iter().filter(|k| k.rsplit('.').next() == Some(last)).collect();
    if let [only] = same_name.as_slice() {
        return Some((*only).clone());
    }
    let mut candidates: Vec<String> = leaves.clone();
    candidates.extend(schema.tables());
    candidates
        .into_iter()
        .map(|c| (strsim::normalized_damerau_levenshtein(key, &c), c))
        .filter(|(score, _)| *score >= 0.7)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

/// An unknown-key error for `key` from `origin`, with its suggestion in the origin's own spelling.
pub(super) fn unknown_key(schema: &Schema, key: String, origin: Origin) -> SettingsError {
    let suggestion = suggest(schema, &key).map(|s| match &origin {
        Origin::Env { .. } => env_var_for(&s),
        _ => format!("`{s}`"),
    });
    SettingsError::UnknownKey { known: schema.known_near(&key), key, origin, suggestion }
}

/// Walks a file's table against the schema: unknown keys and tables where a value belongs are refused,
/// every one of them; the table returned holds only the known keys, so the rest can still be loaded.
pub(super) fn check_file_table(
    schema: &Schema,
    prefix: &str,
    table: &config::Map<String, Value>,
    origin: &Origin,
    leaves: &mut Vec<String>,
    errors: &mut Vec<SettingsError>,
) -> config::Map<String, Value> {
    let mut kept = config::Map::new();
    for (k, v) in table {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        let bad = |detail: &str| SettingsError::BadValue {
            key: key.clone(),
            origin: origin.clone(),
            detail: detail.into(),
        };
        match (schema.lookup(&key), &v.kind) {
            (None, _) => errors.push(unknown_key(schema, key, origin.clone())),
            (Some(Node::Table(_)), ValueKind::Table(inner)) => {
                let inner = check_file_table(schema, &key, inner, origin, leaves, errors);
                kept.insert(k.clone(), Value::new(None, ValueKind::Table(inner)));
            }
            (Some(Node::Table(_)), _) => errors.push(bad("is a section: expected a table, not a value")),
            (Some(Node::Leaf { .. }), ValueKind::Table(_)) => {
                errors.push(bad("expected a value, not a table"))
            }
            (Some(Node::Leaf { .. }), _) => {
                leaves.push(key);
                kept.insert(k.clone(), v.clone());
            }
        }
    }
    kept
}

/// A warning for each `SWAB_…` variable with single underscores that names a setting or a section: it is
/// ignored (settings are `SWAB__SECTION__KEY`), which is easy to miss. Other `SWAB_` variables (the test
/// switches such as `SWAB_REQUIRE_ZENOHD`) are not settings and are left alone.
pub(super) fn single_underscore_warning(schema: &Schema, var: &str) -> Option<String> {
    let upper = var.to_ascii_uppercase();
    if upper.starts_with(ENV_PREFIX) || !upper.starts_with("SWAB_") {
        return None;
    }
    let rest = upper["SWAB_".len()..].to_ascii_lowercase();
    if let Some(key) = schema.leaves().into_iter().find(|k| k.replace('.', "_") == rest) {
        return Some(format!(
            "environment variable {var} is ignored: settings variables separate their parts with double \
             underscores; did you mean {}?",
            env_var_for(&key)
        ));
    }
    let section = schema.root.keys().find(|s| rest.starts_with(&format!("{s}_")))?;
    Some(format!(
        "environment variable {var} is ignored: it looks like a [{section}] setting, but settings variables \
         are {ENV_PREFIX}SECTION__KEY, with double underscores (e.g. {})",
        env_var_for(&schema.leaves().into_iter().find(|k| k.starts_with(&format!("{section}.")))?)
    ))
}

/// `config`'s error for a value that is no variant of an enum names the Rust type; this names the valid
/// values instead, as serde's derive lists them (`expected `full` or `compact``), by deserialising the
/// defaults with the bad text at `key`.
pub(super) fn enum_detail<T: Serialize + DeserializeOwned + Default>(key: &str, bad: &str) -> Option<String> {
    let mut json = serde_json::to_value(T::default()).ok()?;
    let mut slot = &mut json;
    for part in key.split('.') {
        slot = slot.get_mut(part)?;
    }
    *slot = serde_json::Value::String(bad.to_string());
    let msg = serde_json::from_value::<T>(json).err()?.to_string();
    let rest = msg.strip_prefix("unknown variant ")?;
    let (given, expected) = rest.split_once(", expected ")?;
    Some(format!("{given} is not a valid value: expected {expected}"))
}
