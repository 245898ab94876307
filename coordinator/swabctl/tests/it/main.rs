//! Integration tests of swabctl: publishing bundles, the dashboard, the round report drawn from real swab
//! recordings and the wire as an outside client (Rust or Python) sees it.
//! One module per concern; `cargo test -p swabctl report` runs one of them.

mod bundles_publish;
mod dashboard;
mod report;
mod wire;
