//! The store's own tests: a round through offer, refusal, supersede and result, across a reopen.

use super::*;
use swab_common::proto::{idempotency_key, Outcome, Refusal, ResultReport, Site, TaskAssignment};
use swab_common::proto::{ResultMetrics, PROTO_VERSION};

pub(super) fn site(id: &str, zone: u8) -> Site {
    Site { id: id.into(), zone, location: "line 1".into(), area_cm2: 100.0 }
}

pub(super) fn report(t: &TaskAssignment, complete: bool) -> ResultReport {
    ResultReport {
        proto: PROTO_VERSION,
        task_id: t.task_id.clone(),
        attempt: t.attempt,
        idempotency_key: t.idempotency_key.clone(),
        round_id: t.round_id.clone(),
        plant: t.plant.clone(),
        cell: t.cell.clone(),
        site_id: t.site.id.clone(),
        sample_id: "x".into(),
        bundle_version: Some(1),
        started_at_ms: Some(1),
        finished_at_ms: 2,
        metrics: Some(ResultMetrics {
            coverage_pct: 97.0,
            force_rmse_n: 0.2,
            centroid_error_mm: 1.5,
            fuzzy_en: 0.3,
            duration_s: 95.0,
        }),
        outcome: if complete { Outcome::Complete } else { Outcome::Incomplete { reason: "fault".into() } },
        canary_guard: None,
    }
}

/// A store in `dir` with round `r1`: one task, site `a` of plant `p1`.
fn one_site_round(dir: &std::path::Path) -> Store {
    let mut s = Store::open(&dir.join("c.db")).unwrap();
    s.upsert_site("p1", &site("a", 1)).unwrap();
    s.create_round(
        "r1",
        "{}",
        &[("p1".into(), site("a", 1))],
        "sponge",
        8.0,
        &swab_common::plan::ZigzagSpec::default(),
        None,
        0,
    )
    .unwrap();
    s
}

#[test]
fn round_offer_ingest_is_idempotent_and_survives_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.db");
    let t0;
    {
        let mut s = Store::open(&path).unwrap();
        assert_eq!(s.journal_mode().unwrap(), "wal");
        s.upsert_site("p1", &site("a", 1)).unwrap();
        s.upsert_site("p1", &site("b", 3)).unwrap();
        assert_eq!(s.sites("p1", Some(3)).unwrap(), vec![site("b", 3)]);
        let sites: Vec<_> = s.sites("p1", None).unwrap().into_iter().map(|x| ("p1".to_string(), x)).collect();
        let n = s
            .create_round(
                "r1",
                "{}",
                &sites,
                "sponge",
                8.0,
                &swab_common::plan::ZigzagSpec::default(),
                None,
                0,
            )
            .unwrap();
        assert_eq!(n, 2);
        assert!(matches!(
            s.create_round(
                "r1",
                "{}",
                &sites,
                "sponge",
                8.0,
                &swab_common::plan::ZigzagSpec::default(),
                None,
                0
            ),
            Err(StoreError::Invalid(_))
        ));
        let pending = s.pending_tasks().unwrap();
        assert_eq!(pending.len(), 2);
        t0 = pending[0].assignment("c1");
        s.record_offer(&t0, 1).unwrap();
        s.record_accepted(&t0.idempotency_key).unwrap();
        assert_eq!(s.pending_tasks().unwrap().len(), 1);
        assert!(s.ingest_result(&report(&t0, true), 5).unwrap());
        assert!(!s.ingest_result(&report(&t0, true), 6).unwrap(), "the same result twice is stored once");
    }
    let s = Store::open(&path).unwrap();
    assert_eq!(s.results(Some("r1")).unwrap().len(), 1);
    assert_eq!(s.count_tasks(TaskState::Done).unwrap(), 1);
    assert_eq!(s.count_tasks(TaskState::Pending).unwrap(), 1);
}

#[test]
fn refusal_and_supersede_return_the_task_to_pending_and_unknown_results_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = one_site_round(dir.path());
    let t = s.pending_tasks().unwrap()[0].assignment("c1");
    s.record_offer(&t, 1).unwrap();
    s.record_refused(&t.idempotency_key, &Refusal::Busy { queue_len: 4, capacity: 4 }).unwrap();
    let again = s.pending_tasks().unwrap();
    assert_eq!(again[0].next_attempt, 1, "a new offer gets a new attempt number");
    let t1 = again[0].assignment("c2");
    s.record_offer(&t1, 2).unwrap();
    s.record_accepted(&t1.idempotency_key).unwrap();
    assert_eq!(s.unstarted_attempts("p1", "c2").unwrap().len(), 1);
    assert!(s.supersede(&t1.idempotency_key).unwrap());
    assert_eq!(
        s.superseded_among(&[t1.idempotency_key.clone(), "nope#0".into()]).unwrap(),
        vec![t1.idempotency_key.clone()]
    );
    assert_eq!(s.pending_tasks().unwrap().len(), 1);
    // The superseded attempt's late result is kept, flagged, and does not close the task.
    assert!(s.ingest_result(&report(&t1, true), 3).unwrap());
    assert!(s.results(None).unwrap()[0].superseded);
    assert_eq!(s.count_tasks(TaskState::Pending).unwrap(), 1);
    let mut stray = report(&t1, true);
    stray.task_id = "r1-9999".into();
    stray.idempotency_key = idempotency_key("r1-9999", 0);
    stray.attempt = 0;
    assert!(matches!(s.ingest_result(&stray, 4), Err(StoreError::NotFound(_))));
}

#[test]
fn a_task_handed_back_by_a_faulted_cell_is_offered_again_and_stores_no_result() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = one_site_round(dir.path());
    let t = s.pending_tasks().unwrap()[0].assignment("c1");
    s.record_offer(&t, 1).unwrap();
    s.record_accepted(&t.idempotency_key).unwrap();
    assert_eq!(s.count_tasks(TaskState::Pending).unwrap(), 0);
    let mut back = report(&t, false);
    back.outcome = Outcome::HandedBack { reason: "not started: the cell's fault latched".into() };
    (back.metrics, back.started_at_ms, back.bundle_version) = (None, None, None);
    assert!(s.ingest_result(&back, 3).unwrap(), "the hand-back is taken once");
    assert!(!s.ingest_result(&back, 4).unwrap(), "a repeated hand-back changes nothing");
    assert!(s.results(None).unwrap().is_empty(), "a task never started is not a sample");
    let again = s.pending_tasks().unwrap();
    assert_eq!(again.len(), 1, "the task is offered again");
    assert_eq!(again[0].next_attempt, 1, "as a new attempt");
}
