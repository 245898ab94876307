//! Integration tests of swab-coordinator: signing bundles, the rollout of bundles and the service binary.
//! One module per concern; `cargo test -p swab-coordinator rollout` runs one of them.

mod bundles_sign;
mod rollout;
mod service;
