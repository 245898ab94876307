//! The embedded FSR and the 16x16 pad over framed serial links.
//!
//! - [`frame`]: sync / sequence / CRC-16 framing with resynchronisation (see `docs/protocols.md`).
//! - [`port`]: raw-mode tty opening and pseudo-terminal pairs (libc termios / openpty).
//! - [`device`]: [`FsrSerial`] ([`ForceCell`](crate::hal::ForceCell)) and [`PadSerial`]
//!   ([`PressurePad`](crate::hal::PressurePad)): a reader thread per device, counters, staleness faults.
//! - [`sim`]: simulators of both devices writing to a pseudo-terminal, with fault injection.

pub mod device;
pub mod frame;
pub mod port;
pub mod sim;

pub use device::{FsrSerial, PadSerial, SerialConfig, SerialStats};
pub use sim::{DeviceSim, FsrSimulator, Injection, PadSimulator, SimProbe, SimStats};
