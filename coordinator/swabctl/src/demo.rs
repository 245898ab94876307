//! `swabctl demo`: the whole fleet in one process, on loopback.
//!
//! An embedded coordinator (SQLite store in the demo directory) and simulated cells — each a full agent
//! ([`swab_agent::fleet::run`]) with its own Zenoh session, running SA-KLQR swabs on the simulated cell
//! ([`swab_agent::fleet::executor::CellExecutor`]) — for `plants` plants. It identifies the cell's Koopman
//! models on the simulated cell, signs the model bundle with a fresh demo key (pinned by every agent), rolls
//! it out, dispatches a sampling round over every site, collects the results, lets the fleet learn from
//! them (merged EDMD statistics, refit, closed-loop twin, canary on one cell), runs further rounds that
//! decide the canaries, and prints the results, the rollouts and the force error round by round. Swabs run
//! on the simulated cell's virtual clock: a 50 s swab takes a fraction of a second.
//!
//! The fleet is not the identified cell: `seed` draws each cell's physics (sponge and handle stiffness,
//! initial wetness) and noise (FSR ADC noise, the simulator's random streams) about the commissioning cell
//! the models were identified on, and the new sponge batch that reaches every cell before round
//! `batch_round` (softer and wetter, by a drawn amount) — the change the fleet should learn from.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use ed25519_dalek::SigningKey;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::SwabConfig;
use swab_agent::fleet::executor::CellExecutor;
use swab_agent::fleet::{self, AgentConfig, Shutdown};
use swab_agent::identify::{identify, IdentifyConfig};
use swab_agent::sim::SimCellRig;
use swab_agent::sim::{SimConfig, ToolConfig};
use swab_common::bundle::{signing_key_file_text, verifying_key_file_text, BundleSpec, SignedBundle};
use swab_common::models::CellModelSet;
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    DispatchRoundRequest, FleetStatus, PlantSelection, ResultsReply, Site, SiteSelection, PROTO_VERSION,
};
use swab_host::Progress;
use tokio::sync::watch;

use swab_coordinator::client::ApiClient;
use swab_coordinator::web::{token_digest, Dashboard, OperatorToken};
use swab_coordinator::{net, tables, CoordinatorConfig, Store};

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub plants: usize,
    /// Cells in all, spread evenly over the plants.
    pub agents: usize,
    pub sites_per_plant: usize,
    pub rounds: usize,
    /// Emptied first, if the demo made it (see [`prepare_dir`]) or `force` is set.
    pub dir: PathBuf,
    /// Empty `dir` even if the demo did not make it.
    pub force: bool,
    pub json: bool,
    pub target_force_n: f64,
    pub tool_type: String,
    /// Further endpoints the embedded coordinator listens on (e.g. `tcp/0.0.0.0:7447`), so that an outside
    /// Zenoh client can connect and watch; the demo's own cells use a loopback port either way.
    pub listen: Vec<String>,
    /// Draws the cells' physics and noise and the sponge batch change (module doc).
    pub seed: u64,
    /// The new sponge batch reaches every cell before this round (1-based; 0 or past the last: never).
    pub batch_round: usize,
    /// Serves the dashboard here (loopback only), with a login token for the demo's operator.
    pub http: Option<std::net::SocketAddr>,
    /// The dashboard token of the demo's operator; a fresh one (printed) when `None`.
    pub http_token: Option<String>,
    /// With `http`: after the rounds the dashboard stays up until this turns true.
    pub hold: Option<watch::Receiver<bool>>,
    /// Virtual seconds of the simulated cells per wall second (1: real time, so that the dashboard's live
    /// view follows a swab); 0 runs flat out.
    pub pace: f64,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            plants: 2,
            agents: 6,
            sites_per_plant: 6,
            rounds: 5,
            dir: PathBuf::from("out/demo"),
            force: false,
            json: false,
            target_force_n: 10.0,
            tool_type: "sponge-std".into(),
            listen: Vec::new(),
            seed: 1,
            batch_round: 2,
            http: None,
            http_token: None,
            hold: None,
            pace: 0.0,
        }
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

struct DemoAgent {
    stop: watch::Sender<Shutdown>,
    handle: tokio::task::JoinHandle<Result<(), fleet::FleetError>>,
    session: zenoh::Session,
}

/// Polls `f` every 50 ms until it gives a value, or fails after `limit` (the demo's and the fleet-scale
/// benchmark's waits).
pub async fn wait_for<T, F, Fut>(what: &str, limit: Duration, mut f: F) -> anyhow::Result<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let t0 = Instant::now();
    loop {
        if let Some(v) = f().await {
            return Ok(v);
        }
        if t0.elapsed() > limit {
            bail!("timed out after {limit:?} waiting for {what}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The file the demo leaves in each folder it makes: a later run may empty a folder that has it.
pub const DEMO_MARKER: &str = ".swabctl-demo";

/// Makes `dir` an empty folder for a run, marked as the demo's. An existing folder is emptied only when it
/// is empty already, holds [`DEMO_MARKER`] or `force` is set; anything else is refused, naming the folder.
pub fn prepare_dir(dir: &Path, force: bool) -> anyhow::Result<()> {
    if dir.exists() {
        let ours = dir.join(DEMO_MARKER).is_file();
        let empty = dir.is_dir()
            && std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?.next().is_none();
        if !(ours || empty || force) {
            bail!(
                "{} exists and was not made by `swabctl demo` (it has no {DEMO_MARKER}): refusing to empty it. \
                 Choose another --dir, or pass --force to empty it anyway",
                dir.display()
            );
        }
        std::fs::remove_dir_all(dir).with_context(|| format!("emptying {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(
        dir.join(DEMO_MARKER),
        "Made by `swabctl demo`: the next demo run with this --dir empties this folder.\n",
    )
    .with_context(|| format!("marking {}", dir.display()))?;
    Ok(())
}

/// One cell's physics and noise, drawn from the demo's seed about the commissioning cell `base`.
fn cell_physics(base: &SimConfig, rng: &mut StdRng) -> SimConfig {
    let mut c = base.clone();
    c.seed = rng.random();
    c.tool.sponge_stiffness_dry_n_per_m *= rng.random_range(0.92..1.08);
    c.tool.handle_bending_stiffness_n_per_m *= rng.random_range(0.95..1.05);
    c.tool.initial_wetness = rng.random_range(0.2..0.3);
    c.fsr.adc_noise_counts = rng.random_range(1.5..3.0);
    c
}

/// The new sponge batch, drawn once for the fleet: softer (a fraction of the old stiffness) and wetter.
#[derive(Debug, Clone, Copy)]
struct SpongeBatch {
    stiffness_factor: f64,
    added_wetness: f64,
}

impl SpongeBatch {
    fn draw(rng: &mut StdRng) -> Self {
        Self { stiffness_factor: rng.random_range(0.6..0.75), added_wetness: rng.random_range(0.15..0.3) }
    }
    fn apply(&self, tool: &ToolConfig) -> ToolConfig {
        let mut t = tool.clone();
        t.sponge_stiffness_dry_n_per_m *= self.stiffness_factor;
        t.initial_wetness = (t.initial_wetness + self.added_wetness).min(0.9);
        t
    }
}

/// The force error of one round: mean RMSE of the complete swabs, overall and per bundle version.
fn round_error(results: &ResultsReply) -> (Option<f64>, Vec<(u64, f64, usize)>) {
    let mut by: std::collections::BTreeMap<u64, (f64, usize)> = Default::default();
    let (mut sum, mut n) = (0.0, 0);
    for r in results.results.iter().filter(|r| !r.superseded) {
        if let (Some(m), Some(v)) = (&r.report.metrics, r.report.bundle_version) {
            if r.report.outcome == swab_common::proto::Outcome::Complete && r.report.canary_guard.is_none() {
                let e = by.entry(v).or_default();
                e.0 += m.force_rmse_n;
                e.1 += 1;
                sum += m.force_rmse_n;
                n += 1;
            }
        }
    }
    let mean = (n > 0).then(|| sum / n as f64);
    (mean, by.into_iter().map(|(v, (s, k))| (v, s / k as f64, k)).collect())
}

fn say(json: bool, text: &str) {
    if !json {
        println!("{text}");
    }
}

/// Runs the demo; prints tables (or a JSON summary with `json`).
pub async fn run(opts: DemoOptions) -> anyhow::Result<()> {
    if opts.plants == 0 || opts.agents < opts.plants {
        bail!(
            "--agents ({}) must be at least --plants ({}), and --plants at least 1",
            opts.agents,
            opts.plants
        );
    }
    let t_start = Instant::now();
    let dir = &opts.dir;
    prepare_dir(dir, opts.force)?;

    // 1. Identify the cell's models on the simulated cell.
    say(
        opts.json,
        "identifying the cell's Koopman models on the simulated cell (PRBS at 12 operating points, force sweeps)...",
    );
    let sim = SimConfig::default();
    let t0 = Instant::now();
    let ident = {
        let (sim, mut cfg) = (sim.clone(), IdentifyConfig::default());
        cfg.tool_type = opts.tool_type.clone();
        tokio::task::spawn_blocking(move || identify(&sim, &cfg)).await?.context("identification")?
    };
    let models: CellModelSet = ident.models;
    let identify_s = t0.elapsed().as_secs_f64();
    say(
        opts.json,
        &format!(
            "  {} regions, {} observables, identified in {identify_s:.1} s",
            models.regions.len(),
            models.regions[0].a.rows
        ),
    );

    // 2. The demo coordinator's signing key, pinned by every agent.
    let key = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
    std::fs::write(dir.join("bundle-signing.key"), signing_key_file_text(&key))?;
    std::fs::write(dir.join("bundle-signing.pub"), verifying_key_file_text(&key.verifying_key()))?;
    let now_s = (fleet::now_ms() / 1000) as i64;
    let spec = BundleSpec {
        tool_type: opts.tool_type.clone(),
        version: 1,
        created_unix_s: now_s,
        expires_unix_s: now_s + 30 * 24 * 3600,
    };
    let bundle = SignedBundle::create(&models, &spec, &key).context("signing the bundle")?;
    std::fs::write(dir.join("bundle-v1.json"), bundle.to_json())?;

    // 3. The coordinator.
    let port = free_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let listen: Vec<String> = std::iter::once(endpoint.clone()).chain(opts.listen.iter().cloned()).collect();
    let coord_session = net::open_peer(&listen, &[])
        .await
        .with_context(|| format!("the embedded coordinator cannot listen on {}", listen.join(", ")))?;
    let store = Store::open(&dir.join("coordinator.db"))?;
    // Each cell's identity key, enrolled before the coordinator starts (as `swab-coordinator cells enroll`).
    let plants: Vec<String> =
        (0..opts.plants).map(|p| format!("plant-{}", (b'a' + p as u8) as char)).collect();
    let cell_of = |i: usize| (i % opts.plants, format!("cell-{}", 1 + i / opts.plants));
    // The demo's operator: the manager whose commands below the coordinator obeys and audits.
    let operator = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
    store.enroll_operator("demo-manager", &operator.verifying_key(), "swabctl demo", fleet::now_ms())?;
    let mut identities = Vec::with_capacity(opts.agents);
    for i in 0..opts.agents {
        let (p, cell) = cell_of(i);
        let identity = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
        store.enroll_cell(&plants[p], &cell, &identity.verifying_key(), "swabctl demo", fleet::now_ms())?;
        identities.push(identity);
    }
    // Demo-sized learning: refit once most of the first round's contact is pooled (measured: a 150k threshold
    // was only reached in the third round).
    let mut cfg = CoordinatorConfig::default();
    cfg.learning.refit_after_samples = 40_000;
    cfg.signing_key = Some(key.clone());
    cfg.publish_key = Some(key.verifying_key());
    cfg.dispatch_period = Duration::from_millis(200);
    let (coord_stop, coord_rx) = watch::channel(false);
    let dashboard = match opts.http {
        Some(addr) => {
            let token = opts.http_token.clone().unwrap_or_else(|| hex::encode(rand::random::<[u8; 32]>()));
            let login = OperatorToken { operator: "demo-manager".into(), sha256: token_digest(&token) };
            let d = Dashboard::bind(addr, false, vec![login])?;
            let url = format!("http://{}", d.local_addr()?);
            let line = format!("dashboard: {url} (log in as demo-manager with the token {token})");
            if opts.json {
                eprintln!("{line}");
            } else {
                say(false, &line);
            }
            Some(d)
        }
        None => None,
    };
    let coordinator = tokio::spawn(swab_coordinator::run_with_dashboard(
        coord_session.clone(),
        store,
        cfg,
        dashboard,
        coord_rx,
    ));
    let listening = format!(
        "coordinator listening on {} (store {})",
        listen.join(", "),
        dir.join("coordinator.db").display()
    );
    if opts.json {
        // Stdout carries the JSON summary at the end; an outside client needs the endpoints now.
        eprintln!("{listening}");
    } else {
        say(false, &listening);
    }

    // 4. The cells.
    let mut sites: Vec<(String, Vec<Site>)> = Vec::new();
    for (pi, plant) in plants.iter().enumerate() {
        let s = (0..opts.sites_per_plant)
            .map(|i| Site {
                id: format!("{}-s{:02}", plant.trim_start_matches("plant-"), i + 1),
                zone: 1 + ((i + pi) % 3) as u8,
                location: format!("{plant}, line {}, station {}", 1 + i / 3, 1 + i % 3),
                area_cm2: 100.0,
            })
            .collect();
        sites.push((plant.clone(), s));
    }
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let batch = SpongeBatch::draw(&mut rng);
    let batch_arrived = Arc::new(AtomicBool::new(false));
    let mut agents = Vec::new();
    for (i, identity) in identities.into_iter().enumerate() {
        let (p, cell) = cell_of(i);
        let plant = &plants[p];
        let session = net::open_peer(&[], std::slice::from_ref(&endpoint)).await?;
        let site_ids = sites[p].1.iter().map(|s| s.id.clone()).collect();
        let mut acfg = AgentConfig::new(
            plant,
            &cell,
            &opts.tool_type,
            site_ids,
            dir.join("agents").join(format!("{plant}-{cell}")),
            key.verifying_key(),
            identity,
        );
        acfg.bundle_poll = Duration::from_secs(1);
        acfg.status_period = Duration::from_millis(500);
        let physics = cell_physics(&sim, &mut rng);
        let new_tool = batch.apply(&physics.tool);
        let rig = SimCellRig::new(physics, &format!("{plant}-{cell}"))
            .map(|r| r.with_pace(opts.pace))
            .and_then(|r| r.with_batch_change(batch_arrived.clone(), new_tool))
            .map_err(anyhow::Error::msg)?;
        let exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default())
            .map_err(anyhow::Error::msg)?
            .with_telemetry_hz(50.0, sim.control_period_s)
            .with_recordings(dir.join("recordings"), true)
            .map_err(anyhow::Error::msg)?;
        let (stop, rx) = watch::channel(Shutdown::Run);
        let handle = tokio::spawn(fleet::run::<CellModelSet, _>(session.clone(), acfg, exec, rx));
        agents.push(DemoAgent { stop, handle, session });
    }
    let client =
        ApiClient::new(net::open_peer(&[], std::slice::from_ref(&endpoint)).await?, Duration::from_secs(5))
            .with_operator(operator);
    let n_agents = opts.agents;
    wait_for("every cell to report", Duration::from_secs(30), || async {
        let s = client.status().await.ok()?;
        (s.cells.iter().filter(|c| c.live && c.last_status.is_some()).count() >= n_agents).then_some(())
    })
    .await?;
    say(opts.json, &format!("{} simulated cells live in {} plants", opts.agents, opts.plants));

    // 5. Roll out the bundle and wait until every cell runs it.
    client.roll_out(&bundle).await?;
    let all_on = |s: &FleetStatus, v: u64| {
        s.cells
            .iter()
            .filter(|c| c.live)
            .all(|c| c.last_status.as_ref().and_then(|st| st.bundle.as_ref()).is_some_and(|b| b.version >= v))
    };
    if let Err(e) = wait_for("every cell to switch to bundle v1", Duration::from_secs(30), || async {
        let s = client.status().await.ok()?;
        all_on(&s, 1).then_some(())
    })
    .await
    {
        if let Ok(s) = client.status().await {
            eprint!("{}", tables::status_table(&s));
        }
        return Err(e);
    }
    say(opts.json, "model bundle v1 signed, published and running on every cell");

    // 6. Rounds.
    let rollout = |s: &FleetStatus| s.rollouts.first().map(|r| (r.version, r.state.clone()));
    let canary_on = |s: &FleetStatus, v: u64| {
        s.cells
            .iter()
            .any(|c| c.last_status.as_ref().and_then(|st| st.bundle.as_ref()).is_some_and(|b| b.version >= v))
    };
    let mut last_rollout = None;
    let mut rounds: Vec<(String, ResultsReply, f64, bool)> = Vec::new();
    for r in 0..opts.rounds {
        let round_id = format!("demo-round-{}", r + 1);
        if r + 1 == opts.batch_round {
            batch_arrived.store(true, Ordering::SeqCst);
            say(
                opts.json,
                &format!(
                    "\na new sponge batch reaches every cell: {:.0} % of the old stiffness, {:+.2} wetness",
                    100.0 * batch.stiffness_factor,
                    batch.added_wetness
                ),
            );
        }
        let new_batch = batch_arrived.load(Ordering::SeqCst);
        let req = DispatchRoundRequest {
            proto: PROTO_VERSION,
            round_id: Some(round_id.clone()),
            plants: sites
                .iter()
                .map(|(plant, s)| PlantSelection {
                    plant: plant.clone(),
                    selection: SiteSelection::Sites { sites: s.clone() },
                })
                .collect(),
            tool_type: opts.tool_type.clone(),
            target_force_n: opts.target_force_n,
            plan: ZigzagSpec::pulling(),
            min_bundle_version: None,
        };
        let t_round = Instant::now();
        let reply = client.dispatch(&req).await?;
        say(opts.json, &format!("\nround {round_id}: {} swabs dispatched", reply.tasks));
        let n = reply.tasks;
        let progress = Progress::new(n as u64, &round_id);
        let results = wait_for("the round's results", Duration::from_secs(600), || async {
            let r = client.results(Some(&round_id)).await.ok()?;
            let done = r.results.iter().filter(|x| !x.superseded).count();
            progress.inc((done as u64).saturating_sub(progress.position()));
            (done >= n).then_some(r)
        })
        .await?;
        progress.finish("swabs");
        let secs = t_round.elapsed().as_secs_f64();
        if !opts.json {
            print!("{}", tables::results_table(&results.results, false));
            let done = results.results.iter().filter(|x| x.report.metrics.is_some()).count();
            println!("{n} results in {secs:.1} s ({done} with metrics)");
            let (mean, by) = round_error(&results);
            let by: Vec<String> = by.iter().map(|(v, e, k)| format!("v{v} {e:.3} N x{k}")).collect();
            println!(
                "force error: mean RMSE {} ({})",
                mean.map_or("-".into(), |m| format!("{m:.3} N")),
                by.join(", ")
            );
        }
        let report_store = Store::open(&dir.join("coordinator.db"))?;
        match swab_coordinator::report::write_round_report(
            &report_store,
            &round_id,
            &dir.join("recordings"),
            &dir.join("reports"),
        ) {
            Ok(files) => say(
                opts.json,
                &format!(
                    "report: {} ({} recordings missing, {} damaged)",
                    files.html.display(),
                    files.missing_recordings.len(),
                    files.damaged_recordings.len()
                ),
            ),
            Err(e) => eprintln!("report for {round_id} failed: {e}"),
        }
        rounds.push((round_id, results, secs, new_batch));
        // Fleet learning: the cells' statistics are merged as they arrive, and when a refit is due the
        // coordinator starts a canary at once, often mid-round. Before the next round, let what changed since
        // the last round settle: a new canary switched in on its cell, or a decision rolled out to every cell.
        let status = client.status().await?;
        let now = rollout(&status);
        let settled = match &now {
            Some((v, state)) if state == "canary" => {
                let v = *v;
                wait_for("the canary cell to switch in its bundle", Duration::from_secs(60), || async {
                    let s = client.status().await.ok()?;
                    canary_on(&s, v).then_some(s)
                })
                .await
            }
            Some(_) if now != last_rollout => {
                wait_for("the decided rollout to reach every cell", Duration::from_secs(60), || async {
                    let s = client.status().await.ok()?;
                    let current = s.current_bundles.iter().map(|(_, v)| *v).max().unwrap_or(0);
                    all_on(&s, current).then_some(s)
                })
                .await
            }
            _ => Ok(status),
        };
        let changed = now != last_rollout;
        match settled {
            Ok(s) => match s.rollouts.first() {
                Some(r) if changed || r.state == "canary" => say(
                    opts.json,
                    &format!(
                        "fleet learning: {} v{} {} on {}/{}{}",
                        r.tool_type,
                        r.version,
                        r.state,
                        r.canary.plant,
                        r.canary.cell,
                        if r.note.is_empty() { String::new() } else { format!(" ({})", r.note) }
                    ),
                ),
                _ => say(opts.json, "fleet learning: no new model since the last round"),
            },
            Err(e) => eprintln!("fleet learning: {e}"),
        }
        last_rollout = now;
    }

    let status = client.status().await?;
    if opts.json {
        let summary = serde_json::json!({
            "identify_s": identify_s,
            "seed": opts.seed,
            "batch": {
                "round": opts.batch_round,
                "stiffness_factor": batch.stiffness_factor,
                "added_wetness": batch.added_wetness,
            },
            "rounds": rounds.iter().map(|(id, r, s, new_batch)| {
                let (mean, by) = round_error(r);
                serde_json::json!({
                    "round_id": id, "wall_s": s, "new_batch": new_batch,
                    "mean_force_rmse_n": mean,
                    "force_rmse_by_bundle": by.iter().map(|(v, e, k)| serde_json::json!({
                        "version": v, "mean_force_rmse_n": e, "swabs": k,
                    })).collect::<Vec<_>>(),
                    "results": r.results,
                })
            }).collect::<Vec<_>>(),
            "status": status,
            "dir": dir,
            "listen": listen,
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("\nforce error round by round (mean RMSE of the complete swabs):");
        for (id, r, _, new_batch) in &rounds {
            let (mean, by) = round_error(r);
            let by: Vec<String> = by.iter().map(|(v, e, k)| format!("v{v} {e:.3} N x{k}")).collect();
            println!(
                "  {id:<14} {:<10} {:>8}   {}",
                if *new_batch { "new batch" } else { "old batch" },
                mean.map_or("-".into(), |m| format!("{m:.3} N")),
                by.join(", ")
            );
        }
        println!("\nfleet status:");
        print!("{}", tables::status_table(&status));
        println!(
            "\nstore: {}\nrecordings (MCAP, open in Foxglove): {}\nreports (HTML): {}\nbundle signing key (demo only): {}\nagent state: {}\ntotal {:.1} s",
            dir.join("coordinator.db").display(),
            dir.join("recordings").display(),
            dir.join("reports").display(),
            dir.join("bundle-signing.key").display(),
            dir.join("agents").display(),
            t_start.elapsed().as_secs_f64()
        );
    }

    if let (Some(mut hold), Some(_)) = (opts.hold.clone(), opts.http) {
        say(opts.json, "the dashboard stays up until the demo is stopped (Ctrl-C)");
        let _ = hold.wait_for(|stop| *stop).await;
    }

    // 7. Shut down: cells finish, coordinator stops.
    for a in &agents {
        let _ = a.stop.send(Shutdown::Graceful);
    }
    for a in agents {
        match tokio::time::timeout(Duration::from_secs(30), a.handle).await {
            Ok(Ok(Ok(()))) => {}
            Ok(Ok(Err(e))) => eprintln!("agent ended with an error: {e}"),
            Ok(Err(e)) => eprintln!("agent task failed: {e}"),
            Err(_) => eprintln!("agent did not stop within 30 s"),
        }
        let _ = a.session.close().await;
    }
    let _ = coord_stop.send(true);
    match tokio::time::timeout(Duration::from_secs(10), coordinator).await {
        Ok(Ok(Ok(()))) => {}
        Ok(Ok(Err(e))) => bail!("coordinator failed: {e}"),
        Ok(Err(e)) => bail!("coordinator task failed: {e}"),
        Err(_) => bail!("coordinator did not stop within 10 s"),
    }
    let _ = client.session().close().await;
    let _ = coord_session.close().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_the_demo_did_not_make_is_emptied_only_with_force() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("d");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("thesis.tex"), "precious").unwrap();
        let refused = prepare_dir(&dir, false).unwrap_err().to_string();
        assert!(refused.contains("--force") && refused.contains(DEMO_MARKER), "{refused}");
        assert!(dir.join("thesis.tex").is_file(), "nothing is removed when refused");
        prepare_dir(&dir, true).unwrap();
        assert!(!dir.join("thesis.tex").exists() && dir.join(DEMO_MARKER).is_file());
    }

    #[test]
    fn the_demos_own_folder_an_empty_one_and_a_new_one_are_used() {
        let root = tempfile::tempdir().unwrap();
        let fresh = root.path().join("new/deeper");
        prepare_dir(&fresh, false).unwrap();
        std::fs::write(fresh.join("coordinator.db"), "old run").unwrap();
        prepare_dir(&fresh, false).unwrap();
        assert!(!fresh.join("coordinator.db").exists() && fresh.join(DEMO_MARKER).is_file());
        let empty = root.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        prepare_dir(&empty, false).unwrap();
        assert!(empty.join(DEMO_MARKER).is_file());
    }
}
