//! Fleet scale (issue 6): `agents` simulated cells in `plants` plants against one coordinator process.
//!
//! ```text
//! cargo build --release -p swab-coordinator
//! cargo bench -p swabctl --bench fleet_scale -- [--agents 100] [--plants 3] [--swabs 300] [--small]
//! ```
//!
//! The coordinator is the real `swab-coordinator` binary (next to this benchmark's `deps/` folder, or
//! `SWAB_COORDINATOR_BIN`) in a child process, so that its peak memory
//! (`VmHWM` from `/proc/<pid>/status`) is its own. The agents are the real fleet link
//! ([`swab_agent::fleet::run`]), each with its own Zenoh session on loopback, each running real SA-KLQR swabs
//! on its own simulated cell ([`CellExecutor`] over [`SimCellRig`], virtual time, telemetry on, recordings off),
//! and publishing its learning statistics after every swab, which the coordinator ingests. `--small` swabs a
//! 3 x 3 cm site instead of the default 10 x 10 cm one, to see the fleet's own costs with less physics.
//!
//! Printed: time for a signed bundle to reach every agent (the last agent's status naming it), the round's
//! wall time from dispatch to the last result committed, results per second, the CPU time the swabs
//! themselves took, the coordinator's CPU (idle fleet, and per swab in the round) and its fleet refits, the
//! sizes on the wire (bundle envelope, one swab's learning statistics) and what one cell's check of a bundle
//! costs, and the coordinator's resident memory before and after, and its peak. Statuses and result acks are
//! watched on the agents' own sessions, so that waiting costs the coordinator nothing; the fleet's status is
//! asked of the coordinator only until every task is accepted (four times a second) and once per rollout.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use ed25519_dalek::SigningKey;
use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::SwabConfig;
use swab_agent::fleet::executor::CellExecutor;
use swab_agent::fleet::{self, AgentConfig, Live, Shutdown, SwabExecutor};
use swab_agent::identify::{identify, IdentifyConfig};
use swab_agent::sim::SimCellRig;
use swab_agent::sim::SimConfig;
use swab_common::bundle::{
    signing_key_file_text, verifying_key_file_text, BundleSpec, SignedBundle, VerifiedBundle,
};
use swab_common::models::CellModelSet;
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    self, AgentStatus, BundleCommand, Channel, DispatchRoundRequest, PlantSelection, ResultAck, Site,
    SiteSelection, TaskAssignment, TaskRef, PROTO_VERSION,
};
use swab_common::region_stats::CompactLearning;
use swab_coordinator::client::ApiClient;
use swab_coordinator::net;
use swabctl::demo::wait_for;
use tokio::sync::watch;

const TOOL: &str = "sponge-std";

struct Options {
    agents: usize,
    plants: usize,
    swabs: usize,
    small: bool,
    telemetry: bool,
    /// Swabs computing at once (default: the cores).
    cpus: usize,
}

fn options() -> anyhow::Result<Options> {
    let mut o = Options { agents: 100, plants: 3, swabs: 300, small: false, telemetry: true, cpus: 0 };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut number = |name: &str| -> anyhow::Result<usize> {
            let v = args.next().with_context(|| format!("{name} needs a value"))?;
            v.parse().with_context(|| format!("{name} {v}: not a count"))
        };
        match a.as_str() {
            "--agents" => o.agents = number("--agents")?,
            "--plants" => o.plants = number("--plants")?,
            "--swabs" => o.swabs = number("--swabs")?,
            "--small" => o.small = true,
            "--no-telemetry" => o.telemetry = false,
            "--swab-cpus" => o.cpus = number("--swab-cpus")?,
            "--bench" => {} // cargo bench passes it
            other => bail!("unknown argument {other} (--agents N --plants N --swabs N --small --no-telemetry --swab-cpus N)"),
        }
    }
    if o.plants == 0 || o.agents < o.plants || o.swabs == 0 {
        bail!("need --plants >= 1, --agents >= --plants and --swabs >= 1");
    }
    Ok(o)
}

/// The coordinator's child process; killed when dropped.
struct CoordinatorProcess(Child);

impl Drop for CoordinatorProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Resident and peak resident memory of a process, MiB, from `/proc/<pid>/status`.
fn memory_mib(pid: u32) -> anyhow::Result<(f64, f64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let field = |name: &str| -> anyhow::Result<f64> {
        let line = text.lines().find(|l| l.starts_with(name)).with_context(|| format!("no {name}"))?;
        let kib: f64 = line.split_whitespace().nth(1).context("no value")?.parse()?;
        Ok(kib / 1024.0)
    };
    Ok((field("VmRSS:")?, field("VmHWM:")?))
}

/// CPU time (user + system) of this process, s.
fn own_cpu_s() -> f64 {
    // SAFETY: an all-zero rusage is a valid value for getrusage to overwrite.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid, writable rusage.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return 0.0;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// CPU time (user + system) of another process, s, from `/proc/<pid>/stat`.
fn process_cpu_s(pid: u32) -> anyhow::Result<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // Fields after the command name (which may hold spaces) start at state; utime and stime are fields 14, 15.
    let rest = text.rsplit_once(')').context("malformed stat")?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 =
        f.get(11).context("no utime")?.parse::<f64>()? + f.get(12).context("no stime")?.parse::<f64>()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Ok(ticks / hz.max(1.0))
}

/// At most `permits` swabs compute at once. On a real fleet each cell computes on its own machine; here 100
/// simulated cells share 2 cores, and 100 CPU-bound swab threads would starve every agent's and the
/// coordinator's event loop (their share of the CPU would be 2 in 100), which measures the benchmark machine,
/// not the fleet. The cells queue for the CPU instead; the wait counts as swab time, not as fleet time.
struct Cpus {
    free: std::sync::Mutex<usize>,
    freed: std::sync::Condvar,
}

impl Cpus {
    fn run<T>(&self, f: impl FnOnce() -> T) -> T {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        while *free == 0 {
            free = self.freed.wait(free).unwrap_or_else(|p| p.into_inner());
        }
        *free -= 1;
        drop(free);
        let out = f();
        *self.free.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        self.freed.notify_one();
        out
    }
}

/// What the agents said, seen on their own sessions (a subscriber beside each agent's own puts and the acks
/// it is sent), so that waiting for a rollout or a round costs the coordinator nothing: the bundle version
/// of each cell's latest status, and the results acknowledged as newly stored.
#[derive(Default)]
struct Seen {
    versions: std::sync::Mutex<std::collections::HashMap<String, u64>>,
    acked: std::sync::Mutex<std::collections::HashSet<String>>,
}

impl Seen {
    fn on_version(&self, v: u64) -> usize {
        self.versions.lock().unwrap_or_else(|p| p.into_inner()).values().filter(|x| **x >= v).count()
    }

    fn acked(&self) -> usize {
        self.acked.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Subscribes on `session` (agent `plant/cell`'s own) to its statuses and result acks.
    async fn watch(
        self: &Arc<Self>,
        session: &zenoh::Session,
        plant: &str,
        cell: &str,
    ) -> anyhow::Result<Vec<zenoh::pubsub::Subscriber<()>>> {
        let name = format!("{plant}/{cell}");
        let seen = self.clone();
        let status = session
            .declare_subscriber(proto::cell_key(plant, cell, Channel::Status))
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                if let Some(b) = proto::decode::<AgentStatus>(&bytes).ok().and_then(|s| s.bundle) {
                    seen.versions.lock().unwrap_or_else(|p| p.into_inner()).insert(name.clone(), b.version);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("watching the statuses of {plant}/{cell}: {e}"))?;
        let seen = self.clone();
        let acks = session
            .declare_subscriber(proto::cell_key(plant, cell, Channel::ResultAck))
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                if let Ok(a) = proto::decode::<ResultAck>(&bytes) {
                    if a.newly_stored {
                        seen.acked.lock().unwrap_or_else(|p| p.into_inner()).insert(a.idempotency_key);
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("watching the result acks of {plant}/{cell}: {e}"))?;
        Ok(vec![status, acks])
    }
}

fn sign(models: &CellModelSet, version: u64, key: &SigningKey) -> anyhow::Result<SignedBundle> {
    let now = (fleet::now_ms() / 1000) as i64;
    let spec = BundleSpec {
        tool_type: TOOL.into(),
        version,
        created_unix_s: now - 10,
        expires_unix_s: now + 86_400,
    };
    Ok(SignedBundle::create(models, &spec, key)?)
}

/// Rolls `bundle` out and returns the seconds until the last agent's status reports it (seen on the agents'
/// own sessions). A cell running a fleet-learning canary keeps it until the canary is decided, so it is not
/// waited for.
async fn roll_out(
    client: &ApiClient,
    seen: &Seen,
    bundle: &SignedBundle,
    agents: usize,
) -> anyhow::Result<f64> {
    let canaries = client.status().await?.rollouts.iter().filter(|r| r.state == "canary").count();
    let t = Instant::now();
    client.roll_out(bundle).await?;
    let v = bundle.manifest.version;
    wait_for(&format!("every agent on v{v}"), Duration::from_secs(120), || async {
        (seen.on_version(v) + canaries >= agents).then_some(())
    })
    .await?;
    Ok(t.elapsed().as_secs_f64())
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let o = options()?;
    let dir = tempfile::tempdir()?;
    let root = dir.path();
    let key = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
    std::fs::write(root.join("publish.pub"), verifying_key_file_text(&key.verifying_key()))?;
    std::fs::write(root.join("signing.key"), signing_key_file_text(&key))?;

    let sim = SimConfig::default();
    let t = Instant::now();
    let models = {
        let sim = sim.clone();
        tokio::task::spawn_blocking(move || identify(&sim, &IdentifyConfig::default())).await??.models
    };
    eprintln!("identified the models in {:.1} s", t.elapsed().as_secs_f64());

    let mut plan = ZigzagSpec::pulling();
    if o.small {
        (plan.width, plan.height, plan.turn_radius) = (0.03, 0.03, 0.002);
    }
    // What a cell does with a bundle it fetched: parse the envelope, check signature and digest, parse and
    // validate the model set (closed-loop stability included), on one core.
    let envelope = sign(&models, 1, &key)?.to_json();
    let (verify_ms, verified) = {
        const VERIFIES: u32 = 5;
        let now_s = (fleet::now_ms() / 1000) as i64;
        let check = || {
            SignedBundle::from_json(&envelope)?.verify::<CellModelSet>(
                &key.verifying_key(),
                None,
                TOOL,
                now_s,
            )
        };
        let cpu_0 = own_cpu_s();
        for _ in 1..VERIFIES {
            check()?;
        }
        let verified = check()?;
        (1e3 * (own_cpu_s() - cpu_0) / VERIFIES as f64, verified)
    };
    // What a swab costs alone: the physics, the SA-KLQR loop and the learning statistics, on one core.
    let (solo_cpu_s, learning_bytes, learning_regions) = {
        let rig = SimCellRig::new(sim.clone(), "solo").map_err(anyhow::Error::msg)?;
        let mut exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default())
            .map_err(anyhow::Error::msg)?;
        const SOLO: u32 = 4;
        let cpu_0 = own_cpu_s();
        let (mut learning_bytes, mut learning_regions) = (0, 0);
        for i in 0..SOLO {
            let task_id = format!("solo-{i}");
            let task = TaskAssignment {
                proto: PROTO_VERSION,
                idempotency_key: proto::idempotency_key(&task_id, 0),
                task_id,
                attempt: 0,
                round_id: "solo".into(),
                plant: "plant-a".into(),
                cell: "solo".into(),
                site: Site { id: "s0".into(), zone: 1, location: "solo".into(), area_cm2: 100.0 },
                plan: plan.clone(),
                target_force_n: 10.0,
                tool_type: TOOL.into(),
                min_bundle_version: None,
                offer_deadline_ms: None,
            };
            let out = exec.execute(&task, Some(&verified), &Live::none());
            if out.metrics.is_none() {
                bail!("the solo swab {i} did not complete: {:?}", out.outcome);
            }
            // The message exactly as the agent publishes it (the seal adds its 113-byte attachment).
            let task_ref = TaskRef { task_id: task.task_id.clone(), attempt: task.attempt };
            let message =
                out.learning_message((task.plant.as_str(), task.cell.as_str(), TOOL), task_ref, Some(1));
            let bytes = message.as_ref().map_or(0, |m| proto::encode(m).len());
            if bytes > learning_bytes {
                learning_bytes = bytes;
                learning_regions = message
                    .map(|m| CompactLearning::decode(&m.stats).map(|c| c.regions.len()))
                    .transpose()?
                    .unwrap_or(0);
            }
        }
        ((own_cpu_s() - cpu_0) / SOLO as f64, learning_bytes, learning_regions)
    };
    eprintln!("one swab alone: {solo_cpu_s:.3} s of CPU");

    // Every cell's identity, enrolled in the store before the coordinator opens it.
    let plants: Vec<String> = (0..o.plants).map(|p| format!("plant-{}", (b'a' + p as u8) as char)).collect();
    let cell_of = |i: usize| (i % o.plants, format!("cell-{:03}", 1 + i / o.plants));
    let identities: Vec<SigningKey> = {
        let store = swab_coordinator::Store::open(&root.join("coordinator.db"))?;
        (0..o.agents)
            .map(|i| {
                let (p, cell) = cell_of(i);
                let identity = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
                store.enroll_cell(&plants[p], &cell, &identity.verifying_key(), "fleet_scale", 0)?;
                Ok(identity)
            })
            .collect::<anyhow::Result<_>>()?
    };
    let operator = SigningKey::from_bytes(&rand::random::<[u8; 32]>());
    swab_coordinator::Store::open(&root.join("coordinator.db"))?.enroll_operator(
        "bench",
        &operator.verifying_key(),
        "fleet_scale",
        0,
    )?;

    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let coordinator = start_coordinator(root, &endpoint)?;
    let pid = coordinator.0.id();
    let client =
        ApiClient::new(net::open_peer(&[], std::slice::from_ref(&endpoint)).await?, Duration::from_secs(10))
            .with_operator(operator);
    wait_for("the coordinator", Duration::from_secs(30), || async { client.status().await.ok() }).await?;

    // The plants' sites: `swabs` of them spread over the plants, every agent reaching all of its plant's.
    let sites: Vec<Vec<Site>> = (0..o.plants)
        .map(|p| {
            (0..o.swabs)
                .filter(|i| i % o.plants == p)
                .map(|i| Site {
                    id: format!("s{i:04}"),
                    zone: 1 + (i % 4) as u8,
                    location: format!("{}, station {i}", plants[p]),
                    area_cm2: if o.small { 9.0 } else { 100.0 },
                })
                .collect()
        })
        .collect();

    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let swab_cpus = if o.cpus == 0 { cores } else { o.cpus };
    let cpus = Arc::new(Cpus { free: std::sync::Mutex::new(swab_cpus), freed: std::sync::Condvar::new() });
    let t = Instant::now();
    let (mut agents, mut watchers, seen) = (Vec::new(), Vec::new(), Arc::new(Seen::default()));
    for (i, identity) in identities.into_iter().enumerate() {
        let (p, cell) = cell_of(i);
        let session = net::open_peer(&[], std::slice::from_ref(&endpoint)).await?;
        let mut cfg = AgentConfig::new(
            &plants[p],
            &cell,
            TOOL,
            sites[p].iter().map(|s| s.id.clone()).collect(),
            root.join("agents").join(format!("{}-{cell}", plants[p])),
            key.verifying_key(),
            identity,
        );
        cfg.queue_capacity = o.swabs;
        let rig =
            SimCellRig::new(sim.clone(), &format!("{}-{cell}", plants[p])).map_err(anyhow::Error::msg)?;
        let mut exec = CellExecutor::new(rig, SwabConfig::default(), SafetyConfig::default())
            .map_err(anyhow::Error::msg)?;
        if o.telemetry {
            exec = exec.with_telemetry_hz(50.0, sim.control_period_s);
        }
        let cpus = cpus.clone();
        let exec = move |task: &TaskAssignment,
                         bundle: Option<&VerifiedBundle<CellModelSet>>,
                         live: &Live| { cpus.run(|| exec.execute(task, bundle, live)) };
        watchers.extend(seen.watch(&session, &plants[p], &cell).await?);
        let (stop, rx) = watch::channel(Shutdown::Run);
        let handle = tokio::spawn(fleet::run::<CellModelSet, _>(session.clone(), cfg, exec, rx));
        agents.push((stop, handle, session));
    }
    wait_for("every agent to report", Duration::from_secs(120), || async {
        let s = client.status().await.ok()?;
        (s.cells.iter().filter(|c| c.live && c.last_status.is_some()).count() >= o.agents).then_some(())
    })
    .await?;
    let agents_s = t.elapsed().as_secs_f64();
    let (rss_idle, _) = memory_mib(pid)?;

    let rollout_1 = roll_out(&client, &seen, &sign(&models, 1, &key)?, o.agents).await?;
    // What idle cells cost: status at 1 Hz, bundle polls, outbox ticks, Zenoh keep-alives.
    let (idle_0, coord_idle_0, t_idle) = (own_cpu_s(), process_cpu_s(pid)?, Instant::now());
    tokio::time::sleep(Duration::from_secs(5)).await;
    let idle_s = t_idle.elapsed().as_secs_f64();
    let idle_cpu_pct = 100.0 * (own_cpu_s() - idle_0) / idle_s;
    let coord_idle_ms_per_s = 1e3 * (process_cpu_s(pid)? - coord_idle_0) / idle_s;

    let req = DispatchRoundRequest {
        proto: PROTO_VERSION,
        round_id: Some("scale-1".into()),
        plants: plants
            .iter()
            .zip(&sites)
            .map(|(plant, s)| PlantSelection {
                plant: plant.clone(),
                selection: SiteSelection::Sites { sites: s.clone() },
            })
            .collect(),
        tool_type: TOOL.into(),
        target_force_n: 10.0,
        plan,
        min_bundle_version: None,
    };
    let (own_cpu_0, coord_cpu_0) = (own_cpu_s(), process_cpu_s(pid)?);
    let t = Instant::now();
    let reply = client.dispatch(&req).await?;
    if reply.tasks != o.swabs {
        bail!("dispatched {} tasks, expected {}", reply.tasks, o.swabs);
    }
    // The fleet's status is asked four times a second until every task is accepted (each answer lists 100
    // cells: part of the coordinator's CPU in the round); the results are counted from the acks the agents
    // receive, and read from the coordinator once they are all in.
    let accepted_s = wait_for("every task accepted", Duration::from_secs(600), || async {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let s = client.status().await.ok()?;
        (s.pending_tasks == 0).then(|| t.elapsed().as_secs_f64())
    })
    .await?;
    let (api, swabs) = (&client, o.swabs);
    let (mut asked_acks, mut asked_at) = (0, Instant::now());
    let results = wait_for("every result committed", Duration::from_secs(3600), || {
        let acked = seen.acked();
        // Asked when the acks could cover the round and more came since, or every 5 s in any case.
        let ask = (acked >= swabs && acked > asked_acks) || asked_at.elapsed() > Duration::from_secs(5);
        if ask {
            (asked_acks, asked_at) = (acked, Instant::now());
        }
        async move {
            if !ask {
                return None;
            }
            let r = api.results(Some("scale-1")).await.ok()?;
            (r.results.iter().filter(|x| !x.superseded).count() >= swabs).then_some(r)
        }
    })
    .await?;
    let round_s = t.elapsed().as_secs_f64();
    let current: Vec<_> = results.results.iter().filter(|r| !r.superseded).collect();
    let complete = current.iter().filter(|r| r.report.metrics.is_some()).count();
    let superseded = results.results.len() - current.len();
    let (rss_after, peak) = memory_mib(pid)?;
    let agents_cpu_s = own_cpu_s() - own_cpu_0;
    let coord_cpu_s = process_cpu_s(pid)? - coord_cpu_0;
    let refits = Refits::in_log(&root.join("coordinator.log"))?;

    // A second bundle while the fleet is warm: the rollout a refit or a manager's promote causes.
    // Fleet learning may have signed refits meanwhile: the next version is above every stored one.
    let stored = client.bundles(BundleCommand::List).await?.bundles;
    let next = 1 + stored.iter().filter(|b| b.tool_type == TOOL).map(|b| b.version).max().unwrap_or(1);
    let rollout_2 = roll_out(&client, &seen, &sign(&models, next, &key)?, o.agents).await?;
    let (_, peak) = memory_mib(pid).map(|(r, p)| (r, p.max(peak)))?;

    let swab_cpu_s = solo_cpu_s * o.swabs as f64;
    let site = if o.small { "3x3 cm" } else { "10x10 cm" };
    println!(
        "\nfleet scale: {} agents in {} plants, one coordinator process, loopback, telemetry {}",
        o.agents,
        o.plants,
        if o.telemetry { "on (50 Hz of the swab's virtual time)" } else { "off" }
    );
    println!("| measure | value |");
    println!("|---|---|");
    println!("| agents started and reporting | {agents_s:.1} s |");
    println!("| bundle v1 to the last of {} agents | {rollout_1:.2} s |", o.agents);
    println!("| CPU of the {} idle agents (one core = 100 %) | {idle_cpu_pct:.0} % |", o.agents);
    println!("| CPU of the coordinator with the fleet idle (statuses, bundle polls) | {coord_idle_ms_per_s:.1} ms per s |");
    println!("| signed bundle envelope | {:.1} KiB |", envelope.len() as f64 / 1024.0);
    println!("| one cell's check of a fetched bundle (parse, signature, digest, validate), CPU | {verify_ms:.1} ms |");
    println!("| round of {} swabs ({site} site): every task accepted | {accepted_s:.1} s |", o.swabs);
    println!("| round of {} swabs: every result committed | {round_s:.1} s |", o.swabs);
    println!("| results per second | {:.1} |", o.swabs as f64 / round_s);
    println!("| complete swabs (with metrics) | {complete} of {} |", o.swabs);
    println!("| superseded attempts (an offer re-sent after its reply timed out) | {superseded} |");
    println!("| swabs computing at once (the simulated arms' share of the cores) | {swab_cpus} |");
    println!("| one swab alone (physics, SA-KLQR loop, learning statistics), CPU | {solo_cpu_s:.3} s |");
    println!("| CPU time of the agents' process in the round | {agents_cpu_s:.1} s |");
    println!("| of which the swabs (swabs x one swab alone) | {swab_cpu_s:.1} s |");
    println!(
        "| of which the fleet link (queue, outbox, status, telemetry, Zenoh) per swab | {:.0} ms |",
        1e3 * (agents_cpu_s - swab_cpu_s) / o.swabs as f64
    );
    println!("| CPU time of the coordinator in the round | {coord_cpu_s:.1} s |");
    println!(
        "| CPU in the round / (wall x cores) | {:.0} % |",
        100.0 * (agents_cpu_s + coord_cpu_s) / (round_s * cores as f64)
    );
    println!("| bundle v{next} to the last of {} agents, after the round | {rollout_2:.2} s |", o.agents);
    println!(
        "| learning statistics of one swab on the wire (largest of the solo swabs) | {:.1} KiB ({learning_bytes} bytes, {learning_regions} regions) |",
        learning_bytes as f64 / 1024.0
    );
    let coordinator_cpu_ms_per_swab = 1e3 * coord_cpu_s / o.swabs as f64;
    println!("| coordinator CPU per swab in the round | {coordinator_cpu_ms_per_swab:.1} ms |");
    println!(
        "| fleet refits in the round (each fits 12 regions and runs the closed-loop twin): canary started / no region improved / refused by the twin | {} / {} / {} |",
        refits.canaries, refits.no_improvement, refits.refused
    );
    println!("| coordinator resident memory, idle / after the round | {rss_idle:.0} / {rss_after:.0} MiB |");
    println!("| coordinator peak resident memory (VmHWM) | {peak:.0} MiB |");
    println!("| machine | {cores} cores |");
    let figures = serde_json::json!({
        "agents": o.agents,
        "plants": o.plants,
        "swabs": o.swabs,
        "small_site": o.small,
        "rollout_last_agent_s": rollout_1,
        "rollout_after_round_s": rollout_2,
        "coordinator_cpu_ms_per_swab": coordinator_cpu_ms_per_swab,
        "results_committed_s": round_s,
        "swabs_complete": complete,
        "coordinator_peak_mib": peak,
        "learning_stats_bytes_per_swab": learning_bytes,
        "learning_stats_regions_per_swab": learning_regions,
        "coordinator_idle_cpu_ms_per_s": coord_idle_ms_per_s,
        "bundle_envelope_bytes": envelope.len(),
        "bundle_check_cpu_ms": verify_ms,
        "cores": cores,
        "refits_in_round": refits.canaries + refits.no_improvement + refits.refused,
    });
    let out = bench_dir()?.join("fleet_scale.json");
    std::fs::write(&out, serde_json::to_string_pretty(&figures)?)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("figures written to {}", out.display());

    drop(watchers);
    for (stop, _, _) in &agents {
        let _ = stop.send(Shutdown::Graceful);
    }
    for (_, handle, session) in agents {
        let _ = tokio::time::timeout(Duration::from_secs(30), handle).await;
        let _ = session.close().await;
    }
    let _ = client.session().close().await;
    drop(coordinator);
    Ok(())
}

/// `target/bench/` (`CARGO_TARGET_DIR/bench` when set, else three levels above this benchmark's binary,
/// `target/<profile>/deps/fleet_scale-*`), created when missing.
fn bench_dir() -> anyhow::Result<PathBuf> {
    let target = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(t) => PathBuf::from(t),
        None => {
            let exe = std::env::current_exe().context("locating the benchmark binary")?;
            exe.ancestors()
                .nth(3)
                .context("the benchmark binary is not under target/<profile>/deps")?
                .to_path_buf()
        }
    };
    let dir = target.join("bench");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// The fleet refits the coordinator logged (its log is at the default level, info).
struct Refits {
    canaries: usize,
    no_improvement: usize,
    refused: usize,
}

impl Refits {
    fn in_log(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let count =
            |what: &str| text.lines().filter(|l| l.contains("fleet refit") && l.contains(what)).count();
        Ok(Refits {
            canaries: count("; canary on"),
            no_improvement: count("improved no region"),
            refused: count("nothing signed"),
        })
    }
}

/// The `swab-coordinator` binary: `SWAB_COORDINATOR_BIN`, else the one in this profile's target folder
/// (another package's binary, so cargo does not build it for this benchmark).
fn coordinator_binary() -> anyhow::Result<PathBuf> {
    if let Some(p) = std::env::var_os("SWAB_COORDINATOR_BIN") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("locating the benchmark binary")?;
    let bin = exe
        .parent()
        .and_then(Path::parent)
        .map(|profile_dir| profile_dir.join("swab-coordinator"))
        .filter(|p| p.is_file());
    match bin {
        Some(p) => Ok(p),
        None => bail!(
            "no swab-coordinator binary next to {}: build it first (cargo build --release -p swab-coordinator) \
             or set SWAB_COORDINATOR_BIN",
            exe.display()
        ),
    }
}

fn start_coordinator(root: &Path, endpoint: &str) -> anyhow::Result<CoordinatorProcess> {
    let log: PathBuf = root.join("coordinator.log");
    let child = Command::new(coordinator_binary()?)
        .arg("--db")
        .arg(root.join("coordinator.db"))
        .args(["--listen", endpoint])
        .arg("--publish-key")
        .arg(root.join("publish.pub"))
        .arg("--signing-key")
        .arg(root.join("signing.key"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log)?)
        .spawn()
        .context("starting swab-coordinator")?;
    Ok(CoordinatorProcess(child))
}
