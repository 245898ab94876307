//! The 500 Hz path allocates nothing: a counting global allocator around the per-tick calls
//! (the sliding FuzzyEn push, the pad centroid, the regulator step, coverage footprints).
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use swab_common::contact::{
    centroid_error, centroid_pad, CoverageGrid, FuzzyEnParams, GridSpec, PadFrame, RectFootprint,
    RegulationInput, Regulator, RegulatorConfig, SlidingFuzzyEn, Tolerance,
};
use swab_common::plan::{ZigzagPlan, ZigzagSpec};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only this test's thread is counted: the harness's own threads allocate concurrently.
    static ARMED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    if ARMED.with(|a| a.get()) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn control_tick_path_does_not_allocate() {
    let params = FuzzyEnParams { m: 2, r: Tolerance::Absolute(0.05), n: 2.0 };
    let mut fuzzy = SlidingFuzzyEn::new(256, &params).unwrap();
    let mut reg = Regulator::new(RegulatorConfig::default()).unwrap();
    let mut grid = CoverageGrid::new(GridSpec::default()).unwrap();
    let plan = ZigzagPlan::new(ZigzagSpec::default()).unwrap();
    let mut frame: PadFrame = [[0.0; 16]; 16];
    let mut points = plan.setpoints();
    ARMED.with(|a| a.set(true));
    let before = ALLOCS.load(Ordering::Relaxed);
    // 2000 ticks: well past the window filling and several re-summations.
    let mut decisions = 0;
    for (k, sp) in points.by_ref().take(2000).enumerate() {
        let (row, col) = ((sp.y / 0.00625) as usize % 16, (sp.x / 0.00625) as usize % 16);
        frame[row][col] = 3.0 + (k % 7) as f64 * 0.1;
        let contact = centroid_pad(&frame, 0.05, 0.5).unwrap();
        let d_mm = contact.centroid().map(|c| centroid_error(&c, sp.x, sp.y).0 * 1e3).unwrap_or(0.0);
        let fuzzy_en = fuzzy.push(d_mm).unwrap();
        let dec = reg
            .step(&RegulationInput { contact, target: [sp.x, sp.y], roll_axis_angle: 0.0, fuzzy_en })
            .unwrap();
        decisions += dec.in_contact as usize;
        grid.add_footprint(&RectFootprint { x: sp.x, y: sp.y, yaw: 0.3, length: 0.025, width: 0.025 }, 0.002)
            .unwrap();
        grid.add_pad_frame(&frame, [0.0, 0.0], 0.05, 0.002).unwrap();
        frame[row][col] = 0.0;
    }
    let report = grid.finish();
    let after = ALLOCS.load(Ordering::Relaxed);
    ARMED.with(|a| a.set(false));
    assert_eq!(after - before, 0, "allocations on the tick path");
    assert_eq!(decisions, 2000);
    assert!(report.covered_cells > 0);
}
