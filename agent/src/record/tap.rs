//! The telemetry tap, defined by the cell loop that produces it ([`crate::cell::tap`]); the recorder is
//! its consumer (the dependency points from `record` to `cell`, never back). Re-exported here so recording
//! code reads it where it drains it.

pub use crate::cell::tap::*;
