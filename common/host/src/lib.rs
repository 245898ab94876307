//! The binaries' side of Swabfleet, shared by the agent, the coordinator and `swabctl`: what reads files
//! and the environment at start-up and talks to the terminal. `swab-common` stays maths and wire types.
//!
//! Layout:
//! - [`settings`]: layered settings (defaults, TOML file, `SWAB__*` environment, command-line flags), the
//!   one generic loader ([`settings::load`]) and the `[zenoh]` section with its `zenoh::Config`.
//! - [`logging`]: the stderr subscriber (zenoh quiet at default verbosity) and terminal progress bars.
//! - [`hash`]: the sha256 of a file, streamed.
//! - [`cli`]: process setup a command-line tool makes first thing in `main`.

pub mod cli;
pub mod hash;
pub mod logging;
pub mod settings;

pub use logging::{init_logging, Progress};
