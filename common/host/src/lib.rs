//! The binaries' side of Swabfleet, shared by the agent and the coordinator: what reads files and the
//! environment, draws charts and reads recordings. `swab-common` stays maths and wire types.

pub mod charts;
pub mod recording;
