//! The coordinator service: parses arguments, opens the store and the Zenoh session, runs until Ctrl-C.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use swab_common::bundle::{parse_signing_key, parse_verifying_key};
use swab_coordinator::{net, run, CoordinatorConfig, Store};

#[derive(Parser)]
#[command(about = "Swabfleet coordinator: dispatch, results, bundles over Zenoh")]
struct Args {
    /// SQLite store (created if absent).
    #[arg(long, default_value = "swabfleet.db")]
    db: PathBuf,
    /// Zenoh endpoints to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    listen: Vec<String>,
    /// Zenoh endpoints (e.g. a zenohd router) to connect to.
    #[arg(long)]
    connect: Vec<String>,
    /// Hex ed25519 signing-key file, used to re-sign bundles on rollback.
    #[arg(long)]
    signing_key: Option<PathBuf>,
    /// Hex ed25519 public-key file: published bundles must be signed by it.
    #[arg(long)]
    publish_key: Option<PathBuf>,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).init();
    let args = Args::parse();
    let mut config = CoordinatorConfig::default();
    if let Some(p) = &args.signing_key {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        config.signing_key =
            Some(parse_signing_key(&text).with_context(|| format!("parsing {}", p.display()))?);
    }
    if let Some(p) = &args.publish_key {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        config.publish_key =
            Some(parse_verifying_key(&text).with_context(|| format!("parsing {}", p.display()))?);
    }
    let store = Store::open(&args.db).with_context(|| format!("opening {}", args.db.display()))?;
    let session = net::open_peer(&args.listen, &args.connect).await?;
    let (tx, rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        let _ = tx.send(true);
    });
    run(session.clone(), store, config, rx).await?;
    session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
