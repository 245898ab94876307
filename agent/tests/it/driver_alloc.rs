//! The per-cycle driver calls (`read_state`, `servo`, `read_force`, `read_frame`) never allocate: a
//! counting global allocator watches the calling thread only (the drivers' I/O threads may allocate).

use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use swab_agent::drivers::rtde::{RtdeArm, RtdeConfig, RtdeSimConfig, RtdeSimServer};
use swab_agent::drivers::serial::{FsrSerial, FsrSimulator, PadSerial, PadSimulator, SerialConfig};
use swab_agent::hal::WallClock;
use swab_agent::hal::{Arm, ForceCell, Pose, PressurePad, SafetyMode};
use swab_test_support::allocations;

use crate::common::StillArm;

#[test]
fn per_cycle_calls_do_not_allocate() {
    let clock = WallClock::default();
    let server = RtdeSimServer::spawn(StillArm(SafetyMode::Normal), RtdeSimConfig::default()).unwrap();
    let mut cfg = RtdeConfig::new(server.addr());
    cfg.stale_after = Duration::from_secs(2);
    let mut arm = RtdeArm::connect(cfg, clock).unwrap();
    let fsr_sim = FsrSimulator::spawn(Duration::from_millis(1), |s| (s % 4096) as u16).unwrap();
    let pad_sim = PadSimulator::spawn(Duration::from_millis(10), |s, c| c[0][0] = (s % 4096) as u16).unwrap();
    let mut fc = SerialConfig::fsr(fsr_sim.path());
    fc.stale_after = Duration::from_secs(2);
    let mut pc = SerialConfig::pad(pad_sim.path());
    pc.stale_after = Duration::from_secs(2);
    let mut fsr = FsrSerial::open(fc, clock).unwrap();
    let mut pad = PadSerial::open(pc, clock).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while arm.read_state().is_err() || fsr.read_force().is_err() || pad.read_frame().is_err() {
        assert!(Instant::now() < deadline, "devices did not come up");
        std::thread::sleep(Duration::from_millis(1));
    }
    let target = Pose::new(Vector3::new(0.41, 0.0, 0.3), UnitQuaternion::identity());

    let mut ok = 0u32;
    let ((), counts) = allocations(|| {
        for _ in 0..500 {
            ok += arm.read_state().is_ok() as u32;
            ok += arm.servo(&target).is_ok() as u32;
            ok += fsr.read_force().is_ok() as u32;
            ok += pad.read_frame().is_ok() as u32;
            std::thread::sleep(Duration::from_micros(200));
        }
    });
    assert_eq!(counts.total(), 0, "allocations on the loop thread: {counts:?}");
    // The calls did real work (not only early error returns).
    assert!(ok >= 4 * 450, "only {ok} of 2000 calls succeeded");
}
