//! One robot cell: hardware traits ([`hal`]), the simulated cell ([`sim`]), hardware drivers
//! ([`drivers`]), the control loop, task execution.

pub mod drivers;
pub mod fleet;
pub mod hal;
pub mod sim;
