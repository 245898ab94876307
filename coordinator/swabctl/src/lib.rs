//! Where the coordinator and the agent meet: the `swabctl` binary (the plant manager's CLI) and
//! [`demo`], the whole fleet in one process on loopback (a coordinator and simulated agents).

pub mod demo;
