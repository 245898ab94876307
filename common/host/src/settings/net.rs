//! The `[zenoh]` section every binary shares: mode, endpoints, scouting, TLS.
//!
//! [`ZenohSettings::entries`] renders it as `zenoh::Config` paths with JSON5 values; [`zenoh_config`]
//! inserts them into a `zenoh::Config`, which checks them again.
//! Key names follow zenoh 1.x's `DEFAULT_CONFIG.json5` (`transport/link/tls/...`).

use std::path::PathBuf;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::{Layered, SettingsError};

/// The Zenoh session's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks to other peers directly (tests, the demo, a single plant without a router).
    Peer,
    /// Talks only to a router (the deployment behind zenohd).
    Client,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        }
    }
}

/// TLS files (PEM) and checks; all unset means no TLS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlsSettings {
    /// CA certificate that signed the routers' and the clients' certificates.
    pub root_ca: Option<PathBuf>,
    /// This node's certificate, presented when listening and (mutual TLS) when connecting.
    pub cert: Option<PathBuf>,
    /// The private key of `cert`.
    pub key: Option<PathBuf>,
    /// Mutual TLS: a listener demands a client certificate signed by `root_ca`. The routers' ACL names
    /// clients by their certificate's common name, so deployments keep this on.
    pub mutual: bool,
    /// Check that the router's certificate names the host connected to.
    pub verify_name: bool,
}

impl Default for TlsSettings {
    fn default() -> Self {
        TlsSettings { root_ca: None, cert: None, key: None, mutual: true, verify_name: true }
    }
}

impl TlsSettings {
    pub fn enabled(&self) -> bool {
        self.root_ca.is_some() || self.cert.is_some() || self.key.is_some()
    }
}

/// Endpoints, mode, scouting and TLS of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSettings {
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. `tls/plant-router.example:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Multicast scouting: off unless asked, so a session talks only to the endpoints given.
    pub multicast_scouting: bool,
    /// Gossip scouting between peers: off unless asked, for the same reason.
    pub gossip_scouting: bool,
    pub tls: TlsSettings,
}

impl Default for ZenohSettings {
    fn default() -> Self {
        ZenohSettings {
            mode: ZenohMode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            gossip_scouting: false,
            tls: TlsSettings::default(),
        }
    }
}

/// One `zenoh::Config` entry: its path, its JSON5 value and the settings key it comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct ZenohEntry {
    pub path: &'static str,
    pub json5: String,
    /// `zenoh.<key>`, for errors that name the setting and its source.
    pub setting: &'static str,
}

/// What is wrong with a [`ZenohSettings`]: the setting's key (`zenoh.…`) and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {detail}")]
pub struct ZenohSettingsError {
    pub key: &'static str,
    pub detail: String,
}

fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

impl ZenohSettings {
    /// Checks endpoints and TLS files, and renders the session config's entries.
    pub fn entries(&self) -> Result<Vec<ZenohEntry>, ZenohSettingsError> {
        let err = |key, detail: String| ZenohSettingsError { key, detail };
        for (key, list) in [("zenoh.connect", &self.connect), ("zenoh.listen", &self.listen)] {
            for (i, e) in list.iter().enumerate() {
                let Some((proto, addr)) = e.split_once('/') else {
                    return Err(err(key, format!("endpoint [{i}] {e:?} is not <protocol>/<address>")));
                };
                if !matches!(proto, "tcp" | "tls") {
                    return Err(err(
                        key,
                        format!("endpoint [{i}] {e:?}: protocol {proto:?} is not tcp or tls"),
                    ));
                }
                if addr.is_empty() {
                    return Err(err(key, format!("endpoint [{i}] {e:?} has no address")));
                }
                if proto == "tls" && !self.tls.enabled() {
                    return Err(err(key, format!("endpoint [{i}] {e:?} is TLS but zenoh.tls has no files")));
                }
            }
        }
        if self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err(err("zenoh.connect", "a client needs at least one router endpoint".into()));
        }
        let tls = &self.tls;
        if tls.enabled() {
            if tls.root_ca.is_none() {
                return Err(err("zenoh.tls.root_ca", "TLS needs the CA certificate".into()));
            }
            match (&tls.cert, &tls.key) {
                (Some(_), None) => {
                    return Err(err("zenoh.tls.key", "zenoh.tls.cert is set without its key".into()))
                }
                (None, Some(_)) => {
                    return Err(err("zenoh.tls.cert", "zenoh.tls.key is set without its certificate".into()))
                }
                (None, None) if tls.mutual => {
                    return Err(err(
                        "zenoh.tls.cert",
                        "mutual TLS needs this node's certificate and key".into(),
                    ))
                }
                _ => {}
            }
            for (key, p) in [
                ("zenoh.tls.root_ca", &tls.root_ca),
                ("zenoh.tls.cert", &tls.cert),
                ("zenoh.tls.key", &tls.key),
            ] {
                if let Some(p) = p {
                    if !p.is_file() {
                        return Err(err(key, format!("{} is not a readable file", p.display())));
                    }
                }
            }
        }

        let e = |path, json5: String, setting| ZenohEntry { path, json5, setting };
        let mut out = vec![
            e("mode", json(&self.mode.as_str()), "zenoh.mode"),
            e("connect/endpoints", json(&self.connect), "zenoh.connect"),
            e("listen/endpoints", json(&self.listen), "zenoh.listen"),
            e("scouting/multicast/enabled", json(&self.multicast_scouting), "zenoh.multicast_scouting"),
            e("scouting/gossip/enabled", json(&self.gossip_scouting), "zenoh.gossip_scouting"),
        ];
        if tls.enabled() {
            let path = |p: &Option<PathBuf>| json(&p.as_ref().map(|p| p.display().to_string()));
            out.push(e("transport/link/tls/root_ca_certificate", path(&tls.root_ca), "zenoh.tls.root_ca"));
            if tls.cert.is_some() {
                out.push(e("transport/link/tls/listen_certificate", path(&tls.cert), "zenoh.tls.cert"));
                out.push(e("transport/link/tls/listen_private_key", path(&tls.key), "zenoh.tls.key"));
                out.push(e("transport/link/tls/connect_certificate", path(&tls.cert), "zenoh.tls.cert"));
                out.push(e("transport/link/tls/connect_private_key", path(&tls.key), "zenoh.tls.key"));
            }
            out.push(e("transport/link/tls/enable_mtls", json(&tls.mutual), "zenoh.tls.mutual"));
            out.push(e(
                "transport/link/tls/verify_name_on_connect",
                json(&tls.verify_name),
                "zenoh.tls.verify_name",
            ));
        }
        Ok(out)
    }
}

/// Builds a `zenoh::Config` from a `[zenoh]` section (the agent's, the coordinator's, swabctl's); zenoh's
/// own refusal names the setting and source.
pub fn zenoh_config<T: Serialize + DeserializeOwned + Default>(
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

    #[test]
    fn endpoints_and_tls_are_checked_naming_the_setting() {
        let mut z = ZenohSettings { connect: vec!["udp/1.2.3.4:7447".into()], ..Default::default() };
        assert_eq!(z.entries().unwrap_err().key, "zenoh.connect");
        z.connect = vec!["tls/router:7447".into()];
        let e = z.entries().unwrap_err();
        assert!(e.key == "zenoh.connect" && e.detail.contains("TLS"), "{e}");
        z.tls.root_ca = Some("/nonexistent/ca.pem".into());
        assert_eq!(z.entries().unwrap_err().key, "zenoh.tls.cert", "mutual TLS without a certificate");
        z.tls.mutual = false;
        assert_eq!(z.entries().unwrap_err().key, "zenoh.tls.root_ca", "missing CA file");
        z.mode = ZenohMode::Client;
        z.connect.clear();
        assert_eq!(z.entries().unwrap_err().key, "zenoh.connect");
    }

    #[test]
    fn plain_settings_render_scouting_off() {
        let z = ZenohSettings { listen: vec!["tcp/127.0.0.1:7447".into()], ..Default::default() };
        let entries = z.entries().unwrap();
        let get = |p: &str| entries.iter().find(|e| e.path == p).map(|e| e.json5.clone());
        assert_eq!(get("mode").as_deref(), Some("\"peer\""));
        assert_eq!(get("listen/endpoints").as_deref(), Some("[\"tcp/127.0.0.1:7447\"]"));
        assert_eq!(get("scouting/multicast/enabled").as_deref(), Some("false"));
        assert_eq!(get("scouting/gossip/enabled").as_deref(), Some("false"));
        assert!(get("transport/link/tls/enable_mtls").is_none(), "no TLS entries without TLS files");
    }
}
