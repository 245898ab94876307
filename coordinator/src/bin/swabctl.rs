//! `swabctl`: the plant manager's CLI; talks to the coordinator's queryables under `swab/_coord/`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    BundleCommand, DispatchRoundRequest, PlantSelection, Site, SiteSelection, PROTO_VERSION,
};
use swab_coordinator::client::ApiClient;
use swab_coordinator::{demo, net, tables};

#[derive(Parser)]
#[command(about = "Swabfleet plant-manager CLI")]
struct Args {
    /// The coordinator's Zenoh endpoint.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Sampling rounds.
    Round {
        #[command(subcommand)]
        cmd: RoundCmd,
    },
    /// Cells: live or not, busy, faults, bundle versions and refusals.
    Status {
        #[arg(long)]
        json: bool,
    },
    /// Stored results.
    Results {
        #[arg(long)]
        round: Option<String>,
        #[arg(long)]
        csv: bool,
        #[arg(long)]
        json: bool,
    },
    /// Signed model bundles.
    Bundles {
        #[command(subcommand)]
        cmd: BundlesCmd,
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
        /// Where the store, keys, agent state, recordings and report go (emptied first).
        #[arg(long, default_value = "out/demo")]
        dir: PathBuf,
        /// Print a JSON summary instead of tables.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum RoundCmd {
    Dispatch {
        #[arg(long)]
        plant: String,
        /// Every known site of this hygienic zone (1-4).
        #[arg(long, conflicts_with = "sites_file")]
        zone: Option<u8>,
        /// A JSON array of sites ({id, zone, location, area_cm2}), registered by the dispatch.
        #[arg(long)]
        sites_file: Option<PathBuf>,
        #[arg(long, default_value = "sponge-std")]
        tool: String,
        #[arg(long, default_value_t = 8.0)]
        force_n: f64,
        /// The zigzag plan spec (JSON, fields of `ZigzagSpec`, missing fields take defaults); default: pulling
        /// strokes across the handle over the 100x100 mm site, one pass.
        #[arg(long)]
        plan_file: Option<PathBuf>,
        #[arg(long)]
        round_id: Option<String>,
    },
    /// Swabs cut short (incomplete) are never redone on their own: retry them as new attempts, every
    /// incomplete task of `--round`, or the tasks named. The incomplete results stay on record.
    Retry {
        #[arg(long)]
        round: Option<String>,
        tasks: Vec<String>,
    },
}

#[derive(Subcommand)]
enum BundlesCmd {
    List,
    /// Store a signed envelope file.
    Publish {
        file: PathBuf,
    },
    Promote {
        tool: String,
        version: u64,
    },
    Rollback {
        tool: String,
    },
}

fn read_json(path: &PathBuf) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Cmd::Demo { plants, agents, dir, json } = args.cmd {
        let opts = demo::DemoOptions { plants, agents, dir, json, ..demo::DemoOptions::default() };
        return demo::run(opts).await;
    }
    let session = net::open_peer(&[], std::slice::from_ref(&args.connect)).await?;
    let client = ApiClient::new(session.clone(), Duration::from_secs(5));
    match args.cmd {
        Cmd::Demo { .. } => unreachable!("handled above"),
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
        Cmd::Status { json } => {
            let s = client.status().await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", tables::status_table(&s));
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
        Cmd::Bundles { cmd } => {
            let command = match cmd {
                BundlesCmd::List => BundleCommand::List,
                BundlesCmd::Publish { file } => BundleCommand::Publish { envelope: read_json(&file)? },
                BundlesCmd::Promote { tool, version } => BundleCommand::Promote { tool_type: tool, version },
                BundlesCmd::Rollback { tool } => BundleCommand::Rollback { tool_type: tool },
            };
            let r = client.bundles(command).await?;
            for b in r.bundles {
                println!(
                    "{} v{} {} {}",
                    b.tool_type,
                    b.version,
                    &b.payload_sha256[..12.min(b.payload_sha256.len())],
                    if b.current { "CURRENT" } else { "" }
                );
            }
        }
    }
    session.close().await.map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    Ok(())
}
