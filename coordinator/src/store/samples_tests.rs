//! Sample records through the store: a retried swab's superseded attempt, lab results entered and
//! amended, a site's history and trend, and the follow-up round a positive proposes.

use super::tests::{report, site};
use super::*;
use crate::samples::{follow_up, QualityCriteria};
use swab_common::proto::{LabResult, LabVerdict, Outcome, ResultMetrics, SiteSelection, TaskAssignment};

/// Offers, accepts and stores the result of `t` (sample id `sample`), complete or cut short by a fault
/// after measuring `coverage_pct`.
fn swab(s: &mut Store, t: &TaskAssignment, sample: &str, coverage_pct: Option<f64>, at_ms: u64) {
    s.record_offer(t, at_ms).unwrap();
    s.record_accepted(&t.idempotency_key).unwrap();
    let mut r = report(t, coverage_pct.is_some_and(|c| c >= 85.0));
    r.sample_id = sample.into();
    r.finished_at_ms = at_ms;
    r.metrics = coverage_pct.map(|c| ResultMetrics {
        coverage_pct: c,
        force_rmse_n: 0.3,
        centroid_error_mm: 4.0,
        fuzzy_en: 0.3,
        duration_s: 90.0,
    });
    if !matches!(r.outcome, Outcome::Complete) {
        r.outcome = Outcome::Incomplete { reason: "force 22.0 N over the 20 N limit".into() };
    }
    assert!(s.ingest_result(&r, at_ms + 5).unwrap());
}

/// Plant p1: sites a and b in zone 1, c in zone 2; round r1 over all three, dispatched by `alice`.
fn plant(dir: &std::path::Path) -> Store {
    let mut s = Store::open(&dir.join("c.db")).unwrap();
    let sites = [site("a", 1), site("b", 1), site("c", 2)];
    for x in &sites {
        s.upsert_site("p1", x).unwrap();
    }
    let sites: Vec<_> = sites.into_iter().map(|x| ("p1".to_string(), x)).collect();
    let plan = swab_common::plan::ZigzagSpec::default();
    s.create_round("r1", "{}", &sites, "sponge", 8.0, &plan, None, 0).unwrap();
    s.set_round_dispatcher("r1", "alice").unwrap();
    s
}

#[test]
fn a_retried_swab_supersedes_its_faulted_attempt_and_keeps_its_measurements() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = plant(dir.path());
    let q = QualityCriteria::default();
    let a0 = s.pending_tasks().unwrap()[0].assignment("c1");
    swab(&mut s, &a0, "p1-c1-a-0", Some(41.0), 100);
    s.retry_incomplete(None, std::slice::from_ref(&a0.task_id)).unwrap();
    let a1 =
        s.pending_tasks().unwrap().into_iter().find(|p| p.task_id == a0.task_id).unwrap().assignment("c2");
    swab(&mut s, &a1, "p1-c2-a-1", Some(97.0), 200);

    let records = s.sample_records(SampleFilter::Round("r1"), &q).unwrap();
    assert_eq!(records.len(), 2);
    let (old, new) = (&records[0], &records[1]);
    assert!(old.superseded && !new.superseded, "the retry's result is in force");
    assert!(!old.quality.pass && old.quality.checks[0].reason.contains("22.0 N"), "{:?}", old.quality);
    assert_eq!(old.metrics.as_ref().map(|m| m.coverage_pct), Some(41.0), "measured before the fault");
    assert!(new.quality.pass, "{:?}", new.quality);
    let c = &new.custody;
    assert_eq!((c.cell.as_str(), c.attempt, c.collected_at_ms, c.received_at_ms), ("c2", 1, 200, 205));
    assert_eq!(c.dispatched_by.as_deref(), Some("alice"));
    assert_eq!(new.site.as_ref().map(|s| s.zone), Some(1));
}

#[test]
fn lab_results_are_kept_amended_and_show_on_the_site_history_and_its_follow_up() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = plant(dir.path());
    let q = QualityCriteria::default();
    let a = s.pending_tasks().unwrap()[0].assignment("c1");
    swab(&mut s, &a, "p1-c1-a-0", Some(96.0), 100);
    let lab = |verdict, organism: &str, by: &str, at| LabResult {
        verdict,
        organism: organism.into(),
        note: String::new(),
        entered_by: by.into(),
        entered_at_ms: at,
    };
    let e = s.record_lab_result("nope", &lab(LabVerdict::Positive, "Listeria", "bob", 1), &q).unwrap_err();
    assert!(e.to_string().contains("no stored sample nope"), "{e}");

    let neg = follow_up(&s, &s.sample_record("p1-c1-a-0", &q).unwrap()).unwrap_err();
    assert!(neg.to_string().contains("no lab result yet"), "{neg}");
    s.record_lab_result("p1-c1-a-0", &lab(LabVerdict::Negative, "Listeria spp.", "bob", 300), &q).unwrap();
    let r = s
        .record_lab_result(
            "p1-c1-a-0",
            &lab(LabVerdict::Positive, "Listeria monocytogenes", "carol", 400),
            &q,
        )
        .unwrap();
    assert_eq!(r.lab.len(), 2, "the amendment keeps the first entry");
    let in_force = r.lab_result().unwrap();
    assert_eq!((in_force.verdict, in_force.entered_by.as_str()), (LabVerdict::Positive, "carol"));

    let zone1 = s.site_histories(Some("p1"), Some(1), 10, &q).unwrap();
    assert_eq!(zone1.iter().map(|h| h.site.id.as_str()).collect::<Vec<_>>(), ["a", "b"]);
    assert_eq!(zone1[0].samples[0].lab, Some(LabVerdict::Positive));
    assert_eq!(zone1[0].samples[0].organism.as_deref(), Some("Listeria monocytogenes"));
    assert_eq!((zone1[0].trend.samples, zone1[0].trend.positives), (1, 1));
    assert_eq!(zone1[1].trend.samples, 0, "site b has no sample yet");

    let p = follow_up(&s, &r).unwrap();
    assert_eq!(p.request.round_id.as_deref(), Some(format!("followup-{}", a.task_id).as_str()));
    let SiteSelection::Sites { sites } = &p.request.plants[0].selection else { panic!("{p:?}") };
    assert_eq!(sites.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(), ["a", "b"], "site c is in zone 2");
    assert_eq!((p.request.tool_type.as_str(), p.request.target_force_n), ("sponge", 8.0));
    assert!(p.reason.contains("Listeria monocytogenes positive on p1/a"), "{}", p.reason);
}
