//! `swabctl`: the plant manager's CLI; talks to the coordinator's queryables under `swab/_coord/` and
//! fetches recordings from the agents (`swab/<plant>/<cell>/recordings/<task>`).
//!
//! Settings: `--config PATH`, else `/etc/swabfleet/swabctl.toml` when present, then `SWAB__*` environment
//! variables; `--connect` and `--timeout-ms` override both. `swabctl config check` prints them.

use std::path::PathBuf;
use swab_host::settings::BinarySettings;

use anyhow::Context;
use clap::{Parser, Subcommand};
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    BundleCommand, DispatchRoundRequest, LabVerdict, PlantSelection, RoundCommand, SampleCommand, Site,
    SiteSelection, PROTO_VERSION,
};
use swab_coordinator::bundle_file::check_before_publish;
use swab_coordinator::client::{ApiClient, RecordingFetcher};
use swab_coordinator::report::{fetch_round_report, FetchProgress};
use swab_coordinator::settings::SwabctlSettings;
use swab_coordinator::{export, samples, tables};
use swab_host::{init_logging, settings::Override, Progress};
use swabctl::demo;

#[derive(Parser)]
#[command(name = "swabctl", about = "Swabfleet plant-manager CLI")]
#[command(version)]
struct Args {
    /// Settings file (TOML); default /etc/swabfleet/swabctl.toml when it exists.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Zenoh endpoints to connect to: the coordinator, or a router (`zenoh.connect`; repeat for several).
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// How long to wait for each reply, milliseconds (`ctl.timeout_ms`).
    #[arg(long, global = true)]
    timeout_ms: Option<u64>,
    /// The operator's secret key file (`ctl.operator_key`): seals dispatch, retry and bundle commands.
    #[arg(long, global = true)]
    operator_key: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

impl Args {
    fn overrides(&self) -> Vec<Override> {
        let mut o = Vec::new();
        if !self.connect.is_empty() {
            o.push(Override::list("zenoh.connect", "--connect", self.connect.clone()));
        }
        if let Some(t) = self.timeout_ms {
            o.push(Override::text("ctl.timeout_ms", "--timeout-ms", t.to_string()));
        }
        if let Some(p) = &self.operator_key {
            o.push(Override::text("ctl.operator_key", "--operator-key", p.display().to_string()));
        }
        o
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Makes an operator key pair: OUT (secret, mode 0600; `[ctl] operator_key`) and OUT with extension
    /// `.pub`, which the coordinator's administrator enrols (`swab-coordinator operators enroll NAME --key
    /// OUT.pub`). Refuses to overwrite an existing key.
    Keygen {
        /// The secret key file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// One cell: clear its latched fault.
    Cell {
        #[command(subcommand)]
        cmd: CellCmd,
    },
    /// Sampling rounds.
    Round {
        #[command(subcommand)]
        cmd: RoundCmd,
    },
    /// Cells: live or not, busy, faults, bundle versions and refusals.
    Status {
        /// Print the coordinator's FleetStatus as JSON instead of tables.
        #[arg(long)]
        json: bool,
    },
    /// Stored results.
    Results {
        /// Only this round's results (default: every round).
        #[arg(long)]
        round: Option<String>,
        /// The sample records as CSV (one row per task's result in force, RFC 3339 times, units in the
        /// header, quality verdicts and lab results).
        #[arg(long)]
        csv: bool,
        /// Print the stored results as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Sample records: chain of custody, swab-quality verdict, lab results, follow-up after a positive.
    Sample {
        #[command(subcommand)]
        cmd: SampleCmd,
    },
    /// Sites by plant and zone with their sample history and trend.
    Sites {
        /// Only this plant's sites (default: every plant).
        #[arg(long)]
        plant: Option<String>,
        /// Hygienic zone 1-4.
        #[arg(long)]
        zone: Option<u8>,
        /// How many of each site's newest samples to list and take the trend over.
        #[arg(long, default_value_t = 10)]
        last: usize,
        /// Print the sites' histories as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Signed model bundles.
    Bundles {
        #[command(subcommand)]
        cmd: BundlesCmd,
    },
    /// Swab recordings (MCAP, open in Foxglove), fetched from the agents.
    Recordings {
        #[command(subcommand)]
        cmd: RecordingsCmd,
    },
    /// A round's HTML report (results, faults, per site a coverage heat map, force tracking and centroid
    /// error), with the recordings it needs fetched into DIR/recordings.
    Report {
        /// The round to report on.
        #[arg(long)]
        round: String,
        /// Output directory (created); the report is DIR/round-<R>.html.
        #[arg(long)]
        out: PathBuf,
    },
    /// swabctl's settings.
    Config {
        #[command(subcommand)]
        cmd: ConfigCmd,
    },
    /// The whole fleet in one process: an embedded coordinator and simulated cells on loopback; identifies,
    /// signs and rolls out a model bundle, dispatches sampling rounds, learns across cells (canary rollout)
    /// and prints the results.
    Demo {
        /// Plants.
        #[arg(long, default_value_t = 2)]
        plants: usize,
        /// Simulated cells in all, spread over the plants.
        #[arg(long, default_value_t = 6)]
        agents: usize,
        /// Where the store, keys, agent state, recordings and report go (emptied first if an earlier demo
        /// made it; any other non-empty folder is refused without --force).
        #[arg(long, default_value = "out/demo")]
        dir: PathBuf,
        /// Empty --dir even though the demo did not make it.
        #[arg(long)]
        force: bool,
        /// Print a JSON summary instead of tables.
        #[arg(long)]
        json: bool,
        /// Also listen on this Zenoh endpoint (e.g. tcp/0.0.0.0:7447; repeat for several) so that an outside
        /// Zenoh client can connect and watch; by default the demo is reachable on loopback only.
        #[arg(long)]
        listen: Vec<String>,
        /// Draws the cells' physics and noise and the mid-demo sponge batch change.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Serves the plant manager's dashboard on this loopback address (e.g. 127.0.0.1:8080); the demo
        /// prints the operator token to log in with, and keeps serving after the rounds until Ctrl-C.
        #[arg(long, value_name = "ADDR")]
        http: Option<std::net::SocketAddr>,
        /// Simulated seconds per wall second (1: real time, so that the dashboard's live view follows each
        /// swab; 0: flat out). Default: 1 with --http, else 0.
        #[arg(long)]
        pace: Option<f64>,
    },
}

#[derive(Subcommand)]
enum CellCmd {
    /// Clears the cell's latched safety fault so that it takes work again: a person's act, after inspecting
    /// the cell. Needs an enrolled operator key; the reason is recorded with the operator's name.
    Clear {
        /// Plant id.
        plant: String,
        /// Cell id within the plant.
        cell: String,
        /// What was inspected or done (1-500 characters), recorded in the audit trail.
        #[arg(long)]
        reason: String,
    },
}

#[derive(Subcommand)]
enum RoundCmd {
    /// Dispatches a sampling round: one swab per site of the plant (the sites of `--zone`, or those of
    /// `--sites-file`), at `--force-n`, sealed with the operator's key. The coordinator refuses a force
    /// outside its `[dispatch]` range (default 1-15 N) or a round over `max_round_tasks` sites, and
    /// nothing is dispatched then.
    Dispatch {
        /// The plant whose sites are swabbed.
        #[arg(long)]
        plant: String,
        /// Every known site of this hygienic zone (1-4).
        #[arg(long, conflicts_with = "sites_file")]
        zone: Option<u8>,
        /// A JSON array of sites ({id, zone, location, area_cm2}), registered by the dispatch.
        #[arg(long)]
        sites_file: Option<PathBuf>,
        /// The tool type the swabs need (a cell with another tool is never offered them).
        #[arg(long, default_value = "sponge-std")]
        tool: String,
        /// Target contact force, newtons (the coordinator's `[dispatch]` range, default 1-15 N).
        #[arg(long, default_value_t = 8.0)]
        force_n: f64,
        /// The zigzag plan spec (JSON, fields of `ZigzagSpec`, missing fields take defaults); default: pulling
        /// strokes across the handle over the 100x100 mm site, one pass.
        #[arg(long)]
        plan_file: Option<PathBuf>,
        /// The round's id (1-64 of A-Z a-z 0-9 _ - .; default: chosen by the coordinator). Dispatching
        /// an id again is refused, so a script can retry safely.
        #[arg(long)]
        round_id: Option<String>,
    },
    /// Swabs cut short (incomplete) are never redone on their own: retry them as new attempts, every
    /// incomplete task of `--round`, or the tasks named. The incomplete results stay on record.
    Retry {
        /// Every incomplete task of this round.
        #[arg(long)]
        round: Option<String>,
        /// Task ids to retry (each must be incomplete).
        tasks: Vec<String>,
    },
    /// Every round, newest first, with its tasks per state.
    List {
        /// Print the rounds as JSON.
        #[arg(long)]
        json: bool,
    },
    /// One round's progress: its tasks per state, and its cancellation if any.
    Show {
        /// The round's id.
        round: String,
        /// Print the round as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Withdraws the round's work not yet started (its tasks end `cancelled`; the cells drop their queued
    /// attempts when they next reconcile); a swab already running finishes and its result is stored. The
    /// reason is recorded.
    Cancel {
        /// The round's id.
        round: String,
        /// Why it is cancelled (1-500 characters), recorded with the operator's name.
        #[arg(long)]
        reason: String,
    },
}

#[derive(Subcommand)]
enum SampleCmd {
    /// One sample's record.
    Show {
        /// The sample id (its task id, as `swabctl results` lists it).
        sample: String,
        /// Print the record as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Enters what the lab found on a sample (needs an enrolled operator key; recorded in the audit trail).
    /// A later entry amends it; both stay on record.
    Result {
        /// The sample id (its task id).
        sample: String,
        /// What the lab found.
        verdict: LabVerdictArg,
        /// What was tested for or found, e.g. "Listeria monocytogenes".
        #[arg(long)]
        organism: String,
        /// Anything else the lab reported (method, count, lab reference).
        #[arg(long, default_value = "")]
        note: String,
    },
    /// The follow-up round after a positive: the site and its neighbours in the same zone; `--dispatch`
    /// dispatches it (needs an operator key).
    FollowUp {
        /// The positive sample's id (its task id).
        sample: String,
        /// Dispatch the proposed round (its id is fixed per sample, so it is dispatched at most once).
        #[arg(long)]
        dispatch: bool,
        /// Print the proposal as JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LabVerdictArg {
    Positive,
    Negative,
}

#[derive(Subcommand)]
enum RecordingsCmd {
    /// Fetches one task's recording from the agent of the cell that ran it, checks its sha256 and that
    /// it opens as a recording.
    Get {
        /// The task whose recording to fetch.
        task: String,
        /// Where to write it (default: ./<task>.mcap).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Loads the settings (defaults, file, SWAB__* variables, flags), builds the Zenoh config and prints
    /// each key's effective value and where it came from.
    Check,
}

#[derive(Subcommand)]
enum BundlesCmd {
    /// Lists the stored bundles of every tool type.
    List,
    /// Stores a signed envelope file (`swab-coordinator bundles sign`), sealed with the operator's key,
    /// after the checks an agent makes before it runs a bundle: format, signature by `--key`, payload
    /// digest, validity window, payload type, the models' dimensions and closed-loop stability, and the
    /// manifest's tool type against the models'. Nothing is sent when a check fails.
    Publish {
        /// The signed envelope (JSON).
        file: PathBuf,
        /// The public key the agents pin for bundles (the coordinator's, hex ed25519).
        #[arg(long)]
        key: PathBuf,
        /// Also make it the current bundle of its tool type (the cells are offered it at once).
        #[arg(long)]
        promote: bool,
    },
    /// Makes a stored bundle the current one of its tool type, announced to the cells.
    Promote {
        /// The tool type, e.g. sponge-std.
        tool: String,
        /// The stored bundle's version.
        version: u64,
    },
    /// Goes back to the tool type's previous bundle, re-issued under a new version so that every cell takes it.
    Rollback {
        /// The tool type, e.g. sponge-std.
        tool: String,
    },
}

async fn sample_command(cmd: SampleCmd, client: &ApiClient) -> anyhow::Result<()> {
    match cmd {
        SampleCmd::Show { sample, json } => {
            let r = client.samples(SampleCommand::Show { sample_id: sample }).await?;
            for s in &r.samples {
                if json {
                    println!("{}", serde_json::to_string_pretty(s)?);
                } else {
                    print!("{}", samples::sample_text(s));
                }
            }
        }
        SampleCmd::Result { sample, verdict, organism, note } => {
            let verdict = match verdict {
                LabVerdictArg::Positive => LabVerdict::Positive,
                LabVerdictArg::Negative => LabVerdict::Negative,
            };
            let r = client
                .samples(SampleCommand::LabResult { sample_id: sample.clone(), verdict, organism, note })
                .await?;
            for s in &r.samples {
                print!("{}", samples::sample_text(s));
            }
            if verdict == LabVerdict::Positive {
                println!("positive: see the follow-up round with `swabctl sample follow-up {sample}`");
            }
        }
        SampleCmd::FollowUp { sample, dispatch, json } => {
            let r = client.samples(SampleCommand::FollowUp { sample_id: sample }).await?;
            let p = r.follow_up.context("the coordinator proposed no follow-up")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&p)?);
            } else {
                print!("{}", samples::follow_up_text(&p));
            }
            if dispatch {
                let d = client.dispatch(&p.request).await?;
                println!("round {} dispatched: {} tasks", d.round_id, d.tasks);
            }
        }
    }
    Ok(())
}

fn read_json(path: &PathBuf) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    swab_host::cli::restore_sigpipe();
    let args = Args::parse();
    let settings = SwabctlSettings::load_with(args.config.as_deref(), args.overrides())?;
    if let Cmd::Config { cmd: ConfigCmd::Check } = args.cmd {
        print!("{}", settings.check()?);
        return Ok(());
    }
    if let Cmd::Keygen { out } = &args.cmd {
        let (public, id) = swab_host::keys::write_key_pair(out)?;
        println!(
            "operator key {id} written to {} (secret, 0600) and {} (public): have it enrolled with \
             `swab-coordinator operators enroll NAME --key {}`",
            out.display(),
            public.display(),
            public.display()
        );
        return Ok(());
    }
    init_logging(&settings.values().log)?;
    if let Cmd::Demo { plants, agents, dir, force, json, listen, seed, http, pace } = args.cmd {
        let hold = http.map(|_| {
            let (tx, rx) = tokio::sync::watch::channel(false);
            tokio::spawn(async move {
                let _ = tokio::signal::ctrl_c().await;
                let _ = tx.send(true);
            });
            rx
        });
        let pace = pace.unwrap_or(if http.is_some() { 1.0 } else { 0.0 });
        if !(pace.is_finite() && pace >= 0.0) {
            anyhow::bail!("--pace {pace}: give simulated seconds per wall second, 0 or more");
        }
        let opts = demo::DemoOptions {
            plants,
            agents,
            dir,
            force,
            json,
            listen,
            seed,
            http,
            hold,
            pace,
            ..demo::DemoOptions::default()
        };
        return demo::run(opts).await;
    }
    let session = zenoh::open(settings.zenoh_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))?;
    let mut client = ApiClient::new(session.clone(), settings.timeout());
    if let Some(key) = settings.operator_key()? {
        client = client.with_operator(key);
    }
    let result = command(args.cmd, &client, &settings).await;
    session.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    result
}

async fn command(cmd: Cmd, client: &ApiClient, settings: &SwabctlSettings) -> anyhow::Result<()> {
    match cmd {
        Cmd::Demo { .. } | Cmd::Config { .. } | Cmd::Keygen { .. } => unreachable!("handled in main"),
        Cmd::Recordings { cmd: RecordingsCmd::Get { task, out } } => {
            let out = out.unwrap_or_else(|| PathBuf::from(format!("{task}.mcap")));
            let fetcher = RecordingFetcher::new(client.session().clone(), settings.timeout());
            let mut bar: Option<Progress> = None;
            let mut on_bytes = |done: u64, total: u64| {
                let b = bar.get_or_insert_with(|| Progress::bytes(total, &format!("recording {task}")));
                b.set_position(done);
            };
            let r = fetcher.fetch_task(client, &task, &out, &mut on_bytes).await;
            if let Some(b) = &bar {
                b.finish(if r.is_ok() { "verified" } else { "failed" });
            }
            let r = r?;
            println!(
                "{}: {} bytes from {}/{} in {} chunks, sha256 {} verified{}",
                r.path.display(),
                r.size,
                r.plant,
                r.cell,
                r.chunks,
                r.sha256,
                if r.truncated { "; the recording is truncated (the swab was interrupted)" } else { "" }
            );
        }
        Cmd::Report { round, out } => {
            let fetcher = RecordingFetcher::new(client.session().clone(), settings.timeout());
            let mut bar: Option<Progress> = None;
            let mut on_progress = |p: FetchProgress<'_>| match p {
                FetchProgress::Start { tasks } => {
                    bar = Some(Progress::new(tasks as u64, &format!("report {round}")));
                }
                FetchProgress::Bytes { task_id, done, total } => {
                    if let Some(b) = &bar {
                        b.set_message(format!("{task_id} {} / {} kB", done / 1000, total / 1000));
                    }
                }
                FetchProgress::TaskDone { .. } => {
                    if let Some(b) = &bar {
                        b.inc(1);
                    }
                }
                FetchProgress::Writing => {
                    if let Some(b) = &bar {
                        b.set_message("writing the HTML");
                    }
                }
            };
            let r = fetch_round_report(client, &fetcher, &round, &out, &mut on_progress).await;
            if let Some(b) = &bar {
                b.finish(if r.is_ok() { "done" } else { "failed" });
            }
            let r = r?;
            println!(
                "wrote {} ({} tasks; recordings: {} fetched, {} already there, {} unavailable) in {}",
                r.files.html.display(),
                r.files.tasks,
                r.fetched.len(),
                r.reused.len(),
                r.failed.len(),
                r.recordings_dir.display()
            );
            for (task, e) in &r.failed {
                println!("  {task}: {e}");
            }
            for task in &r.files.damaged_recordings {
                println!("  {task}: recording truncated or unreadable (said so in the report)");
            }
        }
        Cmd::Round {
            cmd: RoundCmd::Dispatch { plant, zone, sites_file, tool, force_n, plan_file, round_id },
        } => {
            let selection = match (zone, sites_file) {
                (Some(zone), _) => SiteSelection::Zone { zone },
                (None, Some(f)) => {
                    SiteSelection::Sites { sites: serde_json::from_value::<Vec<Site>>(read_json(&f)?)? }
                }
                (None, None) => SiteSelection::All,
            };
            let plan = match plan_file {
                Some(f) => serde_json::from_value::<ZigzagSpec>(read_json(&f)?)
                    .with_context(|| format!("plan file {}", f.display()))?,
                None => ZigzagSpec::pulling(),
            };
            let req = DispatchRoundRequest {
                proto: PROTO_VERSION,
                round_id,
                plants: vec![PlantSelection { plant, selection }],
                tool_type: tool,
                target_force_n: force_n,
                plan,
                min_bundle_version: None,
            };
            let r = client.dispatch(&req).await?;
            println!("round {} dispatched: {} tasks", r.round_id, r.tasks);
        }
        Cmd::Round { cmd: RoundCmd::Retry { round, tasks } } => {
            if round.is_none() && tasks.is_empty() {
                anyhow::bail!("name a round (--round R) or the tasks to retry");
            }
            let r = client.retry(round.as_deref(), &tasks).await?;
            println!("{} tasks pending again: {}", r.retried.len(), r.retried.join(" "));
        }
        Cmd::Cell { cmd: CellCmd::Clear { plant, cell, reason } } => {
            let r = client.clear_fault(&plant, &cell, &reason).await?;
            match r.cleared {
                Some(fault) => println!("{plant}/{cell}: fault cleared ({fault}); the cell takes work again"),
                None => println!("{plant}/{cell} was not faulted: nothing cleared"),
            }
        }
        Cmd::Round { cmd: RoundCmd::List { json } } => {
            let r = client.rounds(RoundCommand::List).await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r.rounds)?);
            } else {
                print!("{}", tables::rounds_table(&r.rounds));
            }
        }
        Cmd::Round { cmd: RoundCmd::Show { round, json } } => {
            let r = client.rounds(RoundCommand::Show { round_id: round.clone() }).await?;
            if r.rounds.is_empty() {
                // Not success: a script checking a round must see that it does not exist.
                anyhow::bail!("no round {round}");
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&r.rounds)?);
            } else {
                print!("{}", tables::rounds_table(&r.rounds));
            }
        }
        Cmd::Round { cmd: RoundCmd::Cancel { round, reason } } => {
            let r = client.rounds(RoundCommand::Cancel { round_id: round, reason }).await?;
            print!("{}", tables::rounds_table(&r.rounds));
        }
        Cmd::Status { json } => {
            let s = client.status().await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", tables::status_table(&s));
            }
        }
        Cmd::Results { round, csv: true, .. } => {
            let r = client.samples(SampleCommand::List { round_id: round }).await?;
            print!("{}", export::samples_csv(&r.samples)?);
        }
        Cmd::Sample { cmd } => sample_command(cmd, client).await?,
        Cmd::Sites { plant, zone, last, json } => {
            let r = client.sites(plant.as_deref(), zone, last).await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r.sites)?);
            } else {
                print!("{}", samples::sites_text(&r.sites));
            }
        }
        Cmd::Results { round, csv, json } => {
            let r = client.results(round.as_deref()).await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r.results)?);
                return Ok(());
            }
            print!("{}", tables::results_table(&r.results, csv));
        }
        Cmd::Bundles { cmd: BundlesCmd::Publish { file, key, promote } } => {
            let bundle = checked_bundle(&file, &key)?;
            let m = &bundle.manifest;
            let r = client.bundles(BundleCommand::Publish { envelope: read_json(&file)? }).await?;
            println!("{}: {} v{} published", file.display(), m.tool_type, m.version);
            let r = if promote {
                let command = BundleCommand::Promote { tool_type: m.tool_type.clone(), version: m.version };
                let r = client.bundles(command).await?;
                println!("{} v{} is now current", m.tool_type, m.version);
                r
            } else {
                r
            };
            print_bundles(&r.bundles);
        }
        Cmd::Bundles { cmd } => {
            let command = match cmd {
                BundlesCmd::List => BundleCommand::List,
                BundlesCmd::Publish { .. } => unreachable!("handled above"),
                BundlesCmd::Promote { tool, version } => BundleCommand::Promote { tool_type: tool, version },
                BundlesCmd::Rollback { tool } => BundleCommand::Rollback { tool_type: tool },
            };
            let r = client.bundles(command).await?;
            print_bundles(&r.bundles);
        }
    }
    Ok(())
}

fn print_bundles(bundles: &[swab_common::proto::BundleListing]) {
    for b in bundles {
        println!(
            "{} v{} {} {}",
            b.tool_type,
            b.version,
            &b.payload_sha256[..12.min(b.payload_sha256.len())],
            if b.current { "CURRENT" } else { "" }
        );
    }
}

/// The envelope in `file`, after the checks an agent makes ([`check_before_publish`]) against `key`.
fn checked_bundle(file: &PathBuf, key: &PathBuf) -> anyhow::Result<swab_common::bundle::SignedBundle> {
    let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let bundle = swab_common::bundle::SignedBundle::from_json(&bytes)
        .with_context(|| format!("{} is not a bundle envelope", file.display()))?;
    let key_text = std::fs::read_to_string(key).with_context(|| format!("reading {}", key.display()))?;
    let pinned = swab_common::bundle::parse_verifying_key(&key_text)
        .with_context(|| format!("the key file {}", key.display()))?;
    let now_unix_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)?.as_secs() as i64;
    check_before_publish(&bundle, &pinned, now_unix_s)
        .with_context(|| format!("{} refused, nothing published", file.display()))?;
    Ok(bundle)
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every subcommand and flag says what it is, with its unit and range where it has them.
    #[test]
    fn every_subcommand_and_argument_has_help() {
        swab_host::cli::assert_documented(&super::Args::command());
    }
}
