//! Keeping wall-clock tests apart: tests that run real-time loops against wall-clock deadlines take the
//! guard, so no two of them compete for the cores at once.

use std::sync::{Mutex, MutexGuard};

/// Held by a wall-clock test for its whole run.
pub type WallClockGuard = MutexGuard<'static, ()>;

/// Waits until no other wall-clock test of this process runs. A test that panicked while holding the guard
/// does not poison it for the rest.
pub fn wall_clock_guard() -> WallClockGuard {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}
