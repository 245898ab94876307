//! A global allocator that counts the allocations of each thread, and [`allocations`] to read how many a
//! closure made on the calling thread.
//!
//! Register it once per test binary (in `tests/it/main.rs`):
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: swab_test_support::CountingAllocator = swab_test_support::CountingAllocator;
//! ```
//!
//! The counters are thread-local, so a test measures only its own thread while the harness and other tests
//! allocate on theirs. Allocations on threads the closure spawns are not counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

/// [`System`] with per-thread counting; see the module doc for registration.
pub struct CountingAllocator;

/// Set by the first allocation through [`CountingAllocator`]: [`allocations`] refuses to report zeros from
/// a binary that never registered it.
static REGISTERED: AtomicBool = AtomicBool::new(false);

thread_local! {
    // `const` and `Copy` contents: no lazy initialisation and no destructor, so the allocator can touch
    // them on any thread at any time, TLS teardown included, without allocating or panicking.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static REALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

fn bump(counter: &'static std::thread::LocalKey<Cell<u64>>, by: u64) {
    let _ = counter.try_with(|c| c.set(c.get().wrapping_add(by)));
}

fn record(counter: &'static std::thread::LocalKey<Cell<u64>>, size: usize) {
    if !REGISTERED.load(Ordering::Relaxed) {
        REGISTERED.store(true, Ordering::Relaxed);
    }
    bump(counter, 1);
    bump(&BYTES, size as u64);
}

// SAFETY: every call forwards to `System` with the caller's arguments unchanged; the counting only touches
// thread-local `Cell<u64>`s, which neither allocate nor unwind.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        record(&ALLOCS, layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        record(&ALLOCS, layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        record(&REALLOCS, new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// What one thread allocated over a span.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Fresh allocations (`alloc`, `alloc_zeroed`).
    pub allocs: u64,
    /// Reallocations (a growing `Vec`, say).
    pub reallocs: u64,
    /// Bytes requested by both.
    pub bytes: u64,
}

impl Counts {
    /// Allocations and reallocations together: what a zero-allocation test asserts is 0.
    pub fn total(&self) -> u64 {
        self.allocs + self.reallocs
    }

    fn now() -> Counts {
        let read = |k: &'static std::thread::LocalKey<Cell<u64>>| k.try_with(Cell::get).unwrap_or(0);
        Counts { allocs: read(&ALLOCS), reallocs: read(&REALLOCS), bytes: read(&BYTES) }
    }

    fn since(self, before: Counts) -> Counts {
        Counts {
            allocs: self.allocs.wrapping_sub(before.allocs),
            reallocs: self.reallocs.wrapping_sub(before.reallocs),
            bytes: self.bytes.wrapping_sub(before.bytes),
        }
    }
}

/// Runs `f` and returns its value with what it allocated on this thread.
///
/// # Panics
/// If [`CountingAllocator`] is not the binary's global allocator (every count would read 0).
pub fn allocations<T>(f: impl FnOnce() -> T) -> (T, Counts) {
    assert!(
        REGISTERED.load(Ordering::Relaxed),
        "swab_test_support::CountingAllocator is not this binary's #[global_allocator]: register it in tests/it/main.rs"
    );
    let before = Counts::now();
    let out = f();
    let counts = Counts::now().since(before);
    (out, counts)
}

/// Fails unless the registered counter sees an allocating closure: each binary's test that its
/// zero-allocation assertions can fail at all.
///
/// # Panics
/// If the counter is not registered or reads nothing for a `Vec` of 8 `u64`s.
pub fn assert_counter_counts() {
    let (v, counts) = allocations(|| vec![0u64; 8]);
    assert_eq!(v.len(), 8);
    assert!(counts.allocs > 0 && counts.bytes >= 64, "the counter missed an allocation: {counts:?}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static ALLOC: CountingAllocator = CountingAllocator;

    #[test]
    fn the_counter_counts() {
        assert_counter_counts();
    }

    #[test]
    fn counts_what_the_closure_allocates_on_this_thread_only() {
        let (v, c) = allocations(|| vec![1u8; 100]);
        assert_eq!((c.allocs, v.len()), (1, 100));
        assert!(c.bytes >= 100);
        let (_, c) = allocations(|| {
            let mut v = Vec::with_capacity(1);
            v.extend([1u64, 2, 3, 4]);
            v
        });
        assert_eq!((c.allocs, c.reallocs), (1, 1));
        let ((), c) = allocations(|| {
            std::thread::spawn(|| drop(vec![0u8; 4096])).join().expect("thread");
        });
        assert!(c.bytes < 4096, "another thread's allocation was counted: {c:?}");
        let (x, c) = allocations(|| 2 + 2);
        assert_eq!((x, c.total()), (4, 0));
    }
}
