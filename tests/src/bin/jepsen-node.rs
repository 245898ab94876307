//! One node of the fault-and-attack suite (tests/tests/it/jepsen.rs) as its own process, so the suite can
//! kill -9, SIGSTOP and restart it: a cell (`agent`: the fleet link and worker of `swab-agent run`, with the
//! tests' simulated executor) or the coordinator (`coordinator`: `swab_coordinator::run` on a store). Both
//! are Zenoh clients of the router at `tcp/127.0.0.1:PORT`. SIGTERM stops either gracefully. Logs (the
//! operator's log the history checker reads) go to stderr.
//!
//! ```text
//! jepsen-node agent PORT PLANT CELL SITE[,SITE...] STATE_DIR SWAB_MS
//! jepsen-node coordinator PORT DB
//! ```

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use swab_agent::fleet::{self, Shutdown};
use swab_tests::{agent_config, router_client, SleepExecutor, TestModel};

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_ansi(false)
        .with_env_filter(tracing_subscriber::EnvFilter::new("info,zenoh=warn"))
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    match args.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["agent", port, plant, cell, sites, state, swab_ms] => {
            let port: u16 = port.parse().context("PORT")?;
            let sites = sites.split(',').map(String::from).collect();
            let cfg = agent_config(plant, cell, sites, PathBuf::from(state));
            let swab_time = Duration::from_millis(swab_ms.parse().context("SWAB_MS")?);
            let exec = SleepExecutor { swab_time, executed: Default::default() };
            rt.block_on(async move {
                let session = router_client(port).await;
                let (tx, rx) = tokio::sync::watch::channel(Shutdown::Run);
                let mut signals = swab_host::service::StopSignals::install()?;
                tokio::spawn(async move {
                    signals.next().await;
                    let _ = tx.send(Shutdown::Graceful);
                });
                let r = fleet::run::<TestModel, _>(session.clone(), cfg, exec, rx).await;
                let _ = session.close().await;
                r.map_err(anyhow::Error::from)
            })
        }
        ["coordinator", port, db] => {
            let port: u16 = port.parse().context("PORT")?;
            let store = swab_coordinator::Store::open(std::path::Path::new(db))?;
            let cfg = swab_tests::Coordinator::config();
            rt.block_on(async move {
                let session = router_client(port).await;
                let (tx, rx) = tokio::sync::watch::channel(false);
                let mut signals = swab_host::service::StopSignals::install()?;
                tokio::spawn(async move {
                    signals.next().await;
                    let _ = tx.send(true);
                });
                let r = swab_coordinator::run(session.clone(), store, cfg, rx).await;
                let _ = session.close().await;
                r.map_err(anyhow::Error::from)
            })
        }
        _ => bail!(
            "usage: jepsen-node agent PORT PLANT CELL SITE[,SITE...] STATE_DIR SWAB_MS | jepsen-node coordinator PORT DB"
        ),
    }
}
