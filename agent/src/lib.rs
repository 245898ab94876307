//! One robot cell: hardware traits ([`hal`]), the simulated cell ([`sim`]), hardware drivers
//! ([`drivers`]), the control loop, task execution.

pub mod cell;
pub mod drivers;
pub mod experiments;
pub mod fleet;
pub mod hal;
pub mod identify;
pub mod record;
pub mod settings;
pub mod sim;
