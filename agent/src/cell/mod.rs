//! The cell loop: the 500 Hz SA-KLQR force loop with its safety envelope, swab phases and task execution.
//!
//! - [`force`]: the force laws and the SA-KLQR law's construction from a model set;
//! - [`estimate`]: the wetness-aware force estimate the laws track (the FSR corrected online from the pad);
//! - [`safety`]: the safety envelope every observation and command passes;
//! - [`swab`]: one swab as a phase machine; [`rt`]: the real-time cycle runner;
//! - [`tap`]: the telemetry the loop hands to the recorder.
//!
//! The loop is written against [`crate::hal`] only: it never imports the simulator. The recorder
//! (`crate::record`) depends on this module (its tap, outcome and fault types), not the other way round.

pub mod estimate;
pub mod force;
pub mod rt;
pub mod safety;
pub mod swab;
pub mod tap;
