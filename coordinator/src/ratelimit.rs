//! Per-peer rate limits on the API (`swab/_coord/**`): a token bucket per signer, so that one client asking
//! too fast — a script in a loop, a compromised operator laptop, a cell restarting in a loop — is refused
//! without slowing the coordinator or the other clients.
//!
//! The peer is the key that sealed the query, checked before it counts (a forged claim to be an operator
//! cannot use up that operator's budget). Unsealed queries share one bucket. The table is bounded: once it
//! holds [`MAX_PEERS`] signers, a new signer shares the unsealed bucket until an idle one is dropped.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How fast one peer may query the API.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Sustained queries per second.
    pub per_s: f64,
    /// Queries allowed at once after a quiet spell.
    pub burst: f64,
}

impl Default for RateLimit {
    fn default() -> Self {
        RateLimit { per_s: 50.0, burst: 100.0 }
    }
}

/// The most signers tracked at once.
pub const MAX_PEERS: usize = 1024;

/// Who is asking.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Peer {
    /// The public key that sealed the query (verified).
    Signer([u8; 32]),
    /// No valid seal.
    Unsealed,
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// The buckets of every peer.
pub struct Limiter {
    limit: RateLimit,
    buckets: Mutex<HashMap<Peer, Bucket>>,
}

impl Limiter {
    pub fn new(limit: RateLimit) -> Self {
        Limiter { limit, buckets: Mutex::new(HashMap::new()) }
    }

    /// Takes one query from `peer`'s budget at `now`: `Err(wait)` when it has none left, with how long
    /// until it has one again.
    pub fn check(&self, peer: Peer, now: Instant) -> Result<(), Duration> {
        let RateLimit { per_s, burst } = self.limit;
        if per_s.is_nan() || per_s <= 0.0 {
            return Ok(()); // limits off
        }
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let refill =
            |b: &Bucket| (b.tokens + now.saturating_duration_since(b.at).as_secs_f64() * per_s).min(burst);
        let mut peer = peer;
        if !buckets.contains_key(&peer) && buckets.len() >= MAX_PEERS {
            // Drop the buckets that have refilled (their peers were idle): they hold nothing worth keeping.
            buckets.retain(|p, b| *p == Peer::Unsealed || refill(b) < burst);
            if buckets.len() >= MAX_PEERS {
                peer = Peer::Unsealed;
            }
        }
        let b = buckets.entry(peer).or_insert(Bucket { tokens: burst, at: now });
        b.tokens = refill(b);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - b.tokens) / per_s))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limiter(per_s: f64, burst: f64) -> Limiter {
        Limiter::new(RateLimit { per_s, burst })
    }

    #[test]
    fn a_peer_gets_its_burst_then_its_rate() {
        let l = limiter(10.0, 3.0);
        let t0 = Instant::now();
        let a = Peer::Signer([1; 32]);
        for _ in 0..3 {
            assert!(l.check(a, t0).is_ok());
        }
        let wait = l.check(a, t0).unwrap_err();
        assert!((wait.as_secs_f64() - 0.1).abs() < 1e-9, "{wait:?}");
        // 100 ms later one more query is allowed, not two.
        let t1 = t0 + Duration::from_millis(100);
        assert!(l.check(a, t1).is_ok());
        assert!(l.check(a, t1).is_err());
    }

    #[test]
    fn one_peer_flooding_does_not_use_up_another_peers_budget() {
        let l = limiter(1.0, 2.0);
        let t = Instant::now();
        let (a, b) = (Peer::Signer([1; 32]), Peer::Signer([2; 32]));
        while l.check(a, t).is_ok() {}
        assert!(l.check(b, t).is_ok());
        assert!(l.check(Peer::Unsealed, t).is_ok());
    }

    #[test]
    fn the_table_is_bounded_and_overflow_signers_share_the_unsealed_bucket() {
        let l = limiter(1.0, 1.0);
        let t = Instant::now();
        for i in 0..MAX_PEERS {
            let mut k = [0u8; 32];
            k[..8].copy_from_slice(&(i as u64).to_le_bytes());
            assert!(l.check(Peer::Signer(k), t).is_ok());
        }
        // The table is full of signers that have spent their budget: a new one is counted as unsealed.
        assert!(l.check(Peer::Signer([0xff; 32]), t).is_ok());
        assert!(l.check(Peer::Signer([0xfe; 32]), t).is_err(), "the shared bucket is spent");
        assert!(l.check(Peer::Unsealed, t).is_err());
        assert!(l.buckets.lock().unwrap().len() <= MAX_PEERS + 1);
        // Once the first signers are idle long enough to refill, their buckets are dropped for new ones.
        let later = t + Duration::from_secs(5);
        assert!(l.check(Peer::Signer([0xfd; 32]), later).is_ok());
        assert!(l.buckets.lock().unwrap().contains_key(&Peer::Signer([0xfd; 32])));
    }
}
