//! `swab-agent`: one robot cell. Parses arguments and hands over to the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use swab_agent::experiments::{write_suite, SuiteConfig};
use swab_agent::sim::characterize::{write_characterization, CharacterizeOptions};
use swab_agent::sim::SimConfig;

#[derive(Parser)]
#[command(name = "swab-agent", about = "One robot cell of the Swabfleet")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
        /// Simulation config as JSON (defaults when omitted).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Identifies the cell's Koopman models (simulated cell), designs the regional LQR gains, validates the
    /// set and writes it as JSON: the payload of a model bundle.
    Identify {
        /// Output file for the model set.
        #[arg(long)]
        out: PathBuf,
        /// Simulation config as JSON (defaults when omitted).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Probes the configured hardware and prints what it sees: robot and safety mode, sensor rates,
    /// stale and dropped frames, calibration in use.
    Doctor {
        /// UR controller RTDE address, e.g. 192.0.2.10:30004.
        #[arg(long)]
        rtde: Option<std::net::SocketAddr>,
        /// Serial device of the embedded FSR.
        #[arg(long)]
        fsr: Option<String>,
        /// Serial device of the pad.
        #[arg(long)]
        pad: Option<String>,
        /// How long to watch the streams, seconds.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// The paper's embedded-FSR test (0 to 25 N over 250 s, bare and embedded): CSV, SVG plot, summary.
    Characterize {
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// Simulation config as JSON (defaults when omitted).
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

fn sim_config(path: Option<PathBuf>) -> anyhow::Result<SimConfig> {
    Ok(match path {
        Some(path) => {
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading sim config {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing sim config {}", path.display()))?
        }
        None => SimConfig::default(),
    })
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Identify { out, config } => {
            let cfg = sim_config(config)?;
            let id = swab_agent::identify::identify(&cfg, &swab_agent::identify::IdentifyConfig::default())?;
            let json = serde_json::to_string_pretty(&id.models)?;
            std::fs::write(&out, json).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({} regions, validated)", out.display(), id.models.regions.len());
            for r in &id.models.regions {
                println!(
                    "  region F {:.1} N, roll {:.3} rad: held-out one-step RMSE {:.3} N, R^2 {:.3}",
                    r.centre[0], r.centre[1], r.validation_rmse_n, r.validation_r2
                );
            }
        }
        Command::Doctor { rtde, fsr, pad, seconds } => {
            use swab_agent::drivers::doctor::{probe, DoctorConfig};
            if !(seconds.is_finite() && seconds > 0.0) {
                anyhow::bail!("--seconds must be a positive number, got {seconds}");
            }
            let mut cfg = DoctorConfig::default();
            cfg.arm = rtde.map(swab_agent::drivers::rtde::RtdeConfig::new);
            cfg.force = fsr.map(swab_agent::drivers::serial::SerialConfig::fsr);
            cfg.pad = pad.map(swab_agent::drivers::serial::SerialConfig::pad);
            cfg.observe = std::time::Duration::from_secs_f64(seconds);
            if cfg.arm.is_none() && cfg.force.is_none() && cfg.pad.is_none() {
                anyhow::bail!("nothing to probe: give --rtde, --fsr and/or --pad");
            }
            print!("{}", probe(&cfg));
        }
        Command::Experiments { out, config } => {
            let cfg = sim_config(config)?;
            let (result, files) = write_suite(&cfg, &SuiteConfig::default(), &out)?;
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
        Command::Sim { command: SimCommand::Characterize { out, config } } => {
            let cfg = sim_config(config)?;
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
    Ok(())
}
