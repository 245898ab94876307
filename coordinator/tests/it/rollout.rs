//! Fleet learning in the coordinator: statistics ingested once, a refit signed and sent to one canary cell,
//! then promoted or rolled back on the canary's results — on a real store, with an exactly known model.

use ed25519_dalek::SigningKey;
use swab_common::bundle::{BundleSpec, SignedBundle};
use swab_common::models::CellModelSet;
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    idempotency_key, BundleListing, CellId, LearningStats, Outcome, ResultMetrics, ResultReport, Site,
    TaskRef, PROTO_VERSION,
};
use swab_common::region_stats::RefitOptions;
use swab_common::twin::testing::{delay_set, delay_transitions, learn_delay, PLANT};
use swab_coordinator::learning::{self, LearningConfig, RefitOutcome, RolloutDecision};
use swab_coordinator::store::Pool;
use swab_coordinator::Store;

fn lifting_digest(set: &CellModelSet) -> String {
    swab_common::bundle::sha256_hex(serde_json::to_string(&set.lifting).unwrap().as_bytes())
}

const TOOL: &str = "sponge-test";
/// The current bundle's belief: the force 20 % less sensitive to the roll than the cells' true plant.
const WRONG: (f64, f64, f64) = (PLANT.0, PLANT.1 * 0.8, PLANT.2 * 0.8);

fn key() -> SigningKey {
    SigningKey::from_bytes(&[7; 32])
}

fn cfg() -> LearningConfig {
    let mut c = LearningConfig::default();
    c.refit_after_samples = 3000;
    // The free least-squares refit, so that the refitted model is the known true one (the pull toward the
    // current model, `prior_weight`, is tested in common/tests/it/learning.rs).
    c.refit = RefitOptions { min_region_samples: 1000, prior_weight: 0.0, ..RefitOptions::default() };
    c.held_out_every = 2;
    c.canary_results = 2;
    c
}

/// A store whose current bundle (v1) is a deliberately wrong model of the cells' true dynamics.
fn store_with_base(dir: &std::path::Path) -> (Store, CellModelSet) {
    store_with(dir, WRONG)
}

/// A store whose current bundle (v1) models the plant `model`.
fn store_with(dir: &std::path::Path, model: (f64, f64, f64)) -> (Store, CellModelSet) {
    let mut store = Store::open(&dir.join("c.db")).unwrap();
    let base = delay_set(model);
    let spec =
        BundleSpec { tool_type: TOOL.into(), version: 1, created_unix_s: 0, expires_unix_s: i64::MAX / 2 };
    let b = SignedBundle::create(&base, &spec, &key()).unwrap();
    let listing = BundleListing {
        tool_type: TOOL.into(),
        version: 1,
        payload_sha256: b.manifest.payload_sha256.clone(),
        current: false,
        created_unix_s: 0,
        expires_unix_s: spec.expires_unix_s,
    };
    store.add_bundle(&listing, &b.to_json()).unwrap();
    store.promote(TOOL, 1, 1).unwrap();
    (store, base)
}

/// One swab's statistics of the true plant, about one region's operating point or the other's.
fn stats(base: &CellModelSet, cell: &str, task: &str, seed: u64) -> LearningStats {
    stats_of(PLANT, base, cell, task, seed)
}

fn stats_of(plant: (f64, f64, f64), base: &CellModelSet, cell: &str, task: &str, seed: u64) -> LearningStats {
    // Half the swab about the roll that holds 6 N on this plant, half about 12 N: both regions.
    let theta = |f: f64| f * (1.0 - plant.0) / plant.1;
    let mut data = delay_transitions(plant, theta(6.0), 750, 0.01, seed);
    data.extend(delay_transitions(plant, theta(12.0), 750, 0.01, seed + 1_000_000));
    let l = learn_delay(base, &data);
    LearningStats {
        proto: PROTO_VERSION,
        plant: "p".into(),
        cell: cell.into(),
        tool_type: TOOL.into(),
        task: TaskRef { task_id: task.into(), attempt: 0 },
        bundle_version: Some(1),
        stats: l.to_compact(&swab_common::region_stats::lifting_digest(base)).unwrap(),
    }
}

/// Creates a round of `n` tasks, offers each to `cell` and stores its result with the given version/RMSE.
fn results(
    store: &mut Store,
    round: &str,
    cell: &str,
    version: u64,
    rmse: &[Option<f64>],
) -> Vec<ResultReport> {
    let site = Site { id: "s1".into(), zone: 1, location: "l".into(), area_cm2: 100.0 };
    let sites: Vec<_> = (0..rmse.len()).map(|_| ("p".to_string(), site.clone())).collect();
    store.upsert_site("p", &site).unwrap();
    store.create_round(round, "{}", &sites, TOOL, 10.0, &ZigzagSpec::pulling(), None, 2).unwrap();
    let mut out = Vec::new();
    for (pending, r) in store.pending_tasks().unwrap().into_iter().zip(rmse) {
        let t = pending.assignment(cell);
        store.record_offer(&t, 3).unwrap();
        let report = ResultReport {
            proto: PROTO_VERSION,
            task_id: t.task_id.clone(),
            attempt: t.attempt,
            idempotency_key: idempotency_key(&t.task_id, t.attempt),
            round_id: round.into(),
            plant: "p".into(),
            cell: cell.into(),
            site_id: "s1".into(),
            sample_id: format!("sample-{}", t.task_id),
            bundle_version: Some(version),
            started_at_ms: Some(4),
            finished_at_ms: 5,
            metrics: r.map(|rmse| ResultMetrics {
                coverage_pct: 99.0,
                force_rmse_n: rmse,
                centroid_error_mm: 4.0,
                fuzzy_en: 0.2,
                duration_s: 50.0,
            }),
            outcome: match r {
                Some(_) => Outcome::Complete,
                None => Outcome::Incomplete { reason: "roll limit".into() },
            },
            canary_guard: None,
        };
        assert!(store.ingest_result(&report, 6).unwrap());
        out.push(report);
    }
    out
}

/// Feeds statistics until a canary starts; returns its announcement's version.
fn run_to_canary(store: &mut Store, base: &CellModelSet) -> u64 {
    let cells =
        [CellId { plant: "p".into(), cell: "c2".into() }, CellId { plant: "p".into(), cell: "c1".into() }];
    for i in 0..8u64 {
        let s = stats(base, "c1", &format!("t{i}"), 100 + i);
        assert!(learning::ingest(store, &cfg(), &s, 10 + i).unwrap(), "fresh statistics merge");
        assert!(!learning::ingest(store, &cfg(), &s, 10 + i).unwrap(), "the same attempt merges once");
        match learning::maybe_refit(store, &cfg(), Some(&key()), TOOL, &cells, 20 + i).unwrap() {
            RefitOutcome::Canary(a, regions) => {
                assert_eq!(a.canary, Some(cells[0].clone()), "the first candidate runs the canary");
                assert!(regions[0].updated);
                assert!(regions[0].residual_after.unwrap() < regions[0].residual_before.unwrap());
                return a.version;
            }
            RefitOutcome::NoImprovement(r) => panic!("the wrong base must improve: {r:?}"),
            RefitOutcome::TwinRefused(why, r) => {
                panic!("the true plant's refit must pass the twin: {why} {r:?}")
            }
            RefitOutcome::Waiting(_) => {}
        }
    }
    panic!("no canary after 8 swabs of statistics");
}

#[test]
fn a_refit_canary_that_matches_the_fleet_is_promoted() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, base) = store_with_base(dir.path());
    // The fleet's recent results on v1: RMSE 0.5 N.
    results(&mut store, "r0", "c1", 1, &[Some(0.5), Some(0.5), Some(0.5)]);
    let v = run_to_canary(&mut store, &base);
    assert_eq!(v, 2);
    let canary = store.active_canary(TOOL).unwrap().expect("canary row");
    assert_eq!((canary.cell.as_str(), canary.from_version, canary.baseline_rmse_n), ("c2", 1, Some(0.5)));
    assert_eq!(
        store.current_bundle(TOOL).unwrap().unwrap().listing.version,
        1,
        "fleet stays on v1 meanwhile"
    );
    // The canary's envelope is signed and carries the refitted model.
    let env = store.bundle_envelope(TOOL, 2).unwrap().unwrap();
    let verified = SignedBundle::from_json(&env)
        .unwrap()
        .verify::<CellModelSet>(&key().verifying_key(), Some(1), TOOL, 100)
        .unwrap();
    // Row 0 of A predicts the force from the delay state: its steady-state gain (force per roll) is the
    // true plant's, c / (1 - a) = 50 N/rad, not the current model's (the delays are nearly collinear, so
    // the row's single entries are not identified as sharply as their sums).
    let a = &verified.payload.regions[0].a.data;
    let gain = (a[3] + a[4] + a[5]) / (1.0 - a[0] - a[1] - a[2]);
    assert!((gain - PLANT.1 / (1.0 - PLANT.0)).abs() < 2.5, "gain {gain}: {:?}", &a[..6]);

    // No further refit while the canary runs.
    let s = stats(&base, "c1", "late", 999);
    learning::ingest(&mut store, &cfg(), &s, 50).unwrap();
    assert!(matches!(
        learning::maybe_refit(&mut store, &cfg(), Some(&key()), TOOL, &[], 51).unwrap(),
        RefitOutcome::Waiting(w) if w.contains("canary")
    ));

    // Results of other cells, or of the canary cell on v1, do not count.
    let other = results(&mut store, "r1", "c1", 2, &[Some(0.4)]);
    assert_eq!(learning::on_result(&mut store, &cfg(), Some(&key()), &other[0], 60).unwrap(), None);
    // Two canary swabs at 0.52 N: within 10 % of 0.5 N -> promoted.
    let first = results(&mut store, "r2", "c2", 2, &[Some(0.52)]);
    let d = learning::on_result(&mut store, &cfg(), Some(&key()), &first[0], 70).unwrap();
    assert_eq!(d, None, "one is not enough");
    let second = results(&mut store, "r3", "c2", 2, &[Some(0.52)]);
    let d = learning::on_result(&mut store, &cfg(), Some(&key()), &second[0], 71).unwrap();
    assert!(matches!(d, Some(RolloutDecision::Promoted { version: 2, .. })), "{d:?}");
    assert_eq!(store.current_bundle(TOOL).unwrap().unwrap().listing.version, 2);
    assert!(store.active_canary(TOOL).unwrap().is_none());
    let views = learning::views(&store).unwrap();
    assert_eq!(views[0].state, "promoted");
    assert_eq!(views[0].canary_results, 2);
}

#[test]
fn a_regressing_canary_is_rolled_back_by_reissuing_the_old_payload() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, base) = store_with_base(dir.path());
    results(&mut store, "r0", "c1", 1, &[Some(0.5), Some(0.5)]);
    assert_eq!(run_to_canary(&mut store, &base), 2);
    // The canary does worse than the fleet: 0.8 N against 0.5 N.
    let first = results(&mut store, "r2", "c2", 2, &[Some(0.8)]);
    assert_eq!(learning::on_result(&mut store, &cfg(), Some(&key()), &first[0], 70).unwrap(), None);
    let second = results(&mut store, "r3", "c2", 2, &[Some(0.8)]);
    let d = learning::on_result(&mut store, &cfg(), Some(&key()), &second[0], 71).unwrap();
    let Some(RolloutDecision::RolledBack { version: 2, reissued, note, .. }) = d else { panic!("{d:?}") };
    assert_eq!(reissued, 3, "the old payload comes back as a higher version, which cells accept");
    assert!(note.contains("regressed"), "{note}");
    let current = store.current_bundle(TOOL).unwrap().unwrap();
    assert_eq!(current.listing.version, 3);
    let v1 = SignedBundle::from_json(&store.bundle_envelope(TOOL, 1).unwrap().unwrap()).unwrap();
    let v3 = SignedBundle::from_json(&current.envelope).unwrap();
    assert_eq!(v3.payload, v1.payload, "v3 re-issues v1's model");
    v3.verify::<CellModelSet>(&key().verifying_key(), Some(2), TOOL, 100).expect("v3 signed and above v2");
    assert_eq!(learning::views(&store).unwrap()[0].state, "rolled_back");
}

#[test]
fn an_incomplete_canary_swab_rolls_back_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, base) = store_with_base(dir.path());
    results(&mut store, "r0", "c1", 1, &[Some(0.5)]);
    run_to_canary(&mut store, &base);
    let rs = results(&mut store, "r2", "c2", 2, &[None]);
    let d = learning::on_result(&mut store, &cfg(), Some(&key()), &rs[0], 70).unwrap();
    assert!(
        matches!(&d, Some(RolloutDecision::RolledBack { note, .. }) if note.contains("roll limit")),
        "{d:?}"
    );
}

#[test]
fn statistics_for_another_model_are_refused_and_nothing_is_merged() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = store_with_base(dir.path());
    let mut other = delay_set(WRONG);
    other
        .lifting
        .observables
        .push(swab_common::koopman::ObservableSpec::Polynomial { min_degree: 2, max_degree: 2 });
    let s = stats(&other, "c1", "t0", 1);
    let err = learning::ingest(&mut store, &cfg(), &s, 1).unwrap_err();
    assert!(err.to_string().contains("another lifting"), "{err}");
    let mut garbage = stats(&delay_set(WRONG), "c1", "t1", 2);
    garbage.stats = b"SWRS nope".to_vec();
    let err = learning::ingest(&mut store, &cfg(), &garbage, 2).unwrap_err();
    assert!(err.to_string().contains("c1 (task t1#0)"), "the refusal names the cell and task: {err}");
    assert!(matches!(
        learning::maybe_refit(&mut store, &cfg(), Some(&key()), TOOL, &[], 3).unwrap(),
        RefitOutcome::Waiting(w) if w.contains("no training")
    ));
}

#[test]
fn a_refit_that_fails_in_closed_loop_is_never_signed() {
    let dir = tempfile::tempdir().unwrap();
    // The current bundle models the plant right; the pooled statistics say the force is 3x more sensitive
    // to the roll (a deliberately wrong input gain). The held-out gate cannot see it — the held-out swabs
    // come from the same pool — but the twin does: on the plant in service its gains are too low and it
    // tracks worse than the current set.
    let (mut store, base) = store_with(dir.path(), PLANT);
    let wrong_gain = (PLANT.0, PLANT.1 * 3.0, PLANT.2 * 3.0);
    let cells = [CellId { plant: "p".into(), cell: "c1".into() }];
    let mut refused = None;
    for i in 0..8u64 {
        let s = stats_of(wrong_gain, &base, "c1", &format!("t{i}"), 100 + i);
        learning::ingest(&mut store, &cfg(), &s, 10 + i).unwrap();
        match learning::maybe_refit(&mut store, &cfg(), Some(&key()), TOOL, &cells, 20 + i).unwrap() {
            RefitOutcome::Canary(a, r) => panic!("a wrong-gain refit reached canary v{}: {r:?}", a.version),
            RefitOutcome::TwinRefused(why, _) => refused = Some(why),
            RefitOutcome::NoImprovement(r) => {
                let twin: Vec<_> = r.iter().filter(|l| l.why.contains("closed-loop twin")).collect();
                assert!(!twin.is_empty(), "a region held back by the twin: {r:?}");
                refused = Some(twin[0].why.clone());
            }
            RefitOutcome::Waiting(_) => {}
        }
        if refused.is_some() {
            break;
        }
    }
    let why = refused.expect("the refit was screened by the twin");
    assert!(why.contains("plant"), "{why}");
    assert_eq!(store.max_bundle_version(TOOL).unwrap(), 1, "nothing was signed");
    assert!(store.active_canary(TOOL).unwrap().is_none());
}

#[test]
fn a_canary_stopped_by_the_guard_is_rolled_back_and_its_pool_must_grow_before_the_next_refit() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, base) = store_with_base(dir.path());
    results(&mut store, "r0", "c1", 1, &[Some(0.5)]);
    run_to_canary(&mut store, &base);
    let pool = store.rolled_back_pool(TOOL).unwrap();
    assert_eq!(pool, None, "nothing rolled back yet");
    // The canary cell's guard stopped the swab on v2 and redid it on v1: complete, but not the canary's.
    let mut rs = results(&mut store, "r2", "c2", 2, &[Some(0.45)]);
    rs[0].canary_guard = Some("roll 0.512 rad exceeds the limit 0.500 rad (in Align)".into());
    let d = learning::on_result(&mut store, &cfg(), Some(&key()), &rs[0], 70).unwrap();
    let Some(RolloutDecision::RolledBack { version: 2, note, .. }) = d else { panic!("{d:?}") };
    assert!(note.contains("canary guard") && note.contains("0.512"), "{note}");
    // The same pool, barely grown, is not refitted again.
    let grown_from = store.rolled_back_pool(TOOL).unwrap().expect("the rolled-back refit's pool");
    let cells = [CellId { plant: "p".into(), cell: "c1".into() }];
    let mut c = cfg();
    c.refit_after_samples = 1;
    // Twice the pool, so that one more swab's statistics (half the pool) is not enough.
    c.regrow_after_rollback = 1.0;
    let mut held_back = 0;
    for i in 0..6 {
        let s = stats(&base, "c1", &format!("after-{i}"), 4242 + i);
        learning::ingest(&mut store, &c, &s, 80 + i).unwrap();
        let train_n =
            store.pool_samples(TOOL, &lifting_digest(&base), Pool::Train).expect("the pool in memory");
        match learning::maybe_refit(&mut store, &c, Some(&key()), TOOL, &cells, 90 + i).unwrap() {
            RefitOutcome::Waiting(w) if w.contains("rolled-back") => {
                assert!(w.contains(&grown_from.to_string()), "{w}");
                assert!((train_n as f64) < grown_from as f64 * 2.0, "held back at {train_n}");
                held_back += 1;
            }
            RefitOutcome::Canary(..) => {
                assert!(train_n as f64 >= grown_from as f64 * 2.0, "refitted at {train_n} of {grown_from}");
                break;
            }
            other => panic!("{other:?}"),
        }
    }
    assert!(held_back > 0, "the barely grown pool was held back at least once");
}

#[test]
fn pools_reopen_from_their_checkpoint_and_the_swabs_after_it_unchanged() {
    use swab_coordinator::store::{CurrentSet, CHECKPOINT_EVERY};
    let dir = tempfile::tempdir().unwrap();
    let (mut store, base) = store_with_base(dir.path());
    let digest = swab_common::region_stats::lifting_digest(&base);
    let current = CurrentSet {
        tool_type: TOOL.into(),
        version: 1,
        set: std::sync::Arc::new(base.clone()),
        lifting_sha256: digest,
        lifting_hex: lifting_digest(&base),
    };
    // Past one checkpoint of the training pool (3 in 4 swabs train), with swabs after it to replay.
    let swabs = CHECKPOINT_EVERY as u64 * 2;
    for i in 0..swabs {
        let s = stats(&base, "c1", &format!("t{i}"), 500 + i);
        assert!(learning::ingest(&mut store, &cfg(), &s, i).unwrap());
    }
    let bits = |l: &swab_common::region_stats::SwabLearning| {
        let mut v: Vec<(usize, u64, Vec<u64>)> = l
            .regions
            .iter()
            .map(|r| {
                let g = r.accumulator.gram();
                let h = r.accumulator.cross();
                let mut b: Vec<u64> =
                    (0..g.nrows()).flat_map(|i| (0..g.ncols()).map(move |j| g[(i, j)].to_bits())).collect();
                b.extend((0..h.nrows()).flat_map(|i| (0..h.ncols()).map(move |j| h[(i, j)].to_bits())));
                (r.region, r.accumulator.count(), b)
            })
            .collect();
        v.sort_by_key(|r| r.0);
        v
    };
    let before = bits(store.pool_learning(&current, Pool::Train).unwrap().unwrap());
    drop(store);
    let mut reopened = Store::open(&dir.path().join("c.db")).unwrap();
    assert_eq!(reopened.pool_samples(TOOL, &current.lifting_hex, Pool::Train), None, "nothing in memory yet");
    let after = bits(reopened.pool_learning(&current, Pool::Train).unwrap().unwrap());
    // The same additions in the same order (checkpoint, then the later swabs): the same bits.
    assert_eq!(after, before);
    let s = stats(&base, "c1", "t0", 500);
    assert!(!learning::ingest(&mut reopened, &cfg(), &s, 999).unwrap(), "a swab seen before the restart");
}
