//! Integration tests of swab-common: the maths and the wire types from outside the crate.
//! One module per concern; `cargo test -p swab-common contact_alloc` runs one of them.

/// Counts each thread's allocations for the zero-allocation tests (`swab_test_support::allocations`).
#[global_allocator]
static ALLOC: swab_test_support::CountingAllocator = swab_test_support::CountingAllocator;

mod contact_alloc;
mod contact_centroid;
mod contact_coverage;
mod contact_fuzzy;
mod contact_regulation;
mod control_alloc;
mod control_baselines;
mod control_dare;
mod control_preview;
mod control_saklqr;
mod koopman_alloc;
mod koopman_edmd;
mod koopman_observables;
mod learning;
mod plan_coverage;
mod plan_zigzag;
mod wire_schemas;

/// The zero-allocation tests can fail: the registered counter sees a closure that allocates.
#[test]
fn the_allocation_counter_counts() {
    swab_test_support::alloc::assert_counter_counts();
}
