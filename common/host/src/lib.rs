//! The binaries' side of Swabfleet, shared by the agent, the coordinator and `swabctl`: what reads files
//! and the environment, talks to the terminal, draws charts and reads recordings. `swab-common` stays maths
//! and wire types.
//!
//! Layout:
//! - [`settings`]: layered settings (defaults, TOML file, `SWAB__*` environment, command-line flags), the
//!   one generic loader ([`settings::load`]) and the `[zenoh]` section with its `zenoh::Config`.
//! - [`logging`]: the stderr subscriber (zenoh quiet at default verbosity) and terminal progress bars.
//! - [`hash`]: the sha256 of a file, streamed.
//! - [`keys`]: new ed25519 key pairs written as the binaries read them.
//! - [`cli`]: process setup a command-line tool makes first thing in `main`.
//! - [`charts`]: the SVG charts of the experiments, the round reports and the FSR characterisation.
//! - [`recording`]: the swab recording format (MCAP channels, JSON messages) and its reader.
//! - [`service`]: what a long-running binary says to its supervisor: systemd readiness and stopping
//!   (`sd_notify`), and the stop signals (SIGTERM, SIGINT).

pub mod charts;
pub mod cli;
pub mod hash;
pub mod keys;
pub mod logging;
pub mod recording;
pub mod service;
pub mod settings;

pub use logging::{init_logging, Progress};
