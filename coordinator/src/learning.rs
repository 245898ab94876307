//! Fleet learning and canary rollout.
//!
//! 1. Cells publish, after each swab, the EDMD statistics of what they saw ([`swab_common::region_stats`]).
//!    [`ingest`] checks them against the tool type's current model set (same lifting, known regions,
//!    finite sums) and merges them, once per attempt, into a *training* or a *held-out* pool (every
//!    `held_out_every`-th swab, chosen by a hash of its idempotency key, is held out).
//! 2. When the training pool has grown by `refit_after_samples` transitions since the last refit and no
//!    rollout is under way, [`maybe_refit`] refits every region with enough data, re-solves its LQR, keeps a
//!    region's new model only where its held-out one-step force residual is no worse, validates the whole
//!    set (closed-loop spectral radius included), signs it and starts a canary on one live cell.
//! 3. [`on_result`] watches the canary cell's results with the new version: after `canary_results` complete
//!    swabs it compares their mean force RMSE with the fleet's recent mean (the baseline taken when the
//!    canary started) and promotes the bundle to every cell, or rolls it back — re-issuing the previous
//!    payload under a new version, since cells never accept a lower one. An incomplete canary swab rolls
//!    back at once. The plant manager can still promote or roll back by hand (`swabctl bundles`).

use ed25519_dalek::SigningKey;
use std::sync::Arc;

use swab_common::bundle::{BundlePayload, BundleSpec, SignedBundle};
use swab_common::models::CellModelSet;
use swab_common::proto::{self, BundleAnnouncement, CellId, LearningStats, ResultReport, PROTO_VERSION};
use swab_common::region_stats::compact::digest_hex;
use swab_common::region_stats::{
    lifting_digest, refit, CompactLearning, LearningError, RefitOptions, SwabLearning,
};
use swab_common::twin::{self, TwinConfig};

use crate::store::{CurrentSet, Pool, RolloutRow, RolloutState, Store};
use crate::CoordError;

/// Settings of fleet learning and rollout.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct LearningConfig {
    pub enabled: bool,
    /// New training transitions (500 Hz control cycles in contact) between refits.
    pub refit_after_samples: u64,
    pub refit: RefitOptions,
    /// One swab in this many goes to the held-out pool.
    pub held_out_every: u64,
    /// Complete canary swabs needed before deciding.
    pub canary_results: usize,
    /// Promote when the canary's mean force RMSE is at most baseline x (1 + this).
    pub regression_tolerance: f64,
    /// How many of the fleet's recent results make the baseline.
    pub baseline_results: usize,
    /// Lifetime of a refitted bundle, s.
    pub bundle_lifetime_s: i64,
    /// The closed-loop twin every refit must pass before it is signed ([`swab_common::twin`]).
    pub twin: TwinConfig,
    /// After a rollback, the training pool must have grown by this fraction of the pool the rolled-back
    /// refit came from before the next refit (the same pool refits into nearly the same set).
    pub regrow_after_rollback: f64,
}

impl Default for LearningConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            refit_after_samples: 100_000,
            refit: RefitOptions::default(),
            held_out_every: 4,
            canary_results: 2,
            regression_tolerance: 0.10,
            baseline_results: 20,
            bundle_lifetime_s: 30 * 24 * 3600,
            twin: TwinConfig::default(),
            regrow_after_rollback: 0.5,
        }
    }
}

fn req(e: impl std::fmt::Display) -> CoordError {
    CoordError::Request(e.to_string())
}

/// The tool type's current model set and its lifting's digest, parsed once per version; `None` when the
/// current bundle is not a Koopman model set (or there is none).
fn current_set(store: &mut Store, tool_type: &str) -> Result<Option<CurrentSet>, CoordError> {
    let Some(version) = store.current_version(tool_type)? else { return Ok(None) };
    if let Some(c) = store.cached_set(tool_type, version) {
        return Ok(Some(c));
    }
    let Some(row) = store.current_bundle(tool_type)? else { return Ok(None) };
    let b = SignedBundle::from_json(&row.envelope).map_err(req)?;
    if b.manifest.payload_type != CellModelSet::PAYLOAD_TYPE {
        return Ok(None);
    }
    let set: CellModelSet = serde_json::from_str(&b.payload).map_err(req)?;
    let lifting_sha256 = lifting_digest(&set);
    let current = CurrentSet {
        tool_type: tool_type.to_string(),
        version: row.listing.version,
        lifting_hex: digest_hex(&lifting_sha256),
        lifting_sha256,
        set: Arc::new(set),
    };
    store.cache_set(current.clone());
    Ok(Some(current))
}

/// Merges one swab's statistics; false when they were seen before or do not apply (no model set). The
/// compact sums are decoded once, checked against the current set's lifting, added to the pool in memory
/// and stored as received ([`crate::store`]'s pools).
pub fn ingest(
    store: &mut Store,
    cfg: &LearningConfig,
    stats: &LearningStats,
    now_ms: u64,
) -> Result<bool, CoordError> {
    if !cfg.enabled {
        return Ok(false);
    }
    let Some(current) = current_set(store, &stats.tool_type)? else { return Ok(false) };
    let refused = |e: LearningError| {
        req(format!(
            "learning statistics from {}/{} (task {}#{}): {e}",
            stats.plant, stats.cell, stats.task.task_id, stats.task.attempt
        ))
    };
    let compact = CompactLearning::decode(&stats.stats).map_err(&refused)?;
    compact.check(&current.set, &current.lifting_sha256).map_err(refused)?;
    let key = proto::idempotency_key(&stats.task.task_id, stats.task.attempt);
    let pool =
        if proto::stable_hash(&key) % cfg.held_out_every.max(1) == 0 { Pool::HeldOut } else { Pool::Train };
    Ok(store.merge_compact_learning(&key, &current, pool, &compact, &stats.stats, now_ms)?)
}

/// What [`maybe_refit`] did.
#[derive(Debug, Clone)]
pub enum RefitOutcome {
    /// Not yet: too few new samples, a rollout under way, no held-out data, learning off.
    Waiting(String),
    /// Refitted, but no region improved on held-out data or passed the closed-loop twin alone: nothing
    /// rolled out.
    NoImprovement(Vec<swab_common::region_stats::RegionRefit>),
    /// The refitted set failed the closed-loop twin as a whole: never signed.
    TwinRefused(String, Vec<swab_common::region_stats::RegionRefit>),
    /// A canary started: announce it.
    Canary(BundleAnnouncement, Vec<swab_common::region_stats::RegionRefit>),
}

/// Why a refit of `tool_type` would not run now (learning off, no key, a canary under way, too few new
/// transitions, a pool that already refitted into a rolled-back set, no held-out data), or the current set
/// and the training pool's size when it would. Cheap: asked after every ingest.
fn refit_wait(
    store: &mut Store,
    cfg: &LearningConfig,
    key: Option<&SigningKey>,
    tool_type: &str,
) -> Result<Result<(CurrentSet, u64), String>, CoordError> {
    let wait = |s: &str| Ok(Err(s.to_string()));
    if !cfg.enabled {
        return wait("learning is off");
    }
    if key.is_none() {
        return wait("no signing key: refitted bundles cannot be signed");
    }
    if store.active_canary(tool_type)?.is_some() {
        return wait("a canary is under way");
    }
    let Some(current) = current_set(store, tool_type)? else {
        return wait("no current Koopman model set");
    };
    let Some(train_n) = store.pool_learning(&current, Pool::Train)?.map(|l| l.samples()) else {
        return wait("no training statistics yet");
    };
    let last = store.samples_at_refit(tool_type, &current.lifting_hex)?;
    if train_n < last + cfg.refit_after_samples {
        return wait(&format!(
            "{} new transitions of {} needed",
            train_n - last.min(train_n),
            cfg.refit_after_samples
        ));
    }
    if let Some(rolled_back) = store.rolled_back_pool(tool_type)? {
        let needed = (rolled_back as f64 * (1.0 + cfg.regrow_after_rollback)).ceil() as u64;
        if train_n < needed {
            return wait(&format!(
                "a pool of {rolled_back} transitions refitted into a rolled-back set: {train_n} of {needed} needed"
            ));
        }
    }
    if store.pool_learning(&current, Pool::HeldOut)?.is_none() {
        return wait("no held-out statistics yet");
    }
    Ok(Ok((current, train_n)))
}

/// Whether [`maybe_refit`] would refit now: `None` when due, else why not (so that the caller gathers the
/// canary candidates only when they are needed).
pub fn refit_pending(
    store: &mut Store,
    cfg: &LearningConfig,
    key: Option<&SigningKey>,
    tool_type: &str,
) -> Result<Option<String>, CoordError> {
    Ok(refit_wait(store, cfg, key, tool_type)?.err())
}

/// Refits when enough new data arrived, and starts a canary on `canary` (the least loaded live, capable
/// cell, chosen by the caller from `candidates`, in order of preference).
pub fn maybe_refit(
    store: &mut Store,
    cfg: &LearningConfig,
    key: Option<&SigningKey>,
    tool_type: &str,
    candidates: &[CellId],
    now_ms: u64,
) -> Result<RefitOutcome, CoordError> {
    let wait = |s: &str| Ok(RefitOutcome::Waiting(s.to_string()));
    let (current, train_n) = match refit_wait(store, cfg, key, tool_type)? {
        Ok(due) => due,
        Err(why) => return wait(&why),
    };
    let Some(key) = key else { return wait("no signing key: refitted bundles cannot be signed") };
    let (version, base, lifting) = (current.version, current.set.as_ref(), current.lifting_hex.as_str());
    let Some(canary) = candidates.first() else { return wait("no live cell to run a canary") };
    let new_version = store.max_bundle_version(tool_type)? + 1;
    let pooled = |store: &mut Store, pool| -> Result<SwabLearning, CoordError> {
        store.pool_learning(&current, pool)?.cloned().ok_or_else(|| req("learning pool vanished"))
    };
    let (train, held) = (pooled(store, Pool::Train)?, pooled(store, Pool::HeldOut)?);
    let out = refit(base, &train, &held, new_version, &cfg.refit).map_err(req)?;
    store.set_samples_at_refit(tool_type, lifting, train_n)?;
    // Nothing reaches a robot before it passed the closed-loop twin (region by region, then as a set).
    let screened = twin::screen(base, out, &cfg.twin).map_err(req)?;
    if let Some(why) = screened.refusal {
        tracing::warn!("fleet refit {tool_type} v{new_version} refused by the closed-loop twin: {why}");
        return Ok(RefitOutcome::TwinRefused(why, screened.regions));
    }
    let Some(set) = screened.set else { return Ok(RefitOutcome::NoImprovement(screened.regions)) };
    let regions = screened.regions;
    let now_s = (now_ms / 1000) as i64;
    let spec = BundleSpec {
        tool_type: tool_type.into(),
        version: new_version,
        created_unix_s: now_s,
        expires_unix_s: now_s + cfg.bundle_lifetime_s,
    };
    let bundle = SignedBundle::create(&set, &spec, key).map_err(req)?;
    let baseline = store.recent_rmse(tool_type, version, None, None, cfg.baseline_results)?;
    let baseline = (!baseline.is_empty()).then(|| baseline.iter().sum::<f64>() / baseline.len() as f64);
    store.start_canary(
        &crate::core::listing(&bundle),
        &bundle.to_json(),
        version,
        (&canary.plant, &canary.cell),
        baseline,
        train_n,
        now_ms,
    )?;
    tracing::info!(
        "fleet refit {tool_type} v{version} -> v{new_version}; canary on {}/{} (baseline RMSE {baseline:?})",
        canary.plant,
        canary.cell
    );
    let announcement = BundleAnnouncement {
        proto: PROTO_VERSION,
        tool_type: tool_type.into(),
        version: new_version,
        payload_sha256: bundle.manifest.payload_sha256.clone(),
        canary: Some(canary.clone()),
    };
    Ok(RefitOutcome::Canary(announcement, regions))
}

/// Re-issues the payload of `source_version` under a new, higher version and makes it current (cells never
/// accept a lower version, so going back means going forward with the old payload). Returns the new version.
pub fn reissue(
    store: &mut Store,
    key: &SigningKey,
    tool_type: &str,
    source_version: u64,
    now_ms: u64,
) -> Result<u64, CoordError> {
    let envelope = store
        .bundle_envelope(tool_type, source_version)?
        .ok_or_else(|| req(format!("bundle {tool_type} v{source_version} vanished")))?;
    let old = SignedBundle::from_json(&envelope).map_err(req)?;
    let spec = BundleSpec {
        tool_type: tool_type.into(),
        version: store.max_bundle_version(tool_type)? + 1,
        created_unix_s: (now_ms / 1000) as i64,
        expires_unix_s: old.manifest.expires_unix_s,
    };
    let mut b = SignedBundle::from_payload_text(old.payload, &old.manifest.payload_type, &spec, "");
    b.sign(key);
    store.add_bundle(&crate::core::listing(&b), &b.to_json())?;
    store.promote(tool_type, spec.version, now_ms)?;
    Ok(spec.version)
}

/// The rollout decision a result led to.
#[derive(Debug, Clone, PartialEq)]
pub enum RolloutDecision {
    Promoted { tool_type: String, version: u64, note: String },
    RolledBack { tool_type: String, version: u64, reissued: u64, note: String },
}

/// Watches canary results; decides when the canary has run enough swabs (or failed one).
pub fn on_result(
    store: &mut Store,
    cfg: &LearningConfig,
    key: Option<&SigningKey>,
    report: &ResultReport,
    now_ms: u64,
) -> Result<Option<RolloutDecision>, CoordError> {
    let Some(tool_type) = store.task_tool_type(&report.task_id)? else { return Ok(None) };
    let Some(c) = store.active_canary(&tool_type)? else { return Ok(None) };
    if (report.plant.as_str(), report.cell.as_str()) != (c.plant.as_str(), c.cell.as_str())
        || report.bundle_version != Some(c.version)
    {
        return Ok(None);
    }
    let (ok, bad) = store.canary_results(&tool_type, c.version, &c.plant, &c.cell)?;
    let verdict = if let Some(guard) = &report.canary_guard {
        Some((false, format!("canary guard on {}/{}: {guard}", c.plant, c.cell)))
    } else if let Some(reason) = bad.first() {
        Some((false, format!("canary swab incomplete: {reason}")))
    } else if ok.len() >= cfg.canary_results.max(1) {
        let mean = ok.iter().sum::<f64>() / ok.len() as f64;
        Some(match c.baseline_rmse_n {
            Some(b) if mean > b * (1.0 + cfg.regression_tolerance) => (
                false,
                format!(
                    "canary force RMSE {mean:.3} N over {} swabs regressed against the fleet's {b:.3} N",
                    ok.len()
                ),
            ),
            Some(b) => (
                true,
                format!("canary force RMSE {mean:.3} N over {} swabs vs the fleet's {b:.3} N", ok.len()),
            ),
            None => {
                (true, format!("canary force RMSE {mean:.3} N over {} swabs (no fleet baseline)", ok.len()))
            }
        })
    } else {
        None
    };
    let Some((promote, note)) = verdict else { return Ok(None) };
    decide(store, key, &c, promote, &note, now_ms).map(Some)
}

fn decide(
    store: &mut Store,
    key: Option<&SigningKey>,
    c: &RolloutRow,
    promote: bool,
    note: &str,
    now_ms: u64,
) -> Result<RolloutDecision, CoordError> {
    if promote {
        store.promote(&c.tool_type, c.version, now_ms)?;
        store.decide_rollout(&c.tool_type, c.version, RolloutState::Promoted, note, now_ms)?;
        tracing::info!("{} v{} promoted to the fleet: {note}", c.tool_type, c.version);
        return Ok(RolloutDecision::Promoted {
            tool_type: c.tool_type.clone(),
            version: c.version,
            note: note.into(),
        });
    }
    let key = key.ok_or_else(|| req("rolling back needs the signing key"))?;
    let reissued = reissue(store, key, &c.tool_type, c.from_version, now_ms)?;
    store.decide_rollout(&c.tool_type, c.version, RolloutState::RolledBack, note, now_ms)?;
    tracing::warn!(
        "{} v{} rolled back (v{} re-issues v{}): {note}",
        c.tool_type,
        c.version,
        reissued,
        c.from_version
    );
    Ok(RolloutDecision::RolledBack {
        tool_type: c.tool_type.clone(),
        version: c.version,
        reissued,
        note: note.into(),
    })
}

/// The rollouts for `swabctl status`.
pub fn views(store: &Store) -> Result<Vec<proto::RolloutView>, CoordError> {
    let mut out = Vec::new();
    for r in store.rollouts()? {
        let (ok, _) = store.canary_results(&r.tool_type, r.version, &r.plant, &r.cell)?;
        out.push(proto::RolloutView {
            tool_type: r.tool_type.clone(),
            version: r.version,
            from_version: r.from_version,
            canary: CellId { plant: r.plant.clone(), cell: r.cell.clone() },
            state: r.state.as_str().to_string(),
            baseline_rmse_n: r.baseline_rmse_n,
            canary_rmse_n: (!ok.is_empty()).then(|| ok.iter().sum::<f64>() / ok.len() as f64),
            canary_results: ok.len(),
            note: r.note.clone(),
        });
    }
    Ok(out)
}
