//! End-to-end tests: fleets of simulated agents and a coordinator on loopback, recordings, zenohd deployments.
//! One module per concern; `cargo test -p swab-tests fleet` runs one of them.

mod attacks;
mod commission;
mod common;
mod fleet;
mod fleet_learning;
mod jepsen;
mod lifecycle;
mod recordings;
mod samples;
mod zenohd_acl;
mod zenohd_configs;
