//! The coordinator service: parses arguments and settings, opens the store and the Zenoh session, runs
//! [`swab_coordinator::run`] and the report endpoint until SIGTERM or SIGINT (then a graceful stop).
//!
//! Settings: `--config PATH`, else `/etc/swabfleet/swab-coordinator.toml` when present, then `SWAB__*`
//! environment variables; the flags below override both. `swab-coordinator config check` prints the
//! effective settings with the source of each.

use std::path::PathBuf;
use swab_host::settings::BinarySettings;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use swab_coordinator::settings::Settings;
use swab_coordinator::{report, run, Store};
use swab_host::{init_logging, settings::Override};

#[derive(Parser)]
#[command(name = "swab-coordinator", about = "Swabfleet coordinator: dispatch, results, bundles over Zenoh")]
#[command(version)]
struct Cli {
    /// Settings file (TOML); default /etc/swabfleet/swab-coordinator.toml when it exists.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(flatten)]
    flags: Flags,
    #[command(subcommand)]
    command: Option<Command>,
}

/// Overrides of single settings (the last layer, over file and environment).
#[derive(Args)]
struct Flags {
    /// SQLite store, created if absent (`coordinator.db`).
    #[arg(long, global = true)]
    db: Option<PathBuf>,
    /// Zenoh endpoints to listen on (`zenoh.listen`; repeat the flag for several).
    #[arg(long, global = true)]
    listen: Vec<String>,
    /// Zenoh endpoints, e.g. a zenohd router, to connect to (`zenoh.connect`).
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// Hex ed25519 signing-key file, re-signs bundles on rollback (`coordinator.signing_key`).
    #[arg(long, global = true)]
    signing_key: Option<PathBuf>,
    /// Hex ed25519 public-key file: published bundles must be signed by it (`coordinator.publish_key`).
    #[arg(long, global = true)]
    publish_key: Option<PathBuf>,
}

impl Flags {
    fn overrides(&self) -> Vec<Override> {
        let path = |p: &PathBuf| p.display().to_string();
        let mut o = Vec::new();
        if let Some(p) = &self.db {
            o.push(Override::text("coordinator.db", "--db", path(p)));
        }
        if !self.listen.is_empty() {
            o.push(Override::list("zenoh.listen", "--listen", self.listen.clone()));
        }
        if !self.connect.is_empty() {
            o.push(Override::list("zenoh.connect", "--connect", self.connect.clone()));
        }
        if let Some(p) = &self.signing_key {
            o.push(Override::text("coordinator.signing_key", "--signing-key", path(p)));
        }
        if let Some(p) = &self.publish_key {
            o.push(Override::text("coordinator.publish_key", "--publish-key", path(p)));
        }
        o
    }
}

#[derive(Subcommand)]
enum Command {
    /// Runs the coordinator (the default).
    Run,
    /// The coordinator's settings.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Loads the settings (defaults, file, SWAB__* variables, flags), reads the key files, builds the
    /// Zenoh config and prints each key's effective value and where it came from.
    Check,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let settings = Settings::load_with(cli.config.as_deref(), cli.flags.overrides())?;
    match cli.command.unwrap_or(Command::Run) {
        Command::Config { command: ConfigCommand::Check } => {
            print!("{}", settings.check()?);
            Ok(())
        }
        Command::Run => {
            init_logging(&settings.values().log)?;
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            rt.block_on(serve(settings))
        }
    }
}

async fn serve(settings: Settings) -> anyhow::Result<()> {
    let config = settings.coordinator_config()?;
    let db = settings.store_path().to_path_buf();
    let store = Store::open(&db).with_context(|| format!("opening the store {}", db.display()))?;
    // The report endpoint reads on its own connection (WAL: it never blocks the coordinator's writes).
    let report_store = Store::open(&db).with_context(|| format!("opening the store {}", db.display()))?;
    let session = zenoh::open(settings.zenoh_config()?)
        .await
        .map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))?;
    tracing::info!(db = %db.display(), zenoh = %session.zid(), "coordinator starting");
    let (tx, rx) = tokio::sync::watch::channel(false);
    // SIGTERM (systemctl stop) or SIGINT (Ctrl-C): finish the offer and the commits in flight, then exit 0.
    let mut signals = swab_host::service::StopSignals::install().context("installing the stop signals")?;
    tokio::spawn(async move {
        let signal = signals.next().await;
        tracing::info!("{}: stopping", signal.name());
        let _ = tx.send(true);
    });
    let reports = tokio::spawn(report::serve(session.clone(), report_store, rx.clone()));
    let result = run(session.clone(), store, config, rx).await;
    reports.abort();
    session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    result.map_err(anyhow::Error::from)
}
