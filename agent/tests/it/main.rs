//! Integration tests of swab-agent: the simulated cell, the drivers, the cell loop, recording and the experiments.
//! One module per concern; `cargo test -p swab-agent cell_loop` runs one of them.

/// Counts each thread's allocations for the zero-allocation tests (`swab_test_support::allocations`).
#[global_allocator]
static ALLOC: swab_test_support::CountingAllocator = swab_test_support::CountingAllocator;

mod canary_guard;
mod cell_loop;
mod common;
mod driver_alloc;
mod driver_doctor;
mod driver_rtde;
mod driver_serial;
mod experiments_reduced;
mod force_estimate;
mod graceful_stop;
mod identify_over_drivers;
mod loop_over_drivers;
mod operator_log;
mod pad_calibration;
mod record;
mod record_foxglove;
mod sim_characterize;
mod sim_determinism;
mod sim_faults;
mod sim_physics;

/// The zero-allocation tests can fail: the registered counter sees a closure that allocates.
#[test]
fn the_allocation_counter_counts() {
    swab_test_support::alloc::assert_counter_counts();
}
