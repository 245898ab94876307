//! Dev-only helpers shared by every crate's integration tests: the per-thread counting allocator behind the
//! zero-allocation tests, process-unique loopback ports and the guard that keeps wall-clock tests apart.
//!
//! Each crate has one integration-test binary (`tests/it/main.rs`), so all its tests share one process on
//! parallel threads: whatever these helpers count or hand out is per thread or unique per process.

pub mod alloc;
mod net;
mod serial;

pub use alloc::{allocations, CountingAllocator, Counts};
pub use net::free_port;
pub use serial::{wall_clock_guard, WallClockGuard};
