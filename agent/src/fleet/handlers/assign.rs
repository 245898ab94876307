//! The assignment queryable: a task offered by a coordinator is checked (cell, fault, site, bundle,
//! duplicate, queue room) and either persisted in the queue or refused with the reason, always answered.

use swab_common::bundle::BundlePayload;
use swab_common::proto::{
    self, AssignDecision, AssignReply, AssignRequest, ProtoError, Refusal, SealContext, TaskAssignment,
    PROTO_VERSION,
};
use zenoh::bytes::Encoding;
use zenoh::query::Query;

use crate::fleet::error::HandlerError;
use crate::fleet::link::{Inbound, Link};
use crate::fleet::now_ms;
use crate::fleet::shared::{lock, Shared};

/// An assignment query, its task parsed (or the idempotency key a malformed one still names).
pub(crate) struct Assign {
    query: Query,
    task: Result<TaskAssignment, (String, ProtoError)>,
}

impl Assign {
    pub fn parse(query: Query) -> Self {
        let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        Assign { task: parse_task(&bytes), query }
    }

    /// The task's idempotency key, when the request names one.
    pub fn task(&self) -> Option<&str> {
        let key = match &self.task {
            Ok(t) => t.idempotency_key.as_str(),
            Err((key, _)) => key.as_str(),
        };
        (!key.is_empty()).then_some(key)
    }

    /// Decides, answers the query (sealed for it), and asks for a status publish; the answer goes out even
    /// when the request is malformed or cannot be persisted (then refused, and the error returned for the
    /// log). An offer not sealed by the pinned coordinator key is never answered nor queued.
    pub async fn apply<P: BundlePayload>(self, link: &mut Link<P>) -> Result<(), HandlerError> {
        let inbound = Inbound::of_query(&self.query);
        let seal = link.check_coordinator_seal(SealContext::Query(&inbound.key), &inbound)?;
        let (key, decided) = match self.task {
            Ok(task) => (task.idempotency_key.clone(), decide(&link.shared, task)),
            Err((key, e)) => (key, Err(HandlerError::malformed("assignment request")(e))),
        };
        let decision = match &decided {
            Ok(d) => d.clone(),
            Err(e) => AssignDecision::Refused(refusal(e)),
        };
        let cfg = &link.shared.cfg;
        match &decision {
            AssignDecision::Accepted { duplicate: false, queue_len } => {
                tracing::info!(plant = %cfg.plant, cell = %cfg.cell, task = %key, queue_len, "task received and queued")
            }
            AssignDecision::Accepted { duplicate: true, .. } => {
                tracing::debug!(plant = %cfg.plant, cell = %cfg.cell, task = %key, "task offered again (already held)")
            }
            AssignDecision::Refused(why) => {
                tracing::info!(plant = %cfg.plant, cell = %cfg.cell, task = %key, "task refused: {why:?}")
            }
        }
        let reply = proto::encode(&AssignReply { proto: PROTO_VERSION, idempotency_key: key, decision });
        let (attachment, _) =
            link.seal(SealContext::Reply { key: &inbound.key, request_seq: seal.seq }, &reply);
        let sent = self
            .query
            .reply(self.query.key_expr().clone(), reply)
            .encoding(Encoding::APPLICATION_JSON)
            .attachment(attachment)
            .await;
        link.publish_status = true;
        decided?;
        sent.map_err(HandlerError::Reply)
    }
}

/// The request's task, or the idempotency key a malformed request still names (empty when none).
fn parse_task(bytes: &[u8]) -> Result<TaskAssignment, (String, ProtoError)> {
    proto::decode::<AssignRequest>(bytes).map(|r| r.task).map_err(|e| {
        let key = serde_json::from_slice::<serde_json::Value>(bytes)
            .ok()
            .and_then(|v| v["task"]["idempotency_key"].as_str().map(String::from))
            .unwrap_or_default();
        (key, e)
    })
}

/// The refusal a failed request is answered with.
fn refusal(e: &HandlerError) -> Refusal {
    match e {
        HandlerError::Malformed { source, .. } => Refusal::Malformed { detail: source.to_string() },
        HandlerError::State(e) => Refusal::Faulted { fault: format!("cannot persist the task: {e}") },
        HandlerError::Reply(e) => Refusal::Faulted { fault: e.to_string() },
        HandlerError::Seal(e) => Refusal::Malformed { detail: e.to_string() },
    }
}

/// The decision for one well-formed task; an error only when accepting it could not be persisted.
fn decide<P: BundlePayload>(
    shared: &Shared<P>,
    task: TaskAssignment,
) -> Result<AssignDecision, HandlerError> {
    let cfg = &shared.cfg;
    let refused = |r| Ok(AssignDecision::Refused(r));
    if task.plant != cfg.plant || task.cell != cfg.cell {
        return refused(Refusal::WrongCell { plant: task.plant, cell: task.cell });
    }
    // An offer that reaches the cell after its deadline (a paused cell, a slow link): the coordinator has
    // stopped waiting for the answer and may give the task to another cell.
    if let Some(deadline_ms) = task.offer_deadline_ms {
        let now_ms = now_ms();
        if now_ms > deadline_ms {
            return refused(Refusal::Expired { deadline_ms, now_ms });
        }
    }
    if let Some(latched) = lock(&shared.fault).clone() {
        return refused(Refusal::Faulted { fault: latched.fault });
    }
    if !cfg.sites.contains(&task.site.id) {
        return refused(Refusal::UnknownSite { site_id: task.site.id });
    }
    {
        let b = lock(&shared.bundles);
        let have = b.newest().map(|v| v.manifest.version);
        let ok = task.tool_type == cfg.tool_type
            && have.is_some_and(|h| task.min_bundle_version.is_none_or(|m| h >= m));
        if !ok {
            return refused(Refusal::BundleMissing {
                tool_type: task.tool_type,
                required: task.min_bundle_version,
                have,
            });
        }
    }
    let mut s = lock(&shared.state);
    if s.knows(&task.idempotency_key) {
        return Ok(AssignDecision::Accepted { queue_len: s.queue_len(), duplicate: true });
    }
    if s.queue_len() >= cfg.queue_capacity {
        return refused(Refusal::Busy { queue_len: s.queue_len(), capacity: cfg.queue_capacity });
    }
    if shared.aborting() || shared.graceful.load(std::sync::atomic::Ordering::SeqCst) {
        return refused(Refusal::Faulted { fault: "agent stopping: it takes no new task".into() });
    }
    s.enqueue(task, now_ms())?;
    shared.wake.notify_all();
    Ok(AssignDecision::Accepted { queue_len: s.queue_len(), duplicate: false })
}

#[cfg(test)]
pub(in crate::fleet) mod tests {
    use std::sync::Arc;

    use ed25519_dalek::SigningKey;
    use serde::{Deserialize, Serialize};
    use swab_common::bundle::{BundleSpec, SignedBundle};

    use super::*;
    use crate::fleet::durable::DurableState;
    use crate::fleet::shared::Bundles;
    use crate::fleet::{now_s, AgentConfig};

    #[derive(Serialize, Deserialize)]
    pub(in crate::fleet) struct Gain(f64);

    impl BundlePayload for Gain {
        const PAYLOAD_TYPE: &'static str = "gain/1";
        fn validate(&self) -> Result<(), String> {
            Ok(())
        }
    }

    use crate::fleet::durable::tests::task;

    /// A cell `p/c` with tool `sponge`, site `s`, and a verified bundle v1.
    pub(in crate::fleet) fn shared(dir: &std::path::Path) -> Shared<Gain> {
        let key = SigningKey::from_bytes(&[7; 32]);
        let cfg = AgentConfig::new(
            "p",
            "c",
            "sponge",
            vec!["s".into()],
            dir.to_path_buf(),
            key.verifying_key(),
            SigningKey::from_bytes(&[8; 32]),
        );
        let spec = BundleSpec {
            tool_type: "sponge".into(),
            version: 1,
            created_unix_s: now_s() - 10,
            expires_unix_s: now_s() + 3600,
        };
        let signed = SignedBundle::create(&Gain(0.5), &spec, &key).unwrap();
        let verified = signed.verify::<Gain>(&key.verifying_key(), None, "sponge", now_s()).unwrap();
        let bundles =
            Bundles { current: Some((Arc::new(verified), Vec::new())), pending: None, refusal: None };
        Shared::new(cfg, DurableState::open(dir, now_ms()).unwrap(), bundles)
    }

    #[test]
    fn a_malformed_request_is_refused_under_the_key_it_names() {
        let (key, e) = parse_task(br#"{"proto":1,"task":{"idempotency_key":"k-1"}}"#).unwrap_err();
        assert_eq!(key, "k-1");
        let refused = refusal(&HandlerError::malformed("assignment request")(e));
        assert!(matches!(refused, Refusal::Malformed { .. }), "{refused:?}");
        assert_eq!(parse_task(b"not json").unwrap_err().0, "");
    }

    #[test]
    fn decisions_keep_their_order_and_a_failed_persist_is_a_refusal_not_a_stop() {
        let dir = tempfile::tempdir().unwrap();
        let s = shared(dir.path());
        let mut other = task(0);
        other.cell = "c9".into();
        assert!(matches!(decide(&s, other), Ok(AssignDecision::Refused(Refusal::WrongCell { .. }))));
        let mut far = task(0);
        far.site.id = "s9".into();
        assert!(matches!(decide(&s, far), Ok(AssignDecision::Refused(Refusal::UnknownSite { .. }))));
        let mut newer = task(0);
        newer.min_bundle_version = Some(2);
        assert!(matches!(decide(&s, newer), Ok(AssignDecision::Refused(Refusal::BundleMissing { .. }))));
        let mut late = task(0);
        late.offer_deadline_ms = Some(now_ms() - 1);
        assert!(matches!(decide(&s, late), Ok(AssignDecision::Refused(Refusal::Expired { .. }))));
        let mut in_time = task(0);
        in_time.offer_deadline_ms = Some(now_ms() + 60_000);
        assert!(matches!(
            decide(&s, in_time),
            Ok(AssignDecision::Accepted { queue_len: 1, duplicate: false })
        ));
        assert!(matches!(decide(&s, task(0)), Ok(AssignDecision::Accepted { duplicate: true, .. })));

        // The queue directory gone: the task cannot be persisted, so it is refused with the reason.
        std::fs::remove_dir_all(dir.path().join("queue")).unwrap();
        let failed = decide(&s, task(1)).unwrap_err();
        assert!(matches!(failed, HandlerError::State(_)), "{failed:?}");
        let refused = refusal(&failed);
        assert!(
            matches!(&refused, Refusal::Faulted { fault } if fault.starts_with("cannot persist the task")),
            "{refused:?}"
        );
        // The state stays usable: the next request is decided as usual.
        std::fs::create_dir_all(dir.path().join("queue")).unwrap();
        assert!(matches!(
            decide(&s, task(1)),
            Ok(AssignDecision::Accepted { queue_len: 2, duplicate: false })
        ));
    }
}
