//! One robot cell: the hardware traits, the 500 Hz SA-KLQR loop that swabs, the simulated cell it runs on
//! without a robot, the real drivers, identification of the cell's models, and task execution in a fleet.
//!
//! # Layout
//! Dependencies point down this list; nothing lower imports anything higher.
//! - [`hal`]: one trait per device (arm, force cell, pad, clock) with its guarantees, and the tool's
//!   nominal geometry ([`hal::ToolGeometry`]).
//! - [`cell`]: the control loop on the `hal` traits only — force laws ([`cell::force`]), the safety
//!   envelope, the swab as a phase machine ([`cell::swab`]), the real-time runner, the telemetry tap.
//! - [`sim`]: the simulated cell behind the `hal` traits; [`drivers`]: the real devices (RTDE, serial),
//!   the real cell (`drivers::hardware::UrCell`), the protocol emulators and `doctor`.
//! - [`record`]: recordings of swabs (consumes the cell's tap and outcome).
//! - [`identify`]: the cell's Koopman models and baselines, identified on a cell; [`experiments`]: the
//!   paper's experiments on the simulated cell.
//! - [`fleet`]: the agent's side of the fleet (Zenoh), executing tasks on a cell.
//! - [`settings`]: the binary's settings file, which builds each part's parameters.
//!
//! Every module is public because the other crates of the workspace (coordinator, the system tests,
//! benches) import them by these paths; the commonly used items are re-exported below.

pub mod cell;
pub mod drivers;
pub mod experiments;
pub mod fleet;
pub mod hal;
pub mod identify;
pub mod record;
pub mod settings;
pub mod sim;

pub use cell::force::{saklqr_law, ForceLaw};
pub use cell::swab::{Motion, SwabConfig, SwabError, SwabMetrics, SwabOutcome, SwabTask};
pub use hal::{CellHardware, ToolGeometry};
