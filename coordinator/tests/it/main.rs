//! Integration tests of swab-coordinator: the rollout of bundles and the service binary.
//! One module per concern; `cargo test -p swab-coordinator rollout` runs one of them.

mod rollout;
mod service;
