//! Integration tests of swabctl: the round report drawn from real swab recordings.
//! One module per concern; `cargo test -p swabctl report` runs one of them.

mod dashboard;
mod report;
