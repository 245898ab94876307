//! Commissioning a cell end to end, as an engineer would with `swab-agent identify --config agent.toml`,
//! `swab-coordinator bundles sign` and `swabctl bundles publish`: the simulated cell's physics behind the
//! RTDE controller simulator and the FSR and pad simulators (a TCP socket and two ptys, [`EmulatedCell`]);
//! the agent's settings name those devices (`[hardware] mode = "rtde"`); identification runs over the real
//! drivers and the safety envelope, the model set is signed, checked as an agent checks it, published and
//! promoted on a coordinator; the same cell then takes a dispatched swab over the same drivers and its
//! result is stored.
//!
//! Shortened where only time is saved, never where the identification would be faked: three force levels,
//! 4 s of PRBS each, 2 s presses, no sweeps and a relay capped at 3 s (the PID's ultimate point then comes
//! from the fitted model when the relay gives no consistent cycle). Staleness limits are widened, as in
//! `agent/tests/it/loop_over_drivers.rs` (why: its module doc, the shared 2-core VM's pty scheduling gaps):
//! the arm to 100 cycles (its drivers' backstop, twice that, stays under the RTDE client's 500 ms silence
//! drop), the FSR and the pad to 250 (a 202 ms FSR gap was measured here with four other builds running). Wall-clock: it holds the wall-clock guard, so no other timing test overlaps it.

use std::path::Path;
use std::time::Duration;

use swab_agent::cell::swab::SwabConfig;
use swab_agent::drivers::rig::{EmulatedCell, EmulatedCellConfig};
use swab_agent::fleet::executor::{CellExecutor, DriverRig};
use swab_agent::fleet::{self, Shutdown};
use swab_agent::identify::{embedded_calibration, summary, Commission};
use swab_agent::settings::{Hardware, Settings};
use swab_agent::sim::SimConfig;
use swab_common::bundle::{signing_key_file_text, verifying_key_file_text};
use swab_common::models::CellModelSet;
use swab_common::plan::{Axis, ZigzagSpec};
use swab_common::proto::{
    BundleCommand, DispatchRoundRequest, Outcome, PlantSelection, SiteSelection, PROTO_VERSION,
};
use swab_coordinator::bundle_file::{check_before_publish, sign_models, SignOptions};
use swab_coordinator::client::ApiClient;
use swab_coordinator::{net, CoordinatorConfig};
use swab_test_support::wall_clock_guard;
use swab_tests::{
    agent_config, cell_identity, enroll, free_port, now_s, operator_key, signing_key, site, within, Client,
    Coordinator, STEP, TOOL,
};
use tokio::sync::watch;

const PLANT: &str = "plant-c";
const CELL: &str = "cell-1";
const SITE: &str = "c-s01";

/// The agent's settings for the emulated cell, as a commissioning engineer writes them.
fn write_settings(dir: &Path, rig: &EmulatedCell, fsr_csv: &Path) -> std::path::PathBuf {
    let hw = rig.hardware_config();
    let pinned = dir.join("bundle-signing.pub");
    std::fs::write(&pinned, verifying_key_file_text(&signing_key().verifying_key())).unwrap();
    let identity = dir.join("cell-identity.key");
    std::fs::write(&identity, signing_key_file_text(&cell_identity(PLANT, CELL))).unwrap();
    let text = format!(
        r#"[agent]
plant = "{PLANT}"
cell = "{CELL}"
tool_type = "{TOOL}"
sites = ["{SITE}"]
state_dir = "{state}"
pinned_key = "{pinned}"
identity_key = "{identity}"

[hardware]
mode = "rtde"
rtde_address = "{rtde}"
fsr_device = "{fsr}"
pad_device = "{pad}"
fsr_calibration = "{csv}"

[safety]
max_arm_staleness_cycles = 100
max_fsr_staleness_cycles = 250
max_pad_staleness_cycles = 250

[identify]
forces_n = [4.0, 8.0, 12.0]
wetness = [0.5]
excitation_s = 4.0
press_s = 2.0
sweep_runs = 0
relay_max_cycles = 1500
"#,
        state = dir.join("agent").display(),
        pinned = pinned.display(),
        identity = identity.display(),
        rtde = hw.rtde.addr,
        fsr = hw.fsr.path,
        pad = hw.pad.path,
        csv = fsr_csv.display(),
    );
    let path = dir.join("agent.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// A small pulling zigzag on the emulated cell's pad (about 6 s of tracking).
fn short_spec() -> ZigzagSpec {
    let mut spec = ZigzagSpec::default();
    spec.site_origin = [0.375, -0.025];
    spec.width = 0.045;
    spec.height = 0.045;
    spec.stroke_axis = Axis::Y;
    spec.second_pass = false;
    spec
}

// The guard is a std mutex held for the whole test on purpose: no other wall-clock test of this binary runs
// meanwhile (none takes it across an await that it could deadlock against).
#[allow(clippy::await_holding_lock)]
#[tokio::test(flavor = "multi_thread")]
async fn commission_a_cell_over_its_drivers_identify_sign_publish_dispatch_and_swab() {
    let _wall = wall_clock_guard();
    let dir = tempfile::tempdir().unwrap();
    let sim = SimConfig::default();
    let rig = EmulatedCell::spawn(EmulatedCellConfig::new(sim.clone())).expect("the emulated cell");

    // The embedded FSR's bench characterisation (the paper's texture-analyser test; here on the simulated
    // sensor), written as the CSV a real cell's settings name.
    let (_, table) = embedded_calibration(&sim).expect("characterised");
    let csv = dir.path().join("fsr.csv");
    let rows: String = table.iter().map(|(adc, n)| format!("{adc},{n}\n")).collect();
    std::fs::write(&csv, format!("adc,newtons\n{rows}")).unwrap();
    let settings_path = write_settings(dir.path(), &rig, &csv);

    // 1. swab-agent identify --config agent.toml --yes, over the drivers.
    let settings = Settings::load(Some(&settings_path)).expect("the agent's settings load");
    assert!(matches!(settings.hardware().unwrap(), Hardware::Rtde { .. }));
    let abort = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let commission = Commission::prepare(Some(&settings), None, None, abort).expect("prepared");
    assert!(commission.moves_an_arm());
    let plan = commission.plan().to_string();
    assert!(plan.contains("PRBS run at 12.0 N") && plan.contains("retracts at 25.0 N"), "{plan}");
    let ident = tokio::task::spawn_blocking(move || commission.run());
    let identified = within(Duration::from_secs(150), "identify over the drivers", ident)
        .await
        .unwrap()
        .expect("identified over the drivers");
    let models = &identified.models;
    assert_eq!(models.regions.len(), 3);
    assert_eq!(models.tool_type, TOOL);
    assert!(models.provenance.contains("RTDE"), "{}", models.provenance);
    // The calibration shipped is the settings' table, point for point: one source for the curve.
    assert_eq!(models.fsr_calibration.len(), table.len());
    // Each region was identified from its own run over the wire: its centre is the force it pressed to
    // (within 1 N: the press loop settles the force over 2 s at the FSR's noise), and its held-out
    // one-step prediction explains most of the variance.
    for (r, want) in models.regions.iter().zip([4.0, 8.0, 12.0]) {
        assert!((r.centre[0] - want).abs() < 1e-9, "centre {:?}", r.centre);
        assert!(r.validation_r2 > 0.5, "region at {want} N: held-out R^2 {}", r.validation_r2);
    }
    let mean_f = |i: usize| identified.runs[i].f.iter().sum::<f64>() / identified.runs[i].f.len() as f64;
    for (i, want) in [4.0, 8.0, 12.0].into_iter().enumerate() {
        assert!((mean_f(i) - want).abs() < 1.0, "run {i} held {} N, asked {want} N", mean_f(i));
    }
    let (table_text, redo) = summary(&identified).expect("summary");
    assert!(table_text.contains("margin"), "{table_text}");
    eprintln!("identified over the drivers:\n{table_text}{}", redo.join("\n"));
    let truth = rig.truth().expect("the plant runs");
    assert!(truth.truth.contact_force_n < 0.5, "the tool was lifted off after the last run: {truth:?}");
    // The identification's RTDE client has gone: the script's watchdog stopped the arm, and the operator
    // restarts the program on the pendant before the cell takes work.
    rig.rtde().restart_program();
    rig.with_cell(swab_agent::hal::Arm::clear_stop).expect("cleared");

    // 2. swab-coordinator bundles sign --models models.json --out bundle.json --version 1.
    let models_json = serde_json::to_string_pretty(models).unwrap();
    let opts = SignOptions { tool_type: None, version: 1, valid_days: 30, now_unix_s: now_s() - 10 };
    let bundle = sign_models(&models_json, &signing_key(), &opts).expect("signed");

    // 3. swabctl bundles publish bundle.json --key bundle-signing.pub --promote, to a coordinator.
    check_before_publish(&bundle, &signing_key().verifying_key(), now_s()).expect("the agent's checks pass");
    let port = free_port();
    let session =
        within(STEP, "coordinator session", net::open_peer(&[format!("tcp/127.0.0.1:{port}")], &[]))
            .await
            .unwrap();
    let mut cfg = CoordinatorConfig::default();
    cfg.dispatch_period = Duration::from_millis(200);
    cfg.liveness_grace = Duration::from_secs(1);
    cfg.signing_key = Some(signing_key());
    cfg.publish_key = Some(signing_key().verifying_key());
    let db = dir.path().join("c.db");
    enroll(&db, PLANT, CELL);
    let coordinator = Coordinator::start_on(session, &db, cfg).await;

    // The agent: `swab-agent run` on the same settings, the SA-KLQR executor on the cell's drivers.
    let agent_session =
        within(STEP, "agent session", net::open_peer(&[], &[format!("tcp/127.0.0.1:{port}")])).await.unwrap();
    let acfg = agent_config(PLANT, CELL, vec![SITE.into()], dir.path().join("agent"));
    let geometry = *rig.geometry();
    // As `swab-agent run` builds it from the same settings.
    let hw = rig.hardware_config().with_backstops_above(&settings.safety_config(), sim.control_period_s);
    let rig_drivers = DriverRig::new(hw, geometry, "commission");
    let exec = CellExecutor::new(rig_drivers, SwabConfig::default(), settings.safety_config()).unwrap();
    let (stop, rx) = watch::channel(Shutdown::Run);
    let agent = tokio::spawn(fleet::run::<CellModelSet, _>(agent_session.clone(), acfg, exec, rx));

    let client = Client::connect(port).await;
    let api = ApiClient::new(client.session.clone(), Duration::from_secs(5)).with_operator(operator_key());
    let envelope: serde_json::Value = serde_json::from_slice(&bundle.to_json()).unwrap();
    within(STEP, "publish", api.bundles(BundleCommand::Publish { envelope })).await.expect("published");
    let promote = BundleCommand::Promote { tool_type: TOOL.into(), version: 1 };
    within(STEP, "promote", api.bundles(promote)).await.expect("promoted");
    client
        .wait_status("the cell runs bundle v1", Duration::from_secs(30), |s| {
            s.cells.iter().any(|c| {
                c.cell == CELL
                    && c.last_status.as_ref().and_then(|x| x.bundle.as_ref()).is_some_and(|b| b.version == 1)
            })
        })
        .await;

    // 4. A round with one site: dispatched, swabbed over the drivers, the result stored.
    let req = DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some("commission-1".into()),
        plants: vec![PlantSelection {
            plant: PLANT.into(),
            selection: SiteSelection::Sites { sites: vec![site(SITE)] },
        }],
        tool_type: TOOL.into(),
        target_force_n: 8.0,
        plan: short_spec(),
        min_bundle_version: None,
    };
    let r = within(STEP, "dispatch", api.dispatch(&req)).await.expect("dispatched");
    assert_eq!(r.tasks, 1);
    let res = client.wait_results("commission-1", 1, Duration::from_secs(60)).await;
    let stored = &res.results[0].report;
    assert_eq!(stored.outcome, Outcome::Complete, "{stored:?}");
    assert_eq!(stored.bundle_version, Some(1));
    assert_eq!((stored.plant.as_str(), stored.cell.as_str()), (PLANT, CELL));
    let m = stored.metrics.as_ref().expect("the swab's metrics");
    // The force loop on the identified models held the 8 N reference over the drivers: RMSE below 2 N
    // (the loop-over-drivers test's SA-KLQR swabs measure ~0.3-0.6 N on the default models).
    assert!(m.force_rmse_n < 2.0, "force RMSE {} N", m.force_rmse_n);
    eprintln!("swab over the drivers on the commissioned bundle: {m:?}");

    let _ = stop.send(Shutdown::Graceful);
    within(Duration::from_secs(30), "agent stop", agent).await.unwrap().expect("agent ran cleanly");
    within(STEP, "agent close", agent_session.close()).await.unwrap();
    within(STEP, "client close", client.session.close()).await.unwrap();
    coordinator.stop().await;
}
