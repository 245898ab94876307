//! `swabctl`: the plant manager's CLI; talks to the coordinator's queryables under `swab/_coord/`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use swab_common::plan::ZigzagSpec;
use swab_common::proto::{
    self, ApiReply, BundleCommand, BundleCommandReply, BundleCommandRequest, CoordEndpoint,
    DispatchRoundReply, DispatchRoundRequest, FleetStatus, Outcome, PlantSelection, ResultsQuery,
    ResultsReply, Site, SiteSelection, PROTO_VERSION,
};
use swab_coordinator::net;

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

async fn call<T: serde::de::DeserializeOwned>(
    session: &zenoh::Session,
    endpoint: CoordEndpoint,
    payload: Vec<u8>,
) -> anyhow::Result<T> {
    let key = proto::coord_key(endpoint);
    let replies = session
        .get(&key)
        .payload(payload)
        .timeout(Duration::from_secs(5))
        .await
        .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(sample) = r.result() {
            return match serde_json::from_slice::<ApiReply<T>>(&sample.payload().to_bytes())? {
                ApiReply::Ok { body, .. } => Ok(body),
                ApiReply::Err { error, .. } => bail!("coordinator refused: {error}"),
            };
        }
    }
    bail!("no coordinator answered on {key} (is it running and reachable?)")
}

fn read_json(path: &PathBuf) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let session = net::open_peer(&[], std::slice::from_ref(&args.connect)).await?;
    match args.cmd {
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
            let r: DispatchRoundReply = call(&session, CoordEndpoint::Dispatch, proto::encode(&req)).await?;
            println!("round {} dispatched: {} tasks", r.round_id, r.tasks);
        }
        Cmd::Status { json } => {
            let s: FleetStatus = call(&session, CoordEndpoint::Status, Vec::new()).await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                println!(
                    "{:<12} {:<12} {:<5} {:<10} {:>5} {:>6} {:>7}  refusal",
                    "plant", "cell", "live", "state", "queue", "outbox", "bundle"
                );
                for c in &s.cells {
                    let st = c.last_status.as_ref();
                    let state = st.map(|s| match &s.state {
                        proto::CellState::Idle => "idle".to_string(),
                        proto::CellState::Busy { .. } => "busy".to_string(),
                        proto::CellState::Faulted { fault } => format!("FAULT {fault}"),
                    });
                    println!(
                        "{:<12} {:<12} {:<5} {:<10} {:>5} {:>6} {:>7}  {}",
                        c.plant,
                        c.cell,
                        if c.live { "yes" } else { "no" },
                        state.unwrap_or_else(|| "-".into()),
                        st.map(|s| s.queue_len).unwrap_or(0),
                        st.map(|s| s.outbox_len).unwrap_or(0),
                        st.and_then(|s| s.bundle.as_ref())
                            .map(|b| format!("v{}", b.version))
                            .unwrap_or_else(|| "-".into()),
                        st.and_then(|s| s.bundle_refusal.as_ref())
                            .map(|r| r.reason.clone())
                            .unwrap_or_default()
                    );
                }
                println!("pending tasks: {}; current bundles: {:?}", s.pending_tasks, s.current_bundles);
            }
        }
        Cmd::Results { round, csv, json } => {
            let r: ResultsReply = call(
                &session,
                CoordEndpoint::Results,
                proto::encode(&ResultsQuery { proto: PROTO_VERSION, round_id: round }),
            )
            .await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r.results)?);
                return Ok(());
            }
            let sep = if csv { "," } else { " " };
            let header = [
                "task",
                "attempt",
                "plant",
                "cell",
                "site",
                "sample",
                "outcome",
                "coverage_pct",
                "force_rmse_n",
                "centroid_mm",
                "fuzzy_en",
                "duration_s",
                "bundle",
                "superseded",
            ];
            println!("{}", header.join(sep));
            for s in &r.results {
                let x = &s.report;
                let m = x.metrics.as_ref();
                let f = |v: Option<f64>| v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
                let outcome = match &x.outcome {
                    Outcome::Complete => "complete".to_string(),
                    Outcome::Incomplete { reason } => format!("incomplete: {reason}"),
                };
                let row = [
                    x.task_id.clone(),
                    x.attempt.to_string(),
                    x.plant.clone(),
                    x.cell.clone(),
                    x.site_id.clone(),
                    x.sample_id.clone(),
                    if csv { format!("\"{outcome}\"") } else { outcome },
                    f(m.map(|m| m.coverage_pct)),
                    f(m.map(|m| m.force_rmse_n)),
                    f(m.map(|m| m.centroid_error_mm)),
                    f(m.map(|m| m.fuzzy_en)),
                    f(m.map(|m| m.duration_s)),
                    x.bundle_version.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
                    s.superseded.to_string(),
                ];
                println!("{}", row.join(sep));
            }
        }
        Cmd::Bundles { cmd } => {
            let command = match cmd {
                BundlesCmd::List => BundleCommand::List,
                BundlesCmd::Publish { file } => BundleCommand::Publish { envelope: read_json(&file)? },
                BundlesCmd::Promote { tool, version } => BundleCommand::Promote { tool_type: tool, version },
                BundlesCmd::Rollback { tool } => BundleCommand::Rollback { tool_type: tool },
            };
            let req = BundleCommandRequest { proto: PROTO_VERSION, command };
            let r: BundleCommandReply = call(&session, CoordEndpoint::Bundles, proto::encode(&req)).await?;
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
