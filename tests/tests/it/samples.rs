//! Sample records over the real API: a round swabbed by a simulated cell, a positive lab result entered by
//! the operator (refused unsealed, audited when sealed), the site's history, the follow-up round proposed
//! and dispatched once, and the CSV export carrying the lab result.

use std::time::Duration;

use swab_common::proto::{LabVerdict, SampleCommand, SiteSelection};
use swab_coordinator::client::ApiClient;
use swab_tests::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_positive_lab_result_is_audited_shows_on_the_site_and_proposes_its_follow_up() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let db = dir.path().join("c.db");
    let coord = Coordinator::start(port, &db).await;
    enroll(&db, "p1", "c1");
    let sites = vec!["s1".to_string(), "s2".to_string()];
    let spec = AgentSpec {
        plant: "p1".into(),
        cell: "c1".into(),
        sites: sites.clone(),
        state_dir: dir.path().join("p1-c1"),
        swab_time: Duration::from_millis(50),
    };
    let agent = Agent::start(port, &spec).await;
    let client = Client::connect(port).await;
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.8]], &signing_key())).await.expect("roll out v1");
    client
        .dispatch("round1", vec![("p1".into(), sites.iter().map(|s| site(s)).collect())])
        .await
        .expect("dispatch");
    client.wait_results("round1", 2, Duration::from_secs(20)).await;

    let operator =
        ApiClient::new(client.session.clone(), Duration::from_secs(3)).with_operator(operator_key());
    let reader = ApiClient::new(client.session.clone(), Duration::from_secs(3));
    let list =
        within(STEP, "samples", reader.samples(SampleCommand::List { round_id: Some("round1".into()) }))
            .await
            .expect("samples");
    assert_eq!(list.samples.len(), 2);
    let s1 = list.samples.iter().find(|r| r.custody.site_id == "s1").expect("s1 sampled").clone();
    let c = &s1.custody;
    assert_eq!((c.cell.as_str(), c.dispatched_by.as_deref()), ("c1", Some("tester")));
    assert!(c.received_at_ms >= c.collected_at_ms, "{c:?}");
    assert_eq!(s1.quality.checks.len(), 4);

    let lab = |verdict| SampleCommand::LabResult {
        sample_id: c.sample_id.clone(),
        verdict,
        organism: "Listeria monocytogenes".into(),
        note: "plate 7".into(),
    };
    let unsealed = within(STEP, "lab result", reader.samples(lab(LabVerdict::Positive))).await;
    assert!(unsealed.as_ref().is_err_and(|e| e.to_string().contains("unsigned")), "{unsealed:?}");
    let entered =
        within(STEP, "lab result", operator.samples(lab(LabVerdict::Positive))).await.expect("entered");
    let in_force = entered.samples[0].lab_result().expect("lab result stored").clone();
    assert_eq!((in_force.verdict, in_force.entered_by.as_str()), (LabVerdict::Positive, "tester"));
    let audit = swab_coordinator::Store::open(&db).unwrap().audit(10).unwrap();
    assert!(
        audit.iter().any(|a| a.1 == "tester" && a.2 == "lab result" && a.3.contains(&c.sample_id)),
        "{audit:?}"
    );

    let sites_reply = within(STEP, "sites", reader.sites(Some("p1"), None, 10)).await.expect("sites");
    let h = sites_reply.sites.iter().find(|h| h.site.id == "s1").expect("s1 listed");
    assert_eq!((h.trend.samples, h.trend.positives), (1, 1));
    assert_eq!(h.samples[0].organism.as_deref(), Some("Listeria monocytogenes"));

    let fu =
        within(STEP, "follow-up", reader.samples(SampleCommand::FollowUp { sample_id: c.sample_id.clone() }))
            .await
            .expect("follow-up");
    let p = fu.follow_up.expect("a proposal");
    let SiteSelection::Sites { sites: chosen } = &p.request.plants[0].selection else { panic!("{p:?}") };
    assert_eq!(
        chosen.iter().map(|s| s.id.as_str()).collect::<Vec<_>>(),
        ["s1", "s2"],
        "the site, then its neighbour"
    );
    let d = client.dispatch_request(&p.request).await.expect("follow-up dispatched");
    assert_eq!(d.tasks, 2);
    let again = client.dispatch_request(&p.request).await;
    assert!(again.as_ref().is_err_and(|e| e.contains("already exists")), "{again:?}");
    client.wait_results(&d.round_id, 2, Duration::from_secs(20)).await;

    let all = within(STEP, "samples", reader.samples(SampleCommand::List { round_id: None })).await.unwrap();
    let csv = swab_coordinator::export::samples_csv(&all.samples).unwrap();
    assert_eq!(csv.lines().count(), 5, "a header and one row per task:\n{csv}");
    let row = csv.lines().find(|l| l.starts_with(&format!("{},", c.sample_id))).expect("the positive's row");
    assert!(row.contains(",positive,Listeria monocytogenes,tester "), "{row}");
    agent.stop().await;
    coord.stop().await;
}
