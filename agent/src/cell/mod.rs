//! The cell loop: the 500 Hz SA-KLQR force loop with its safety envelope, swab phases and task execution.

pub mod force;
pub mod rt;
pub mod safety;
pub mod swab;
