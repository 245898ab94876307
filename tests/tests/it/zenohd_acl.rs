//! A fresh deployment with real `zenohd`s on loopback: deploy/dev-ca.sh issues the certificates for two
//! plants of three cells and writes their inventory; the router configs (mutual TLS + ACL) are rendered from
//! it as `swab-coordinator deploy routers` renders them: an enterprise router and one router per plant. The
//! coordinator and swabctl are TLS clients of the enterprise router, each agent of its plant's router, all
//! configured from the shipped example settings (deploy/config/*.toml) with environment overrides. A round
//! over both plants goes through the routers, and the ACLs refuse a cell that puts a bundle announcement or
//! another cell's result (in its plant or another), while the coordinator's own put goes through.
//!
//! Skips, loudly, only when zenohd is not installed and SWAB_REQUIRE_ZENOHD is unset (.ci/run sets it).

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use swab_host::settings::BinarySettings;

use swab_agent::settings::Settings as AgentSettings;
use swab_common::bundle::parse_signing_key;
use swab_common::proto::{self, Channel};
use swab_coordinator::settings::{Settings as CoordSettings, SwabctlSettings};
use swab_coordinator::{deploy, deploy::Inventory, Store};
use swab_tests::{bundle, free_port, site, within, Agent, Client, Coordinator, STEP};

use crate::common::{dev_ca, repo};

/// zenohd on PATH or in cargo's bin directory.
fn find_zenohd() -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> =
        std::env::var_os("PATH").map(|p| std::env::split_paths(&p).collect()).unwrap_or_default();
    if let Some(home) = std::env::var_os("CARGO_HOME") {
        dirs.push(PathBuf::from(home).join("bin"));
    }
    if let Some(home) = std::env::var_os("HOME") {
        dirs.push(PathBuf::from(home).join(".cargo/bin"));
    }
    dirs.into_iter().map(|d| d.join("zenohd")).find(|p| p.is_file())
}

/// The zenohd child, killed (by its own handle) and reaped on drop.
struct Router {
    child: Child,
    log: PathBuf,
}

impl Router {
    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts zenohd with a config rendered from the inventory; only the listen endpoint is changed (to
/// loopback): the ACL, the TLS settings and the links between routers are the rendered ones.
fn start_router(zenohd: &Path, config: &Path, port: u16, log: PathBuf) -> Router {
    let out = std::fs::File::create(&log).expect("router log");
    let err = out.try_clone().expect("router log");
    let child = Command::new(zenohd)
        .arg("--config")
        .arg(config)
        .arg(format!("--cfg=listen/endpoints:[\"tls/127.0.0.1:{port}\"]"))
        // The ACL's decisions are traced: the test reads them to show the router itself refused the puts.
        .env("RUST_LOG", "zenoh=info,zenoh::net::routing::interceptor::access_control=trace")
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .expect("spawn zenohd");
    let mut router = Router { child, log };
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return router;
        }
        if let Ok(Some(status)) = router.child.try_wait() {
            panic!("zenohd exited with {status} before listening:\n{}", router.log_text());
        }
        assert!(
            Instant::now() < deadline,
            "zenohd did not listen on {port} within 30 s:\n{}",
            router.log_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn tls_env(pki: &Path, port: u16, who: &str) -> Vec<(String, String)> {
    let p = |n: &str| pki.join(n).display().to_string();
    vec![
        ("SWAB__ZENOH__CONNECT".into(), format!("tls/127.0.0.1:{port}")),
        ("SWAB__ZENOH__TLS__ROOT_CA".into(), p("ca.pem")),
        ("SWAB__ZENOH__TLS__CERT".into(), p(&format!("{who}.pem"))),
        ("SWAB__ZENOH__TLS__KEY".into(), p(&format!("{who}.key"))),
    ]
}

async fn open(cfg: zenoh::Config, what: &str) -> zenoh::Session {
    within(STEP, what, zenoh::open(cfg)).await.unwrap_or_else(|e| panic!("{what}: {e}"))
}

/// The cells of the deployment: two plants, three cells each.
const CELLS: [(&str, &str); 6] = [
    ("plant-a", "cell-1"),
    ("plant-a", "cell-2"),
    ("plant-a", "cell-3"),
    ("plant-b", "cell-1"),
    ("plant-b", "cell-2"),
    ("plant-b", "cell-3"),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_two_plant_deployment_from_the_inventory_runs_a_round_and_its_acls_refuse_forged_puts() {
    let Some(zenohd) = find_zenohd() else {
        if std::env::var_os("SWAB_REQUIRE_ZENOHD").is_some() {
            panic!("SWAB_REQUIRE_ZENOHD is set but zenohd is not installed (PATH, $CARGO_HOME/bin, ~/.cargo/bin)");
        }
        // Straight to stderr: libtest captures eprintln! of passing tests, and this skip must be seen.
        let _ = std::io::Write::write_all(
            &mut std::io::stderr(),
            b"\n!!! SKIPPED: zenohd is not installed; the zenohd deployment test did NOT run.\n\
              !!! Install it: cargo install zenohd --locked --version <zenoh version in Cargo.lock>,\n\
              !!! or run .ci/run, which installs it and sets SWAB_REQUIRE_ZENOHD=1.\n\n",
        );
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    // The deployment as an engineer makes it: dev-ca.sh issues the certificates and writes the inventory of
    // what it issued; the router configs are rendered from that inventory (what `swab-coordinator deploy
    // routers` writes). Only the folder of the PKI and the ports are this machine's.
    let cells: Vec<String> = CELLS.iter().map(|(p, c)| format!("{p}:{c}")).collect();
    let pki = dev_ca(dir.path(), &cells.iter().map(String::as_str).collect::<Vec<_>>());
    let mut inv = Inventory::load(&pki.join("inventory.toml")).expect("dev-ca.sh writes an inventory");
    assert_eq!(inv.plants.len(), 2);
    assert!(inv.plants.iter().all(|p| p.cells.len() == 3), "{inv:?}");
    let enterprise_port = free_port();
    inv.tls_dir = pki.display().to_string();
    let e = inv.enterprise.as_mut().expect("dev-ca.sh's inventory links the plants");
    (e.host, e.port) = ("127.0.0.1".into(), enterprise_port);
    let mut plant_ports = Vec::new();
    for p in &mut inv.plants {
        p.port = free_port();
        plant_ports.push((p.id.clone(), p.port));
    }
    let zdir = dir.path().join("zenohd");
    std::fs::create_dir_all(&zdir).unwrap();
    for (name, text) in deploy::render(&inv) {
        std::fs::write(zdir.join(name), text).unwrap();
    }
    let enterprise = start_router(
        &zenohd,
        &zdir.join("enterprise-router.json5"),
        enterprise_port,
        dir.path().join("enterprise.log"),
    );
    let mut routers = Vec::new();
    for (plant, port) in &plant_ports {
        let config = zdir.join(format!("{}.json5", deploy::names::plant_router_file(plant)));
        routers.push(start_router(&zenohd, &config, *port, dir.path().join(format!("{plant}.log"))));
    }
    let port_of = |plant: &str| plant_ports.iter().find(|(p, _)| p == plant).unwrap().1;

    // The coordinator serves both plants from the enterprise router, from the shipped example settings.
    let mut env = tls_env(&pki, enterprise_port, "coordinator");
    env.push(("SWAB__COORDINATOR__SIGNING_KEY".into(), pki.join("bundle-signing.key").display().to_string()));
    env.push(("SWAB__COORDINATOR__PUBLISH_KEY".into(), pki.join("bundle-signing.pub").display().to_string()));
    env.push(("SWAB__TIMINGS__DISPATCH_PERIOD_MS".into(), "200".into()));
    env.push(("SWAB__TIMINGS__LIVENESS_GRACE_MS".into(), "1000".into()));
    let coord_settings =
        CoordSettings::load_from(Some(&repo().join("deploy/config/swab-coordinator.toml")), env)
            .expect("coordinator settings");
    let coord_cfg = coord_settings.coordinator_config().expect("coordinator config");
    let coord_session =
        open(coord_settings.zenoh_config().expect("zenoh config"), "coordinator session").await;
    // The cells' identity keys (dev-ca.sh's pairs), enrolled as `swab-coordinator cells enroll` does.
    let db = dir.path().join("coord.db");
    for (plant, cell) in CELLS {
        let text =
            std::fs::read_to_string(pki.join(format!("cell-{plant}-{cell}.identity.pub"))).expect("identity");
        let public =
            swab_common::bundle::parse_verifying_key(&text).expect("dev-ca.sh writes the key format");
        Store::open(&db).expect("store").enroll_cell(plant, cell, &public, "dev-ca.sh", 0).expect("enrol");
    }
    let coordinator = Coordinator::start_on(coord_session, &db, coord_cfg).await;

    // Six agents from the shipped example, each a client of its own plant's router with its own
    // certificate, state and identity.
    let mut agents = Vec::new();
    for (plant, cell) in CELLS {
        let mut env = tls_env(&pki, port_of(plant), &format!("cell-{plant}-{cell}"));
        let state = dir.path().join(format!("{plant}-{cell}"));
        env.extend([
            ("SWAB__AGENT__PLANT".to_string(), plant.to_string()),
            ("SWAB__AGENT__CELL".to_string(), cell.to_string()),
            ("SWAB__AGENT__STATE_DIR".into(), state.display().to_string()),
            ("SWAB__AGENT__PINNED_KEY".into(), pki.join("bundle-signing.pub").display().to_string()),
            (
                "SWAB__AGENT__IDENTITY_KEY".into(),
                pki.join(format!("cell-{plant}-{cell}.identity.key")).display().to_string(),
            ),
            ("SWAB__HARDWARE__MODE".into(), "sim".into()),
            ("SWAB__TIMINGS__STATUS_PERIOD_MS".into(), "300".into()),
            ("SWAB__TIMINGS__OUTBOX_RETRY_MS".into(), "300".into()),
            ("SWAB__TIMINGS__BUNDLE_POLL_MS".into(), "1000".into()),
            ("SWAB__TIMINGS__RECONCILE_TIMEOUT_MS".into(), "1000".into()),
            ("SWAB__TIMINGS__QUERY_TIMEOUT_MS".into(), "1000".into()),
        ]);
        let s = AgentSettings::load_from(Some(&repo().join("deploy/config/swab-agent.toml")), env)
            .expect("agent settings");
        let cfg = s.agent_config().expect("agent config");
        assert_eq!((cfg.plant.as_str(), cfg.cell.as_str()), (plant, cell));
        let session = open(s.zenoh_config().expect("zenoh config"), "agent session").await;
        agents.push(Agent::start_on(session, cfg, Duration::from_millis(100)).await);
    }

    // swabctl's identity: the operator certificate, on the enterprise router.
    let ctl = SwabctlSettings::load_from(
        Some(&repo().join("deploy/config/swabctl.toml")),
        tls_env(&pki, enterprise_port, "operator"),
    )
    .expect("swabctl settings");
    let client = Client::on(open(ctl.zenoh_config().expect("zenoh config"), "operator session").await);

    let all_live = |s: &swab_common::proto::FleetStatus| {
        s.cells.iter().filter(|c| c.live && c.last_status.is_some()).count() == CELLS.len()
    };
    let logs =
        |routers: &[&Router]| routers.iter().map(|r| r.log_text()).collect::<Vec<_>>().join("\n----\n");
    let all_routers = [&enterprise, &routers[0], &routers[1]];
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(Ok(s)) = tokio::time::timeout(STEP, client.status()).await {
            if all_live(&s) {
                break;
            }
        }
        assert!(Instant::now() < deadline, "not all six cells became live:\n{}", logs(&all_routers));
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    // A bundle signed with the script's key goes out through the routers (announce + current queryable).
    let key_text = std::fs::read_to_string(pki.join("bundle-signing.key")).expect("signing key");
    let key = parse_signing_key(&key_text).expect("dev-ca.sh writes the key format the code reads");
    client.roll_out(&bundle(1, [[0.5, 0.1], [0.0, 0.4]], &key)).await.expect("roll out v1");
    client
        .wait_status("all cells on bundle v1", Duration::from_secs(30), |s| {
            s.cells
                .iter()
                .filter(|c| {
                    c.last_status.as_ref().and_then(|st| st.bundle.as_ref()).map(|b| b.version) == Some(1)
                })
                .count()
                == CELLS.len()
        })
        .await;

    // A round over both plants: two sites each (every cell can reach both).
    let sites = || vec![site("line1-conveyor"), site("line1-slicer")];
    let reply = client
        .dispatch("r-zenohd", vec![("plant-a".into(), sites()), ("plant-b".into(), sites())])
        .await
        .expect("dispatch");
    assert_eq!(reply.tasks, 4);
    let results = client.wait_results("r-zenohd", 4, Duration::from_secs(40)).await;
    assert_eq!(results.results.len(), 4, "every swab reported through the routers");
    for plant in ["plant-a", "plant-b"] {
        assert_eq!(
            results.results.iter().filter(|r| r.report.plant == plant).count(),
            2,
            "{plant}'s two swabs"
        );
    }
    let executed: usize = agents.iter().map(|a| a.executed.load(std::sync::atomic::Ordering::SeqCst)).sum();
    assert_eq!(executed, 4, "each task ran once");

    // The ACLs. An observer with the coordinator's certificate watches everything on the enterprise router.
    let observer = open(coord_settings.zenoh_config().expect("zenoh config"), "observer session").await;
    let seen =
        within(STEP, "observer subscriber", observer.declare_subscriber("swab/**")).await.expect("subscribe");
    tokio::time::sleep(Duration::from_millis(500)).await; // let the subscription reach the routers

    let rogue = &agents[0].session; // plant-a/cell-1's own session, with its certificate
    let forged = [
        proto::bundle_announce_key(swab_tests::TOOL),
        proto::cell_key("plant-a", "cell-2", Channel::Result),
        proto::cell_key("plant-b", "cell-1", Channel::Result),
    ];
    for key in &forged {
        within(STEP, "forged put", rogue.put(key, "{\"forged\":true}")).await.expect("put is sent");
    }
    // Same session, same link, same priority: the router handles these in order, so once the sentinel is
    // delivered, a forged put that the router had let through would already have been delivered before it.
    let sentinel = proto::cell_key("plant-a", "cell-1", Channel::Telemetry);
    within(STEP, "sentinel put", rogue.put(&sentinel, "{\"sentinel\":true}")).await.expect("put is sent");
    let probe = "swab/_bundles/acl-probe/announce";
    within(STEP, "coordinator put", coordinator.session.put(probe, "{\"probe\":true}"))
        .await
        .expect("put is sent");

    let (mut got_sentinel, mut got_probe, mut leaked) = (false, false, Vec::new());
    let deadline = Instant::now() + Duration::from_secs(10);
    while !(got_sentinel && got_probe) && Instant::now() < deadline {
        let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(200), seen.recv_async()).await else {
            continue;
        };
        let key = s.key_expr().as_str().to_string();
        let body = String::from_utf8_lossy(&s.payload().to_bytes()).to_string();
        if body.contains("forged") {
            leaked.push(key.clone());
        }
        got_sentinel |= key == sentinel && body.contains("sentinel");
        got_probe |= key == probe;
    }
    // A little more time for anything out of order.
    let extra = Instant::now() + Duration::from_millis(500);
    while Instant::now() < extra {
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(100), seen.recv_async()).await {
            if String::from_utf8_lossy(&s.payload().to_bytes()).contains("forged") {
                leaked.push(s.key_expr().as_str().to_string());
            }
        }
    }
    assert!(got_sentinel, "cell-1's put on its own key went through both routers\n{}", logs(&all_routers));
    assert!(got_probe, "the coordinator's put on a bundle key went through the enterprise router");
    assert!(leaked.is_empty(), "the ACLs let a cell's forged puts through: {leaked:?}");
    // And it was plant-a's router that dropped them (not the client declining to send): zenohd traced the
    // refusal of each key on ingress from the cell.
    for key in &forged {
        let needle = format!("is unauthorized to Put (ingress) on {key}");
        let deadline = Instant::now() + Duration::from_secs(5);
        while !routers[0].log_text().contains(&needle) && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(
            routers[0].log_text().contains(&needle),
            "zenohd did not log {needle:?}:\n{}",
            routers[0].log_text()
        );
    }
    for r in all_routers {
        assert!(
            !r.log_text().contains("did not match any configured ACL subject"),
            "every client's certificate names an ACL subject:\n{}",
            r.log_text()
        );
    }

    // The fleet still works after the refused puts.
    let s = client.status().await.expect("status");
    assert!(all_live(&s));

    drop(seen);
    within(STEP, "observer close", observer.close()).await.expect("close");
    within(STEP, "client close", client.session.close()).await.expect("close");
    for a in agents {
        a.stop().await;
    }
    coordinator.stop().await;
    drop(routers);
    drop(enterprise);
}
