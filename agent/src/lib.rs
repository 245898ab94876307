//! One robot cell: hardware traits ([`hal`]), the simulated cell ([`sim`]), the control loop, task execution.

pub mod hal;
pub mod sim;
