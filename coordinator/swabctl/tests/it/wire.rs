//! The wire as an outside client sees it, during `swabctl demo --listen`: a Zenoh client connected to the
//! listen endpoint receives the cells' status, live telemetry and results, and every one validates against
//! its shipped schema in docs/schemas/; an assignment the coordinator builds does too. The Python client of
//! the README (examples/python/swab_watch.py) runs against the same demo when python3 with eclipse-zenoh is
//! there (`SWAB_PYTHON` names the interpreter; `SWAB_REQUIRE_PYTHON_ZENOH=1` makes its absence a failure).

use std::collections::BTreeMap;
use std::future::IntoFuture;
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;
use swabctl::demo::{run, DemoOptions};

async fn within<T>(limit: Duration, what: &str, f: impl IntoFuture<Output = T>) -> T {
    tokio::time::timeout(limit, f.into_future())
        .await
        .unwrap_or_else(|_| panic!("timed out after {limit:?}: {what}"))
}

fn schema(name: &str) -> jsonschema::Validator {
    let path = format!("{}/../../docs/schemas/{name}.json", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    jsonschema::validator_for(&serde_json::from_str(&text).unwrap()).expect("the schema compiles")
}

fn validate(v: &jsonschema::Validator, name: &str, msg: &Value) {
    if let Err(e) = v.validate(msg) {
        panic!("a {name} the code emitted does not validate against docs/schemas/{name}.json: {e}\n{msg}");
    }
}

/// The interpreter for the Python client: `SWAB_PYTHON`, else `python3`, if it imports zenoh.
fn python() -> Option<String> {
    let py = std::env::var("SWAB_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = std::process::Command::new(&py)
        .args(["-c", "import zenoh"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    let required = std::env::var("SWAB_REQUIRE_PYTHON_ZENOH").as_deref() == Ok("1");
    assert!(ok || !required, "SWAB_REQUIRE_PYTHON_ZENOH=1 but {py} cannot import zenoh");
    if !ok {
        eprintln!("skipping the Python client: {py} cannot import zenoh (set SWAB_PYTHON)");
    }
    ok.then_some(py)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_outside_client_reads_status_telemetry_and_results_that_match_the_shipped_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let port = swab_test_support::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let opts = DemoOptions {
        plants: 1,
        agents: 1,
        sites_per_plant: 2,
        rounds: 1,
        dir: dir.path().join("demo"),
        json: true,
        listen: vec![endpoint.clone()],
        batch_round: 0,
        // Ten times real time: a swab streams telemetry for several seconds of wall clock, long enough
        // for a client that connects once the endpoint is up.
        pace: 10.0,
        ..DemoOptions::default()
    };
    let demo = tokio::spawn(run(opts));
    // The endpoint opens after the identification.
    let t0 = Instant::now();
    while tokio::net::TcpStream::connect(("127.0.0.1", port)).await.is_err() {
        assert!(!demo.is_finished(), "the demo ended before listening: {:?}", demo.await);
        assert!(t0.elapsed() < Duration::from_secs(300), "nothing listens on {endpoint} after 300 s");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    let mut conf = zenoh::Config::default();
    conf.insert_json5("mode", r#""client""#).unwrap();
    conf.insert_json5("connect/endpoints", &serde_json::to_string(&[&endpoint]).unwrap()).unwrap();
    conf.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = within(Duration::from_secs(10), "client session", zenoh::open(conf)).await.unwrap();
    let seen: Arc<Mutex<BTreeMap<String, Vec<Value>>>> = Arc::default();
    let sink = seen.clone();
    let _sub = within(
        Duration::from_secs(5),
        "subscribe",
        session.declare_subscriber("swab/*/*/*").callback(move |s| {
            let kind = s.key_expr().as_str().rsplit('/').next().unwrap_or_default().to_string();
            if let Ok(v) = serde_json::from_slice::<Value>(&s.payload().to_bytes()) {
                sink.lock().unwrap().entry(kind).or_default().push(v);
            }
        }),
    )
    .await
    .unwrap();
    let client = python().map(|py| {
        tokio::process::Command::new(py)
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/python/swab_watch.py"))
            .args(["--connect", &endpoint, "--until-telemetry", "5", "--seconds", "240"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .expect("run the Python client")
    });

    within(Duration::from_secs(600), "the demo", demo).await.unwrap().expect("the demo runs");
    let seen = seen.lock().unwrap().clone();
    let count = |k: &str| seen.get(k).map_or(0, Vec::len);
    assert!(count("status") > 0 && count("telemetry") >= 10 && count("result") >= 2, "{:?}", seen.keys());
    for (key, name) in
        [("status", "AgentStatus"), ("telemetry", "TelemetrySample"), ("result", "ResultReport")]
    {
        let v = schema(name);
        for msg in &seen[key] {
            validate(&v, name, msg);
        }
    }
    let busy = seen["status"].iter().any(|s| s["state"]["state"] == "busy");
    assert!(busy, "a status while a swab ran");
    assert!(seen["telemetry"].iter().any(|t| t["pad_n"].as_array().is_some_and(|p| p.len() == 256)));

    // An assignment as the coordinator's store builds it for an offer.
    let task = swab_coordinator::store::PendingTask {
        task_id: "r1-0000".into(),
        round_id: "r1".into(),
        plant: "plant-a".into(),
        site: swab_common::proto::Site {
            id: "s1".into(),
            zone: 2,
            location: "line 1".into(),
            area_cm2: 100.0,
        },
        tool_type: "sponge-std".into(),
        target_force_n: 10.0,
        plan: swab_common::plan::ZigzagSpec::default(),
        min_bundle_version: Some(1),
        next_attempt: 0,
    };
    let request = swab_common::proto::AssignRequest {
        proto: swab_common::proto::PROTO_VERSION,
        task: task.assignment("cell-1"),
    };
    let encoded: Value = serde_json::from_slice(&swab_common::proto::encode(&request)).unwrap();
    validate(&schema("AssignRequest"), "AssignRequest", &encoded);
    let mut bad = encoded;
    bad["task"]["target_force_n"] = "ten".into();
    assert!(!schema("AssignRequest").is_valid(&bad), "a force as text is refused by the schema");

    if let Some(child) = client {
        let out =
            within(Duration::from_secs(30), "the Python client", child.wait_with_output()).await.unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "the Python client: {}\n{stdout}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.lines().any(|l| l.starts_with("status    plant-a/cell-1: ")), "{stdout}");
        let telemetry = stdout.lines().filter(|l| l.starts_with("telemetry plant-a/cell-1 ")).count();
        assert!(telemetry >= 5, "{telemetry} telemetry lines:\n{stdout}");
    }
    within(Duration::from_secs(5), "close", session.close()).await.unwrap();
}
