//! The `swab-coordinator` binary as systemd runs it: started from its settings, asked to stop with SIGTERM,
//! it exits 0 after a graceful stop, and what it was told before the signal is still there at the next start.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use swab_common::bundle::signing_key_file_text;
use swab_common::proto::{self, PROTO_VERSION};
use swab_coordinator::client::ApiClient;
use swab_coordinator::{net, Store};

const BIN: &str = env!("CARGO_BIN_EXE_swab-coordinator");

/// A free loopback port (bound, then released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Service {
    child: Child,
    log: std::path::PathBuf,
}

impl Service {
    fn start(dir: &Path, port: u16, tag: &str) -> Service {
        let log = dir.join(format!("{tag}.log"));
        let out = std::fs::File::create(&log).unwrap();
        let child = Command::new(BIN)
            .arg("--db")
            .arg(dir.join("coordinator.db"))
            .arg("--signing-key")
            .arg(dir.join("coordinator.key"))
            .arg("--listen")
            .arg(format!("tcp/127.0.0.1:{port}"))
            .env("SWAB__TIMINGS__DISPATCH_PERIOD_MS", "200")
            .env("SWAB__TIMINGS__LIVENESS_GRACE_MS", "500")
            .env("SWAB__LOG__FORMAT", "full")
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .expect("spawn swab-coordinator");
        let mut service = Service { child, log };
        let deadline = Instant::now() + Duration::from_secs(30);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            if let Some(status) = service.child.try_wait().unwrap() {
                panic!("swab-coordinator exited with {status} before listening:\n{}", service.log_text());
            }
            assert!(Instant::now() < deadline, "not listening on {port} after 30 s:\n{}", service.log_text());
            std::thread::sleep(Duration::from_millis(50));
        }
        service
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn terminate(&self) {
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        let r = unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(r, 0, "kill -TERM {}", self.child.id());
    }

    /// Waits for the process to exit, at most `d`.
    fn wait(&mut self, d: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + d;
        while Instant::now() < deadline {
            if let Some(s) = self.child.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn within<T>(d: Duration, what: &str, f: impl std::future::IntoFuture<Output = T>) -> T {
    tokio::time::timeout(d, f.into_future()).await.unwrap_or_else(|_| panic!("timed out after {d:?}: {what}"))
}

async fn client(port: u16, operator: SigningKey) -> (zenoh::Session, ApiClient) {
    let mut c = net::peer_config(&[], &[format!("tcp/127.0.0.1:{port}")]).expect("config");
    c.insert_json5("mode", "\"client\"").expect("client mode");
    let session = within(Duration::from_secs(10), "client session", zenoh::open(c)).await.expect("open");
    let api = ApiClient::new(session.clone(), Duration::from_secs(3)).with_operator(operator);
    (session, api)
}

/// Polls the API until the coordinator answers.
async fn wait_up(api: &ApiClient, service: &Service) -> proto::FleetStatus {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_secs(3), api.status()).await {
            return s;
        }
        assert!(Instant::now() < deadline, "the coordinator never answered:\n{}", service.log_text());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_stops_the_coordinator_gracefully_and_a_restart_keeps_what_it_was_told() {
    let dir = tempfile::tempdir().unwrap();
    let signing = SigningKey::from_bytes(&[5; 32]);
    std::fs::write(dir.path().join("coordinator.key"), signing_key_file_text(&signing)).unwrap();
    let operator = SigningKey::from_bytes(&[6; 32]);
    Store::open(&dir.path().join("coordinator.db"))
        .unwrap()
        .enroll_operator("night-shift", &operator.verifying_key(), "test", 0)
        .unwrap();

    let port = free_port();
    let mut service = Service::start(dir.path(), port, "first");
    let (session, api) = client(port, operator.clone()).await;
    wait_up(&api, &service).await;
    // A round for a plant with no cell yet: its tasks wait, in the store.
    let req = proto::DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some("r-before-stop".into()),
        plants: vec![proto::PlantSelection {
            plant: "plant-a".into(),
            selection: proto::SiteSelection::Sites {
                sites: vec![proto::Site {
                    id: "line1-conveyor".into(),
                    zone: 1,
                    location: "line 1, conveyor".into(),
                    area_cm2: 100.0,
                }],
            },
        }],
        tool_type: "sponge-std".into(),
        target_force_n: 8.0,
        plan: swab_common::plan::ZigzagSpec::default(),
        min_bundle_version: None,
    };
    let reply = within(Duration::from_secs(10), "dispatch", api.dispatch(&req)).await.expect("dispatch");
    assert_eq!(reply.tasks, 1);

    service.terminate();
    let status = service.wait(Duration::from_secs(20));
    let log = service.log_text();
    assert_eq!(status.map(|s| s.code()), Some(Some(0)), "SIGTERM is a graceful stop, exit 0:\n{log}");
    assert!(log.contains("SIGTERM"), "the stop and its cause are logged:\n{log}");

    // The next start has the round and its waiting task, and the audit trail names who dispatched it.
    let mut again = Service::start(dir.path(), port, "second");
    // The client reconnects on its own; a fresh one would do as well.
    let s = wait_up(&api, &again).await;
    // No cell of plant-a has joined: the task waits, listed as unassignable with the reason.
    assert!(
        s.unassignable.iter().any(|t| t.round_id == "r-before-stop" && t.reason.contains("plant-a")),
        "the dispatched task survived the restart: {s:?}"
    );
    let audit = Store::open(&dir.path().join("coordinator.db")).unwrap().audit(10).unwrap();
    assert!(
        audit.iter().any(|(_, who, what, detail)| who == "night-shift"
            && what == "round dispatch"
            && detail.contains("r-before-stop")),
        "{audit:?}"
    );
    again.terminate();
    assert_eq!(again.wait(Duration::from_secs(20)).map(|s| s.code()), Some(Some(0)), "{}", again.log_text());
    within(Duration::from_secs(10), "close", session.close()).await.unwrap();
}
