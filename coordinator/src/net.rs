//! Zenoh session configs: peers with multicast scouting off, listening and connecting on given endpoints.

use crate::CoordError;

/// A peer config listening on `listen` and connecting to `connect` (e.g. `tcp/127.0.0.1:7447`), with
/// multicast and gossip scouting off so that only the given endpoints are ever contacted.
pub fn peer_config(listen: &[String], connect: &[String]) -> Result<zenoh::Config, CoordError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|source| CoordError::ZenohConfig { key: k.into(), value: v, source })
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", serde_json::to_string(listen).unwrap_or_default())?;
    set(&mut c, "connect/endpoints", serde_json::to_string(connect).unwrap_or_default())?;
    Ok(c)
}

/// Opens a session with [`peer_config`].
pub async fn open_peer(listen: &[String], connect: &[String]) -> Result<zenoh::Session, CoordError> {
    zenoh::open(peer_config(listen, connect)?).await.map_err(CoordError::zenoh("opening a peer session"))
}
