//! `swab-agent`: one robot cell. Parses arguments and hands over to the library.

use std::path::PathBuf;
use swab_host::settings::BinarySettings;

use anyhow::Context;
use clap::{Parser, Subcommand};
use swab_agent::experiments::{write_suite, SuiteConfig};
use swab_agent::sim::characterize::{write_characterization, CharacterizeOptions};
use swab_agent::sim::SimConfig;

#[derive(Parser)]
#[command(name = "swab-agent", about = "One robot cell of the Swabfleet")]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Runs the cell: joins the fleet over Zenoh and executes its queue (settings: --config, else
    /// /etc/swabfleet/swab-agent.toml, then SWAB__SECTION__KEY variables).
    Run {
        /// The agent's settings file (TOML; docs/configuration.md); default /etc/swabfleet/swab-agent.toml.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
    /// Prints one line on the cell: its state (running, swabbing, faulted, stopped, not running), the
    /// fault and since when, and what to do next; read from the running agent's status file in
    /// `[agent] state_dir`. Exit code: 0 running, 3 faulted (a person must act), 4 not running or no
    /// status, 1 the settings or the status file cannot be read.
    Status {
        /// The agent's settings file (TOML), for `[agent] state_dir`; default /etc/swabfleet/swab-agent.toml.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
    /// Makes this cell's identity key pair: OUT (the secret key, mode 0600; `[agent] identity_key`) and
    /// OUT with extension `.pub` (the public key, which the coordinator enrols:
    /// `swab-coordinator cells enroll PLANT CELL --key OUT.pub`). Refuses to overwrite an existing key.
    Keygen {
        /// The secret key file to write, e.g. /etc/swabfleet/keys/cell-identity.key.
        #[arg(long)]
        out: PathBuf,
    },
    /// The agent's settings.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
    /// The simulated cell.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// The paper's experiments on the simulated cell: metrics.json, tables.md and SVG plots in DIR.
    Experiments {
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// The agent's settings (TOML, as `run`): `[hardware] sim_config` and `[identify]` apply.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Simulation config as JSON (over `[hardware] sim_config`; defaults when neither is set).
        #[arg(long)]
        sim_config: Option<PathBuf>,
        /// Overrides the config's `seed` (every random stream of the cell; identification and tuning draw
        /// their own seeds from it).
        #[arg(long)]
        seed: Option<u64>,
        /// Identification, tuning, force tracking, mismatch and splash only: no zigzags, wet-sponge study or
        /// sensor characterisation (the multi-seed family table's runs).
        #[arg(long)]
        tracking_only: bool,
    },
    /// Identifies the cell's Koopman models on the cell `[hardware]` names (the simulated cell, or the real
    /// one through the same drivers and safety envelope as `run`), designs the regional LQR gains, validates
    /// the set, tunes the baselines and writes the set as JSON: the payload of a model bundle (sign it with
    /// `swab-coordinator bundles sign`). On a real cell it prints the plan and waits for the operator's
    /// "yes" before the arm moves; Ctrl-C or a safety trip retracts the tool and stops.
    Identify {
        /// Output file for the model set.
        #[arg(long)]
        out: PathBuf,
        /// The agent's settings (TOML, as `run`; else /etc/swabfleet/swab-agent.toml when present):
        /// `[hardware]`, `[safety]`, `[identify]` (the plan), `[agent] tool_type`.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Simulation config as JSON (over `[hardware] sim_config`; mode `sim` only).
        #[arg(long)]
        sim_config: Option<PathBuf>,
        /// Constrained reference preview horizon written into the set, control periods, over
        /// `[identify] preview_horizon` (0: the paper's static law; 15 is what the experiments'
        /// `sa-klqr-preview` row runs; at most 400).
        #[arg(long)]
        preview_horizon: Option<usize>,
        /// Moves the arm without asking (scripts); the plan is still printed.
        #[arg(long)]
        yes: bool,
        /// Prints the plan and exits: nothing moves, nothing is written.
        #[arg(long)]
        dry_run: bool,
    },
    /// Probes the configured hardware and prints what it sees: robot and safety mode, sensor rates,
    /// stale and dropped frames, calibration in use. Reads the agent's settings (--config, else
    /// /etc/swabfleet/swab-agent.toml when present, then SWAB__SECTION__KEY variables): `[hardware]`
    /// addresses, devices and calibration files; each flag below overrides its setting.
    Doctor {
        /// The agent's settings file (TOML) whose `[hardware]` section is probed; default
        /// /etc/swabfleet/swab-agent.toml when present.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// UR controller RTDE address, e.g. 192.0.2.10:30004.
        #[arg(long)]
        rtde: Option<std::net::SocketAddr>,
        /// Serial device of the embedded FSR.
        #[arg(long)]
        fsr: Option<String>,
        /// Serial device of the pad.
        #[arg(long)]
        pad: Option<String>,
        /// The FSR's characterisation table (`adc,newtons` CSV), for this probe only: `run` and
        /// `identify` use `[hardware] fsr_calibration`, the cell's one FSR curve.
        #[arg(long)]
        fsr_calibration: Option<PathBuf>,
        /// The pad's per-cell calibration (JSON gain/offset, 16x16 each).
        #[arg(long)]
        pad_calibration: Option<PathBuf>,
        /// How long to watch the streams, seconds (positive; 2 to 10 gives stable rates).
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
    },
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Loads the settings (defaults, then the file, then SWAB__* variables), checks every conversion and
    /// prints each key's effective value and where it came from.
    Check {
        /// The settings file to check (TOML); default /etc/swabfleet/swab-agent.toml when present.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// The paper's embedded-FSR test (0 to 25 N over 250 s, bare and embedded): CSV, SVG plot, summary.
    Characterize {
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// The agent's settings (TOML, as `run`): `[hardware] sim_config` applies.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Simulation config as JSON (over `[hardware] sim_config`; defaults when neither is set).
        #[arg(long)]
        sim_config: Option<PathBuf>,
    },
}

/// The agent's settings for a tool subcommand: the file given, else the system one when present, else none
/// (the defaults).
fn tool_settings(config: Option<&std::path::Path>) -> anyhow::Result<Option<swab_agent::settings::Settings>> {
    use swab_agent::settings::{Settings, BINARY};
    Ok(match swab_host::settings::config_file(BINARY, config)? {
        Some(file) => Some(Settings::load(Some(&file))?),
        None => None,
    })
}

/// The simulated cell: `--sim-config`, else `[hardware] sim_config` of the settings, else the defaults.
fn sim_for(
    settings: Option<&swab_agent::settings::Settings>,
    flag: Option<PathBuf>,
) -> anyhow::Result<SimConfig> {
    let from_settings = settings.and_then(|s| s.values().hardware.sim_config.clone());
    sim_config(flag.or(from_settings))
}

fn sim_config(path: Option<PathBuf>) -> anyhow::Result<SimConfig> {
    Ok(match path {
        Some(path) => SimConfig::load(&path)?,
        None => SimConfig::default(),
    })
}

/// `swab-agent run`: the fleet link with an SA-KLQR executor on the configured hardware, until SIGTERM or
/// SIGINT (a graceful stop: see [`swab_agent::fleet::Shutdown::Graceful`]); exits 0 once stopped.
fn run(config: Option<PathBuf>) -> anyhow::Result<()> {
    use swab_agent::cell::swab::SwabConfig;
    use swab_agent::fleet::executor::{CellExecutor, DriverRig};
    use swab_agent::fleet::{self, Shutdown};
    use swab_agent::settings::{Hardware, Settings};
    use swab_agent::sim::SimCellRig;
    use swab_common::models::CellModelSet;

    let settings = Settings::load(config.as_deref())?;
    swab_host::init_logging(&settings.values().log)?;
    let agent = settings.agent_config()?;
    let safety = settings.safety_config();
    let zenoh_cfg = settings.zenoh_config()?;
    let name = format!("{}-{}", agent.plant, agent.cell);
    let recordings = agent.state_dir.join("recordings");
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let session =
            zenoh::open(zenoh_cfg).await.map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))?;
        let (tx, rx) = tokio::sync::watch::channel(Shutdown::Run);
        // SIGTERM (systemctl stop) or SIGINT (Ctrl-C): a graceful stop; a second one retracts the swab in
        // flight at once.
        let mut signals = swab_host::service::StopSignals::install().context("installing the stop signals")?;
        let (plant, cell) = (agent.plant.clone(), agent.cell.clone());
        tokio::spawn(async move {
            let first = signals.next().await;
            tracing::info!(plant = %plant, cell = %cell, "{}: stopping gracefully", first.name());
            let _ = tx.send(Shutdown::Graceful);
            let second = signals.next().await;
            tracing::warn!(plant = %plant, cell = %cell, "{} again: retracting the swab in flight now", second.name());
            let _ = tx.send(Shutdown::Retract);
        });
        let mut swab = SwabConfig::default();
        swab.force_estimate = settings.values().force_estimate.clone();
        let result = match settings.hardware()? {
            Hardware::Sim { config } => {
                let sim = sim_config(config)?;
                let period = sim.control_period_s;
                let mut exec =
                    CellExecutor::new(SimCellRig::new(sim, &name).map_err(anyhow::Error::msg)?, swab, safety)
                        .map_err(anyhow::Error::msg)?;
                if let Some((path, cal)) = settings.fsr_calibration()? {
                    exec = exec.with_fsr_calibration(cal, path.display().to_string());
                }
                tracing::info!(plant = %agent.plant, cell = %agent.cell, "{}", settings.fsr_curve_in_use()?);
                let exec = exec
                        .with_telemetry_hz(50.0, period)
                        .with_recordings(recordings, true)
                        .map_err(anyhow::Error::msg)?;
                fleet::run::<CellModelSet, _>(session.clone(), agent, exec, rx).await
            }
            Hardware::Rtde { arm, fsr, pad } => {
                // The nominal tool of the paper's cell; a commissioned cell's geometry replaces it.
                let d = SimConfig::default();
                let hw = swab_agent::drivers::hardware::HardwareConfig::new(arm, fsr, pad)
                    .with_backstops_above(&safety, d.control_period_s);
                let geometry = swab_agent::sim::tool::ToolGeometry::from_config(&d.tool, &d.site);
                let mut exec = CellExecutor::new(DriverRig::new(hw, geometry, &name), swab, safety)
                    .map_err(anyhow::Error::msg)?;
                // The cell's FSR curve (required on a real cell, checked at load): one source for run,
                // identify and doctor.
                if let Some((path, cal)) = settings.fsr_calibration()? {
                    tracing::info!(plant = %agent.plant, cell = %agent.cell, "{}", settings.fsr_curve_in_use()?);
                    exec = exec.with_fsr_calibration(cal, path.display().to_string());
                }
                // The cell's pad calibration file, when configured (checked at load, like `config check`).
                if let Some((path, cal)) = settings.pad_calibration()? {
                    tracing::info!("pad calibration from {}", path.display());
                    exec = exec.with_pad_calibration(cal);
                }
                match settings.pad_force_calibration()? {
                    Some((path, cal)) => {
                        tracing::info!(plant = %agent.plant, cell = %agent.cell, "force estimate: the pad as a force sensor from {}", path.display());
                        exec = exec.with_pad_force_calibration(cal);
                    }
                    None => tracing::warn!(
                        plant = %agent.plant, cell = %agent.cell,
                        "force estimate off: no [hardware] pad_force_calibration, the loop tracks the FSR as calibrated"
                    ),
                }
                let exec = exec
                    .with_telemetry_hz(50.0, d.control_period_s)
                    .with_recordings(recordings, false)
                    .map_err(anyhow::Error::msg)?;
                fleet::run::<CellModelSet, _>(session.clone(), agent, exec, rx).await
            }
        };
        let _ = session.close().await;
        result.map_err(anyhow::Error::from)
    })
}

/// Logging for the subcommands other than `run` (which validates the whole settings first): the `[log]`
/// section of the settings file and `SWAB__LOG__*` when they load, else the defaults; `RUST_LOG` wins.
fn init_tool_logging() {
    use swab_host::settings::{self as layered, Layered};
    let log = layered::config_file(swab_agent::settings::BINARY, None)
        .and_then(|file| {
            Layered::<swab_agent::settings::AgentSettings>::load(file.as_deref(), layered::process_env()?)
        })
        .map(|l| l.values.log)
        .unwrap_or_default();
    if let Err(e) = swab_host::init_logging(&log) {
        eprintln!("swab-agent: logging not started: {e}");
    }
}

struct IdentifyArgs {
    out: PathBuf,
    config: Option<PathBuf>,
    sim_config: Option<PathBuf>,
    preview_horizon: Option<usize>,
    yes: bool,
    dry_run: bool,
}

/// `swab-agent identify`: the plan, the operator's confirmation on a real cell, the runs (Ctrl-C retracts),
/// the model set written, and the summary.
fn identify(args: IdentifyArgs) -> anyhow::Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use swab_agent::identify::{self as id, Commission};

    let settings = tool_settings(args.config.as_deref())?;
    let sim = args.sim_config.as_deref().map(SimConfig::load).transpose()?;
    let abort = Arc::new(AtomicBool::new(false));
    let commission = Commission::prepare(settings.as_ref(), sim, args.preview_horizon, abort.clone())?;
    println!("identification plan:\n{}", commission.plan());
    if args.dry_run {
        println!("dry run: nothing moved, nothing written");
        return Ok(());
    }
    if commission.moves_an_arm() {
        if !args.yes && !confirm("the arm will move as above; type yes to start: ")? {
            anyhow::bail!("not confirmed: nothing moved");
        }
        // Ctrl-C or SIGTERM: the run in progress retracts through the envelope and identification stops.
        std::thread::Builder::new().name("identify-stop".into()).spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build();
            if let (Ok(rt), Ok(mut signals)) = (rt, swab_host::service::StopSignals::install()) {
                let s = rt.block_on(signals.next());
                tracing::warn!(task = "identify", "{}: retracting and stopping", s.name());
                abort.store(true, Ordering::Relaxed);
            }
        })?;
    }
    let identified = commission.run()?;
    let json = serde_json::to_string_pretty(&identified.models)?;
    std::fs::write(&args.out, json).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} ({} regions, validated)", args.out.display(), identified.models.regions.len());
    let (table, redo) = id::summary(&identified)?;
    print!("{table}");
    if redo.is_empty() {
        println!(
            "nothing to redo: sign it with `swab-coordinator bundles sign --models {} ...`",
            args.out.display()
        );
    }
    for r in redo {
        println!("REDO {r}");
    }
    Ok(())
}

/// Asks on stdin; true for "yes".
fn confirm(prompt: &str) -> anyhow::Result<bool> {
    use std::io::Write;
    print!("{prompt}");
    std::io::stdout().flush()?;
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    Ok(line.trim() == "yes")
}

fn keygen(out: &std::path::Path) -> anyhow::Result<()> {
    let (public, id) = swab_host::keys::write_key_pair(out)?;
    println!(
        "identity key {id} written to {} (secret, 0600) and {} (public): enrol it with `swab-coordinator cells \
         enroll PLANT CELL --key {}`",
        out.display(),
        public.display(),
        public.display()
    );
    Ok(())
}

/// `swab-agent status`: the one line, and the verdict's exit code.
fn status(config: Option<PathBuf>) -> anyhow::Result<std::process::ExitCode> {
    use swab_agent::fleet::status_file;
    let settings = swab_agent::settings::Settings::load(config.as_deref())?;
    let dir = &settings.values().agent.state_dir;
    let file = status_file::read(dir).map_err(anyhow::Error::msg)?;
    let (verdict, line) = status_file::summarise(file.as_ref(), &status_file::path(dir), status_file::now());
    println!("{line}");
    Ok(std::process::ExitCode::from(verdict.exit_code()))
}

/// Exit codes (README, "Exit codes"): 0 done, 1 failed (bad settings, input or I/O: the message says
/// which), 2 bad command line (clap), 3 and 4 from `status`.
fn main() -> std::process::ExitCode {
    match run_cli() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("swab-agent: error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}

fn run_cli() -> anyhow::Result<std::process::ExitCode> {
    let cli = Cli::parse();
    if !matches!(
        cli.command,
        Command::Run { .. } | Command::Config { .. } | Command::Keygen { .. } | Command::Status { .. }
    ) {
        init_tool_logging();
    }
    match cli.command {
        Command::Run { config } => run(config)?,
        Command::Status { config } => return status(config),
        Command::Keygen { out } => keygen(&out)?,
        Command::Config { command: ConfigCommand::Check { config } } => {
            let settings = swab_agent::settings::Settings::load(config.as_deref())?;
            print!("{}", settings.check()?);
        }
        Command::Identify { out, config, sim_config, preview_horizon, yes, dry_run } => {
            identify(IdentifyArgs { out, config, sim_config, preview_horizon, yes, dry_run })?
        }
        Command::Doctor { config, rtde, fsr, pad, fsr_calibration, pad_calibration, seconds } => {
            use swab_agent::drivers::doctor::{probe, DoctorOverrides};
            use swab_agent::settings::{doctor_config, Settings, BINARY};
            if !(seconds.is_finite() && seconds > 0.0) {
                anyhow::bail!("--seconds must be a positive number, got {seconds}");
            }
            // The agent's settings when there is a file (given, or the system one); flags alone otherwise.
            let settings = match swab_host::settings::config_file(BINARY, config.as_deref())? {
                Some(file) => Some(Settings::load(Some(&file))?),
                None => None,
            };
            let overrides = DoctorOverrides { rtde, fsr, pad, fsr_calibration, pad_calibration };
            let observe = std::time::Duration::from_secs_f64(seconds);
            let cfg = doctor_config(settings.as_ref(), &overrides, observe)?;
            match (&overrides.fsr_calibration, &settings) {
                (Some(file), _) => println!(
                    "FSR curve in use: {} (--fsr-calibration, for this probe only: `run` uses \
                     hardware.fsr_calibration)",
                    file.display()
                ),
                (None, Some(s)) => println!("{}", s.fsr_curve_in_use()?),
                (None, None) => println!("FSR curve in use: none (no settings file, no --fsr-calibration)"),
            }
            print!("{}", probe(&cfg));
        }
        Command::Experiments { out, config, sim_config, seed, tracking_only } => {
            let settings = tool_settings(config.as_deref())?;
            let mut cfg = sim_for(settings.as_ref(), sim_config)?;
            if let Some(seed) = seed {
                cfg.seed = seed;
            }
            let mut suite = SuiteConfig::default();
            if tracking_only {
                suite.zigzag_and_wet = false;
                suite.characterize = false;
            }
            let (result, files) = write_suite(&cfg, &suite, &out)?;
            println!(
                "wrote {}, {} and {} plots",
                files.metrics.display(),
                files.tables.display(),
                files.plots.len()
            );
            for t in &result.metrics.targets {
                println!("{} {}: {}", if t.pass { "PASS" } else { "MISS" }, t.target, t.measured);
            }
        }
        Command::Sim { command: SimCommand::Characterize { out, config, sim_config } } => {
            let settings = tool_settings(config.as_deref())?;
            let cfg = sim_for(settings.as_ref(), sim_config)?;
            let (files, summary) = write_characterization(&cfg, &CharacterizeOptions::default(), &out)?;
            println!("wrote {}, {}, {}", files.csv.display(), files.svg.display(), files.summary.display());
            println!(
                "embedded vs expected: low-force bias {:.0} counts, high-force bias {:+.0} counts, crossover {}",
                summary.low_force_bias_counts,
                summary.high_force_bias_counts,
                summary.crossover_force_n.map_or("none".to_string(), |f| format!("{f:.1} N")),
            );
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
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
