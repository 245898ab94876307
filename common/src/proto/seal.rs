//! Who sent a message: an ed25519 seal carried in the Zenoh attachment beside an unchanged payload.
//!
//! Every message that changes state (assignments, acknowledgements, reconciliation replies, bundle
//! announcements from the coordinator; status, results, learning statistics, assignment replies and
//! reconciliation queries from a cell; a plant manager's commands) carries a [`SEAL_LEN`]-byte attachment:
//!
//! | bytes   | field                                                        |
//! |---------|--------------------------------------------------------------|
//! | 0       | format, [`SEAL_FORMAT`]                                      |
//! | 1..33   | the signer's ed25519 public key                              |
//! | 33..41  | `seq`, u64 little-endian: strictly increasing per signer and context |
//! | 41..49  | `sent_ms`, u64 little-endian: the sender's Unix time, ms     |
//! | 49..113 | ed25519 signature of SHA-256(domain, context, seq, sent_ms, payload) |
//!
//! The *context* binds the signature to where the message goes: a put's key expression
//! ([`SealContext::Put`]), a query's ([`SealContext::Query`]), or a reply's key expression with the sequence number
//! of the query it answers ([`SealContext::Reply`]), so a seal cannot be moved to another cell's key, and a
//! recorded reply cannot answer a later query.
//!
//! A seal proves only which key signed; the receiver decides whether that key may say this: the coordinator's
//! key (pinned by the cells, the same trust root as bundles) for what the coordinator says, the cell's
//! enrolled key for what a cell says. [`ReplayGuard`] refuses a sequence number not above the last one seen
//! from the same signer on the same context, and a message whose clock is further than its window from the
//! receiver's (which bounds what a replay can do after the receiver restarts and forgets its high-water
//! marks; it asks for clocks within [`DEFAULT_REPLAY_WINDOW_MS`] of each other, which NTP gives).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use sha2::{Digest, Sha256};

/// The seal layout this build reads and writes.
pub const SEAL_FORMAT: u8 = 1;
/// Length of a seal attachment.
pub const SEAL_LEN: usize = 1 + 32 + 8 + 8 + 64;
/// Domain separation: a seal's signature can be mistaken for no other signature of the same key (bundle
/// manifests use another).
const DOMAIN: &[u8] = b"swabfleet-message-seal-v1\n";
/// How far a message's clock may be from the receiver's, ms.
pub const DEFAULT_REPLAY_WINDOW_MS: u64 = 5 * 60 * 1000;

/// Where a sealed message goes.
#[derive(Debug, Clone, Copy)]
pub enum SealContext<'a> {
    /// A put on this key expression.
    Put(&'a str),
    /// A query on this key expression.
    Query(&'a str),
    /// A reply on this key expression to the query sealed with sequence number `request_seq`.
    Reply { key: &'a str, request_seq: u64 },
}

impl SealContext<'_> {
    fn absorb(&self, h: &mut Sha256) {
        let (tag, key, seq): (&[u8], &str, u64) = match *self {
            SealContext::Put(k) => (b"put", k, 0),
            SealContext::Query(k) => (b"query", k, 0),
            SealContext::Reply { key, request_seq } => (b"reply", key, request_seq),
        };
        h.update(tag);
        h.update((key.len() as u64).to_le_bytes());
        h.update(key.as_bytes());
        h.update(seq.to_le_bytes());
    }

    /// The key the replay guard tracks sequence numbers under.
    fn replay_key(&self) -> String {
        match *self {
            SealContext::Put(k) => format!("put:{k}"),
            SealContext::Query(k) => format!("query:{k}"),
            SealContext::Reply { key, .. } => format!("reply:{key}"),
        }
    }
}

/// Why a message's seal was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SealError {
    #[error("the message is unsigned (no seal attachment); every state-changing message must be sealed")]
    Missing,
    #[error("the seal attachment is malformed: {0}")]
    Malformed(String),
    #[error("the seal's signature does not match the message (tampered, or sealed for another key)")]
    BadSignature,
    #[error("sealed by key {found}, which may not send this (expected {expected})")]
    WrongSigner { expected: String, found: String },
    #[error("sealed by key {0}, which is not enrolled")]
    Unknown(String),
    #[error(
        "replayed or reordered: sequence {seq} is not above {last}, the last seen from this sender here"
    )]
    Replayed { seq: u64, last: u64 },
    #[error(
        "sent at {sent_ms} ms, {skew_ms} ms from this clock (more than {window_ms} ms): a replay, or the two \
         clocks disagree (check NTP on both hosts)"
    )]
    OutOfWindow { sent_ms: u64, skew_ms: u64, window_ms: u64 },
}

/// A verified seal: who signed, and when by their clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seal {
    pub signer: VerifyingKey,
    pub seq: u64,
    pub sent_ms: u64,
}

impl Seal {
    /// The short key id of the signer (as bundles name their signer).
    pub fn signer_id(&self) -> String {
        crate::bundle::key_id(&self.signer)
    }

    /// Checks that the signer is `expected`.
    pub fn expect_signer(&self, expected: &VerifyingKey) -> Result<(), SealError> {
        if &self.signer == expected {
            Ok(())
        } else {
            Err(SealError::WrongSigner { expected: crate::bundle::key_id(expected), found: self.signer_id() })
        }
    }
}

fn digest(context: &SealContext<'_>, seq: u64, sent_ms: u64, payload: &[u8]) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(DOMAIN);
    context.absorb(&mut h);
    h.update(seq.to_le_bytes());
    h.update(sent_ms.to_le_bytes());
    h.update(payload);
    h.finalize().into()
}

/// Seals messages with one key; sequence numbers are strictly increasing for the sealer's lifetime and,
/// as they start from the clock in microseconds, across restarts too.
#[derive(Debug)]
pub struct Sealer {
    key: SigningKey,
    last_seq: AtomicU64,
}

impl Sealer {
    pub fn new(key: SigningKey) -> Self {
        Sealer { key, last_seq: AtomicU64::new(0) }
    }

    pub fn verifying_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    /// The seal attachment of `payload` sent to `context` at `now_ms`, and its sequence number.
    pub fn seal(&self, context: SealContext<'_>, payload: &[u8], now_ms: u64) -> (Vec<u8>, u64) {
        let floor = now_ms.saturating_mul(1000);
        let prev = self
            .last_seq
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |last| Some(last.saturating_add(1).max(floor)))
            .unwrap_or_default();
        let seq = prev.saturating_add(1).max(floor);
        let sig: Signature = self.key.sign(&digest(&context, seq, now_ms, payload));
        let mut out = Vec::with_capacity(SEAL_LEN);
        out.push(SEAL_FORMAT);
        out.extend_from_slice(self.key.verifying_key().as_bytes());
        out.extend_from_slice(&seq.to_le_bytes());
        out.extend_from_slice(&now_ms.to_le_bytes());
        out.extend_from_slice(&sig.to_bytes());
        (out, seq)
    }
}

/// Verifies the seal `attachment` of `payload` sent to `context`: the signature is the embedded key's.
/// Whether that key may send this is the caller's question ([`Seal::expect_signer`]).
pub fn unseal(
    attachment: Option<&[u8]>,
    context: SealContext<'_>,
    payload: &[u8],
) -> Result<Seal, SealError> {
    let a = attachment.ok_or(SealError::Missing)?;
    if a.len() != SEAL_LEN {
        return Err(SealError::Malformed(format!("{} bytes, a seal has {SEAL_LEN}", a.len())));
    }
    if a[0] != SEAL_FORMAT {
        return Err(SealError::Malformed(format!("format {}, this build reads {SEAL_FORMAT}", a[0])));
    }
    let signer_bytes: [u8; 32] = a[1..33].try_into().unwrap_or([0; 32]);
    let signer = VerifyingKey::from_bytes(&signer_bytes)
        .map_err(|_| SealError::Malformed("the signer is not an ed25519 public key".into()))?;
    let seq = u64::from_le_bytes(a[33..41].try_into().unwrap_or_default());
    let sent_ms = u64::from_le_bytes(a[41..49].try_into().unwrap_or_default());
    let sig_bytes: [u8; 64] = a[49..113].try_into().unwrap_or([0; 64]);
    let sig = Signature::from_bytes(&sig_bytes);
    signer.verify(&digest(&context, seq, sent_ms, payload), &sig).map_err(|_| SealError::BadSignature)?;
    Ok(Seal { signer, seq, sent_ms })
}

/// Refuses replayed and stale messages: per signer and context, each sequence number must be above the last
/// one accepted, and the sender's clock within a window of the receiver's. Its memory is bounded by the
/// number of (signer, context) pairs, which the caller bounds by checking the signer first.
#[derive(Debug)]
pub struct ReplayGuard {
    window_ms: u64,
    last: HashMap<([u8; 32], String), u64>,
    /// For [`ReplayGuard::check_once`]: (signer, seq) seen within the window, with their `sent_ms`.
    seen: HashMap<([u8; 32], u64), u64>,
}

impl Default for ReplayGuard {
    fn default() -> Self {
        ReplayGuard::new(DEFAULT_REPLAY_WINDOW_MS)
    }
}

impl ReplayGuard {
    pub fn new(window_ms: u64) -> Self {
        ReplayGuard { window_ms, last: HashMap::new(), seen: HashMap::new() }
    }

    /// Accepts `seal` once within the window, in any order: for senders that may run several processes at
    /// once under one key (an operator's commands), where sequence numbers need not arrive in order.
    pub fn check_once(&mut self, seal: &Seal, now_ms: u64) -> Result<(), SealError> {
        let skew_ms = now_ms.abs_diff(seal.sent_ms);
        if skew_ms > self.window_ms {
            return Err(SealError::OutOfWindow { sent_ms: seal.sent_ms, skew_ms, window_ms: self.window_ms });
        }
        let window = self.window_ms;
        self.seen.retain(|_, sent| now_ms.abs_diff(*sent) <= window);
        if self.seen.insert((seal.signer.to_bytes(), seal.seq), seal.sent_ms).is_some() {
            return Err(SealError::Replayed { seq: seal.seq, last: seal.seq });
        }
        Ok(())
    }

    /// Accepts `seal` on `context` at `now_ms` (and remembers it), or says why not.
    pub fn check(&mut self, seal: &Seal, context: SealContext<'_>, now_ms: u64) -> Result<(), SealError> {
        let skew_ms = now_ms.abs_diff(seal.sent_ms);
        if skew_ms > self.window_ms {
            return Err(SealError::OutOfWindow { sent_ms: seal.sent_ms, skew_ms, window_ms: self.window_ms });
        }
        let slot = self.last.entry((seal.signer.to_bytes(), context.replay_key())).or_insert(0);
        if seal.seq <= *slot {
            return Err(SealError::Replayed { seq: seal.seq, last: *slot });
        }
        *slot = seal.seq;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 1_800_000_000_000;

    fn sealer(b: u8) -> Sealer {
        Sealer::new(SigningKey::from_bytes(&[b; 32]))
    }

    #[test]
    fn a_seal_verifies_and_names_its_signer() {
        let s = sealer(1);
        let (a, seq) = s.seal(SealContext::Put("swab/p/c/result"), b"{}", NOW);
        assert_eq!(a.len(), SEAL_LEN);
        let seal = unseal(Some(&a), SealContext::Put("swab/p/c/result"), b"{}").unwrap();
        assert_eq!((seal.signer, seal.seq, seal.sent_ms), (s.verifying_key(), seq, NOW));
        assert!(seal.expect_signer(&s.verifying_key()).is_ok());
        assert!(matches!(seal.expect_signer(&sealer(2).verifying_key()), Err(SealError::WrongSigner { .. })));
    }

    #[test]
    fn a_seal_does_not_move_to_another_payload_key_kind_or_request() {
        let s = sealer(1);
        let (a, _) = s.seal(SealContext::Put("swab/p/c2/result"), b"body", NOW);
        let bad = |ctx: SealContext<'_>, payload: &[u8]| unseal(Some(&a), ctx, payload);
        assert_eq!(bad(SealContext::Put("swab/p/c2/result"), b"bodY"), Err(SealError::BadSignature));
        assert_eq!(bad(SealContext::Put("swab/p/c1/result"), b"body"), Err(SealError::BadSignature));
        assert_eq!(bad(SealContext::Query("swab/p/c2/result"), b"body"), Err(SealError::BadSignature));
        let (r, _) = s.seal(SealContext::Reply { key: "k", request_seq: 7 }, b"x", NOW);
        assert!(unseal(Some(&r), SealContext::Reply { key: "k", request_seq: 7 }, b"x").is_ok());
        assert_eq!(
            unseal(Some(&r), SealContext::Reply { key: "k", request_seq: 8 }, b"x"),
            Err(SealError::BadSignature)
        );
    }

    #[test]
    fn a_forged_seal_under_someone_elses_key_fails() {
        // The attacker copies the victim's public key into a seal signed with its own key.
        let (victim, attacker) = (sealer(1), sealer(2));
        let (mut a, _) = attacker.seal(SealContext::Put("k"), b"x", NOW);
        a[1..33].copy_from_slice(victim.verifying_key().as_bytes());
        assert_eq!(unseal(Some(&a), SealContext::Put("k"), b"x"), Err(SealError::BadSignature));
    }

    #[test]
    fn missing_and_malformed_seals_are_named() {
        assert_eq!(unseal(None, SealContext::Put("k"), b"x"), Err(SealError::Missing));
        assert!(matches!(unseal(Some(b"short"), SealContext::Put("k"), b"x"), Err(SealError::Malformed(_))));
        let (mut a, _) = sealer(1).seal(SealContext::Put("k"), b"x", NOW);
        a[0] = 9;
        assert!(matches!(unseal(Some(&a), SealContext::Put("k"), b"x"), Err(SealError::Malformed(_))));
    }

    #[test]
    fn sequence_numbers_increase_even_when_the_clock_does_not() {
        let s = sealer(1);
        let seqs: Vec<u64> = (0..5).map(|_| s.seal(SealContext::Put("k"), b"", NOW).1).collect();
        assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
        // A restarted sender starts above what it sent before, from its clock.
        let later = sealer(1).seal(SealContext::Put("k"), b"", NOW + 1).1;
        assert!(later > seqs[4]);
    }

    #[test]
    fn the_guard_refuses_replays_and_stale_messages_per_context() {
        let s = sealer(1);
        let mut g = ReplayGuard::new(60_000);
        let open = |a: &[u8], ctx| unseal(Some(a), ctx, b"m").unwrap();
        let (a1, _) = s.seal(SealContext::Put("a"), b"m", NOW);
        let (b1, _) = s.seal(SealContext::Put("b"), b"m", NOW);
        let (a2, _) = s.seal(SealContext::Put("a"), b"m", NOW);
        let seal_a1 = open(&a1, SealContext::Put("a"));
        assert!(g.check(&seal_a1, SealContext::Put("a"), NOW).is_ok());
        assert!(g.check(&open(&a2, SealContext::Put("a")), SealContext::Put("a"), NOW).is_ok());
        // Another context has its own high-water mark: b1 was sealed before a2 but arrives after it.
        assert!(g.check(&open(&b1, SealContext::Put("b")), SealContext::Put("b"), NOW).is_ok());
        assert!(matches!(g.check(&seal_a1, SealContext::Put("a"), NOW), Err(SealError::Replayed { .. })));
        // check_once: any order, but each seal once.
        let (q1, _) = s.seal(SealContext::Query("q"), b"m", NOW);
        let (q2, _) = s.seal(SealContext::Query("q"), b"m", NOW);
        let (s1, s2) = (open(&q1, SealContext::Query("q")), open(&q2, SealContext::Query("q")));
        assert!(g.check_once(&s2, NOW).is_ok() && g.check_once(&s1, NOW).is_ok());
        assert!(matches!(g.check_once(&s1, NOW), Err(SealError::Replayed { .. })));
        let (old, _) = s.seal(SealContext::Put("c"), b"m", NOW - 61_000);
        assert!(matches!(
            g.check(&open(&old, SealContext::Put("c")), SealContext::Put("c"), NOW),
            Err(SealError::OutOfWindow { .. })
        ));
    }
}
