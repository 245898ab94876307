//! The agent's identity, capabilities and timings on the fleet ([`AgentConfig`]), checked before the link
//! declares anything.

use std::path::PathBuf;
use std::time::Duration;

use ed25519_dalek::{SigningKey, VerifyingKey};
use swab_common::proto;

use super::error::ConfigError;

/// The agent's identity, capabilities and timings.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct AgentConfig {
    pub plant: String,
    pub cell: String,
    pub tool_type: String,
    /// Site ids this cell can reach.
    pub sites: Vec<String>,
    pub state_dir: PathBuf,
    pub queue_capacity: usize,
    /// The coordinator's public key, pinned: it signs the bundles and seals every assignment,
    /// acknowledgement and reply; nothing else is believed.
    pub pinned_key: VerifyingKey,
    /// This cell's own key: it seals everything the cell sends (status, results, learning statistics,
    /// replies). Its public half is what the coordinator enrols the cell with.
    pub identity: SigningKey,
    pub status_period: Duration,
    pub outbox_retry: Duration,
    pub bundle_poll: Duration,
    /// How long to wait at start for the coordinator's reconciliation before running autonomously.
    pub reconcile_timeout: Duration,
    pub query_timeout: Duration,
    /// On a graceful stop, how long the swab in flight may go on before it is retracted (default 20 s,
    /// well inside systemd's stop timeout; a real swab takes about 95 s, a simulated one well under 1 s).
    pub stop_timeout: Duration,
    /// On a graceful stop, how long the link waits for the coordinator to acknowledge the outbox once the
    /// worker is done; what is still unacknowledged stays on disk and is sent at the next start.
    pub stop_flush: Duration,
    /// A queued offer accepted longer ago than this is confirmed with the coordinator (a reconcile) right
    /// before it starts, and waits while the coordinator does not answer: a cell that was paused or cut
    /// off never swabs a task the coordinator meanwhile gave to another cell. Default 5 s, below the
    /// Zenoh lease (10 s) after which the coordinator takes a silent cell's unstarted tasks back.
    pub offer_recheck: Duration,
    /// Where the executor writes `<task>.mcap` recordings, served on `swab/<p>/<c>/recordings/<task>`
    /// (default `<state_dir>/recordings`, as `swab-agent run` records).
    pub recordings_dir: PathBuf,
}

impl AgentConfig {
    /// A config with the default timings (status 1 Hz, outbox retry 500 ms, bundle poll 5 s, stop timeout
    /// 20 s, stop flush 3 s).
    pub fn new(
        plant: &str,
        cell: &str,
        tool_type: &str,
        sites: Vec<String>,
        state_dir: PathBuf,
        pinned_key: VerifyingKey,
        identity: SigningKey,
    ) -> Self {
        AgentConfig {
            plant: plant.into(),
            cell: cell.into(),
            tool_type: tool_type.into(),
            sites,
            recordings_dir: state_dir.join("recordings"),
            state_dir,
            queue_capacity: 64,
            pinned_key,
            identity,
            status_period: Duration::from_secs(1),
            outbox_retry: Duration::from_millis(500),
            bundle_poll: Duration::from_secs(5),
            reconcile_timeout: Duration::from_secs(2),
            query_timeout: Duration::from_secs(2),
            stop_timeout: Duration::from_secs(20),
            stop_flush: Duration::from_secs(3),
            offer_recheck: Duration::from_secs(5),
        }
    }

    pub(super) fn validate(&self) -> Result<(), ConfigError> {
        proto::validate_id("plant", &self.plant)?;
        proto::validate_id("cell", &self.cell)?;
        proto::validate_id("tool_type", &self.tool_type)?;
        for s in &self.sites {
            proto::validate_id("sites[]", s)?;
        }
        if self.queue_capacity == 0 {
            return Err(ConfigError::ZeroQueueCapacity);
        }
        if self.status_period.is_zero() || self.outbox_retry.is_zero() || self.bundle_poll.is_zero() {
            return Err(ConfigError::ZeroPeriod);
        }
        Ok(())
    }
}
