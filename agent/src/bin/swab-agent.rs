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
