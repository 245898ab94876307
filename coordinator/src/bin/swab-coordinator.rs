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
use swab_common::bundle::{key_id, parse_verifying_key};
use swab_coordinator::bundle_file::{sign_models, SignOptions};
use swab_coordinator::settings::Settings;
use swab_coordinator::{report, run_with_dashboard, Store};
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
    /// Serves the plant manager's dashboard on this address, e.g. 127.0.0.1:8080 (`http.listen`; loopback
    /// unless `http.allow_remote`); operators log in with a token from `operators token NAME`.
    #[arg(long, global = true, value_name = "ADDR")]
    http: Option<String>,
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
        if let Some(a) = &self.http {
            o.push(Override::text("http.listen", "--http", a.clone()));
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
    /// Cell enrolment, in the store (`coordinator.db`): the public key each cell seals its messages with.
    /// A cell that is not enrolled is never listed and nothing it sends is believed.
    Cells {
        #[command(subcommand)]
        command: CellsCommand,
    },
    /// Operator enrolment, in the store: whose sealed commands (dispatch, retry, bundles) are obeyed.
    Operators {
        #[command(subcommand)]
        command: OperatorsCommand,
    },
    /// Model bundle files.
    Bundles {
        #[command(subcommand)]
        command: BundlesCommand,
    },
    /// The audit trail: every operator command with who, when and what came of it, newest first.
    Audit {
        /// At most this many entries.
        #[arg(long, default_value_t = 50)]
        limit: usize,
    },
    /// Deployment files generated from an inventory of plants and cells.
    Deploy {
        #[command(subcommand)]
        command: DeployCommand,
    },
}

#[derive(Subcommand)]
enum DeployCommand {
    /// Writes the zenohd configs with their access-control lists (`plant-router-<plant>.json5` per plant,
    /// `enterprise-router.json5`) for every plant and cell of the inventory. Add a cell to the inventory and
    /// render again; never edit the ACLs by hand.
    Routers {
        /// The inventory (TOML: `[enterprise]`, `[[plants]]` with `id` and `cells`; see deploy/inventory.toml;
        /// `deploy/dev-ca.sh` writes one for the cells it issued certificates to).
        #[arg(long)]
        inventory: PathBuf,
        /// Folder the configs are written to (created if absent).
        #[arg(long)]
        out: PathBuf,
        /// Writes nothing; exits 1 if a file in `--out` differs from what the inventory renders.
        #[arg(long)]
        check: bool,
    },
}

#[derive(Subcommand)]
enum OperatorsCommand {
    /// Enrols operator NAME with the public key in `--key` (from `swabctl keygen`), replacing an earlier key.
    Enroll {
        /// The operator's name as the audit trail records it (1-64 of A-Z a-z 0-9 _ - .).
        name: String,
        /// The operator's public-key file (hex ed25519).
        #[arg(long)]
        key: PathBuf,
        /// Who enrols them and why.
        #[arg(long, default_value = "")]
        note: String,
    },
    /// Makes a dashboard login token for operator NAME: prints the token (give it to them) and the
    /// `[http.operator_tokens]` line (its SHA-256) for the settings file.
    Token {
        /// The enrolled operator's name.
        name: String,
    },
    /// Lists the enrolled operators with their key ids.
    List,
    /// Revokes operator NAME: their commands are refused from now on.
    Revoke {
        /// The operator's name.
        name: String,
    },
}

#[derive(Subcommand)]
enum CellsCommand {
    /// Enrols PLANT/CELL with the public key in `--key` (replacing an earlier key: a re-keyed cell).
    Enroll {
        /// Plant id (1-64 of A-Z a-z 0-9 _ - .).
        plant: String,
        /// Cell id within the plant.
        cell: String,
        /// The cell's public-key file (hex ed25519, as `swab-agent keygen` writes it).
        #[arg(long)]
        key: PathBuf,
        /// Who enrols it and why, kept with the enrolment.
        #[arg(long, default_value = "")]
        note: String,
    },
    /// Lists the enrolled cells with their key ids.
    List,
    /// Revokes PLANT/CELL: from now on nothing it sends is believed, and it is no longer offered work.
    Revoke {
        /// Plant id.
        plant: String,
        /// Cell id within the plant.
        cell: String,
    },
}

#[derive(Subcommand)]
enum BundlesCommand {
    /// Signs a model set (`swab-agent identify --out models.json`) with the coordinator's signing key
    /// (`coordinator.signing_key`, the key every agent pins) into a bundle envelope that `swabctl bundles
    /// publish` stores. The models are checked first (they parse, dimensions, closed-loop stability).
    Sign {
        /// The model set, JSON as `swab-agent identify` writes it.
        #[arg(long)]
        models: PathBuf,
        /// The envelope to write (refused when it exists).
        #[arg(long)]
        out: PathBuf,
        /// Bundle version, at least 1; must be newer than every version the cells have run.
        #[arg(long)]
        version: u64,
        /// Tool type the bundle targets (default: the models' own; must match them).
        #[arg(long)]
        tool_type: Option<String>,
        /// Validity from now, days (1 to 366).
        #[arg(long, default_value_t = 30)]
        valid_days: u32,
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
        Command::Cells { command } => cells(&settings, command),
        Command::Operators { command } => operators(&settings, command),
        Command::Bundles {
            command: BundlesCommand::Sign { models, out, version, tool_type, valid_days },
        } => {
            let key = settings.coordinator_config()?.signing_key.ok_or_else(|| {
                anyhow::anyhow!(
                    "no signing key: set coordinator.signing_key (or --signing-key) to sign bundles"
                )
            })?;
            let text =
                std::fs::read_to_string(&models).with_context(|| format!("reading {}", models.display()))?;
            let now_unix_s = (now_ms()? / 1000) as i64;
            let opts = SignOptions { tool_type, version, valid_days, now_unix_s };
            let bundle =
                sign_models(&text, &key, &opts).with_context(|| format!("signing {}", models.display()))?;
            let mut file =
                std::fs::OpenOptions::new().write(true).create_new(true).open(&out).with_context(|| {
                    format!("creating {} (an existing file is not overwritten)", out.display())
                })?;
            std::io::Write::write_all(&mut file, &bundle.to_json())
                .with_context(|| format!("writing {}", out.display()))?;
            let m = &bundle.manifest;
            println!(
                "{}: {} v{} signed by key {}, valid until unix {} ({valid_days} days), payload sha256 {}",
                out.display(),
                m.tool_type,
                m.version,
                m.key_id,
                m.expires_unix_s,
                &m.payload_sha256[..12]
            );
            Ok(())
        }
        Command::Audit { limit } => {
            let store = open_store(&settings)?;
            for (at_ms, operator, action, detail) in store.audit(limit)? {
                println!("{}\t{operator}\t{action}\t{detail}", swab_coordinator::samples::local_time(at_ms));
            }
            Ok(())
        }
        Command::Deploy { command: DeployCommand::Routers { inventory, out, check } } => {
            routers(&inventory, &out, check)
        }
        Command::Run => {
            init_logging(&settings.values().log)?;
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            rt.block_on(serve(settings))
        }
    }
}

fn open_store(settings: &Settings) -> anyhow::Result<Store> {
    let db = settings.store_path();
    Store::open(db).with_context(|| format!("opening the store {}", db.display()))
}

fn now_ms() -> anyhow::Result<u64> {
    Ok(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)?.as_millis() as u64)
}

fn public_key_file(path: &std::path::Path) -> anyhow::Result<ed25519_dalek::VerifyingKey> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse_verifying_key(&text).with_context(|| format!("the key file {}", path.display()))
}

fn operators(settings: &Settings, command: OperatorsCommand) -> anyhow::Result<()> {
    let store = open_store(settings)?;
    match command {
        OperatorsCommand::Enroll { name, key, note } => {
            let public = public_key_file(&key)?;
            match store.enroll_operator(&name, &public, &note, now_ms()?)? {
                Some(old) if old != public => {
                    println!("operator {name} re-keyed: key {} replaces {}", key_id(&public), key_id(&old))
                }
                _ => println!("operator {name} enrolled with key {}", key_id(&public)),
            }
        }
        OperatorsCommand::Token { name } => {
            if !store.operators()?.iter().any(|o| o.name == name) {
                anyhow::bail!("operator {name} is not enrolled: enrol them first (operators enroll {name} --key FILE.pub)");
            }
            let token = hex::encode(rand::random::<[u8; 32]>());
            println!("dashboard token for {name} (give it to them; it is not stored): {token}");
            println!("settings line, under [http.operator_tokens]:");
            println!("{name} = \"{}\"", hex::encode(swab_coordinator::web::token_digest(&token)));
        }
        OperatorsCommand::List => {
            let all = store.operators()?;
            if all.is_empty() {
                println!("no operator is enrolled (swab-coordinator operators enroll NAME --key FILE.pub)");
            }
            for o in all {
                println!("{}\tkey {}\tenrolled at {} ms\t{}", o.name, key_id(&o.key), o.enrolled_ms, o.note);
            }
        }
        OperatorsCommand::Revoke { name } => {
            if !store.revoke_operator(&name)? {
                anyhow::bail!("operator {name} is not enrolled: nothing revoked");
            }
            println!("operator {name} revoked: their commands are refused from now on");
        }
    }
    Ok(())
}

fn cells(settings: &Settings, command: CellsCommand) -> anyhow::Result<()> {
    let store = open_store(settings)?;
    let now_ms = now_ms()?;
    match command {
        CellsCommand::Enroll { plant, cell, key, note } => {
            let public = public_key_file(&key)?;
            let before = store.enroll_cell(&plant, &cell, &public, &note, now_ms)?;
            match before {
                Some(old) if old != public => {
                    println!("{plant}/{cell} re-keyed: key {} replaces {}", key_id(&public), key_id(&old))
                }
                Some(_) => println!("{plant}/{cell} was already enrolled with key {}", key_id(&public)),
                None => println!("{plant}/{cell} enrolled with key {}", key_id(&public)),
            }
        }
        CellsCommand::List => {
            let all = store.enrolments()?;
            if all.is_empty() {
                println!("no cell is enrolled (swab-coordinator cells enroll PLANT CELL --key CELL.pub)");
            }
            for e in all {
                println!(
                    "{}/{}\tkey {}\tenrolled at {} ms\t{}",
                    e.plant,
                    e.cell,
                    e.key_id(),
                    e.enrolled_ms,
                    e.note
                );
            }
        }
        CellsCommand::Revoke { plant, cell } => {
            if !store.revoke_cell(&plant, &cell)? {
                anyhow::bail!("{plant}/{cell} is not enrolled: nothing revoked");
            }
            println!("{plant}/{cell} revoked: nothing it sends is believed from now on");
        }
    }
    Ok(())
}

fn routers(inventory: &std::path::Path, out: &std::path::Path, check: bool) -> anyhow::Result<()> {
    let inv = swab_coordinator::deploy::Inventory::load(inventory)?;
    let files = swab_coordinator::deploy::render(&inv);
    if check {
        let stale: Vec<String> = files
            .iter()
            .filter(|(name, text)| {
                std::fs::read_to_string(out.join(name)).ok().as_deref() != Some(text.as_str())
            })
            .map(|(name, _)| name.clone())
            .collect();
        if !stale.is_empty() {
            eprintln!("out of date with {}: {}", inventory.display(), stale.join(", "));
            std::process::exit(1);
        }
        println!("{} router config(s) in {} match {}", files.len(), out.display(), inventory.display());
        return Ok(());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    for (name, text) in &files {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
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
    let dashboard = settings.dashboard()?;
    let reports = tokio::spawn(report::serve(session.clone(), report_store, rx.clone()));
    let result = run_with_dashboard(session.clone(), store, config, dashboard, rx).await;
    reports.abort();
    session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    result.map_err(anyhow::Error::from)
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every subcommand and flag says what it is, with its unit and range where it has them.
    #[test]
    fn every_subcommand_and_argument_has_help() {
        swab_host::cli::assert_documented(&super::Cli::command());
    }
}
