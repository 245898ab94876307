//! Each fault hook produces its fault; bad configuration and bad servo targets are refused precisely.

use swab_agent::hal::{
    secs_to_nanos, Arm, ArmError, Clock, ForceCell, Pose, PressurePad, SafetyMode, SensorError, NANOS_PER_SEC,
};
use swab_agent::sim::{FaultEvent, FaultKind, Sensor, SimCell, SimConfig, SimError};

const TICK: u64 = 2_000_000;

fn cell_with(faults: Vec<FaultEvent>) -> SimCell {
    let mut cfg = SimConfig::default();
    cfg.faults = faults;
    SimCell::new(cfg).expect("valid config")
}

/// Holds the home pose for `secs`, calling `f` after each tick's sleep.
fn run(cell: &mut SimCell, secs: f64, mut f: impl FnMut(&mut SimCell)) {
    let home = cell.read_state().unwrap().tcp;
    let start = cell.now();
    for k in 1..=(secs * 500.0).round() as u64 {
        cell.sleep_until(start + k * TICK);
        let _ = cell.servo(&home);
        f(cell);
    }
}

fn t_s(cell: &SimCell) -> f64 {
    cell.now() as f64 / NANOS_PER_SEC as f64
}

#[test]
fn sensor_dropout_fails_reads_for_the_window_only() {
    let mut cell = cell_with(vec![
        FaultEvent::new(0.5, FaultKind::Dropout { sensor: Sensor::Fsr, duration_s: 0.2, corrupt: false }),
        FaultEvent::new(0.5, FaultKind::Dropout { sensor: Sensor::Pad, duration_s: 0.3, corrupt: true }),
    ]);
    let (mut fsr_err, mut pad_err) = (0, 0);
    run(&mut cell, 1.0, |c| {
        let t = t_s(c);
        match c.read_force() {
            Err(e) => {
                assert_eq!(e, SensorError::Disconnected);
                assert!((0.5..0.7).contains(&t), "FSR error outside the window at {t}");
                fsr_err += 1;
            }
            Ok(_) => assert!(!(0.5..0.7).contains(&t), "FSR answered inside the window at {t}"),
        }
        match c.read_frame() {
            // The first frame arrives at 10 ms (100 Hz).
            Err(SensorError::NoData) => assert!(t < 0.01),
            Err(e) => {
                assert_eq!(e, SensorError::Corrupt);
                pad_err += 1;
            }
            Ok(_) => assert!(!(0.5..0.8).contains(&t), "pad answered inside the window at {t}"),
        }
    });
    // 0.2 s and 0.3 s of 2 ms ticks.
    assert_eq!(fsr_err, 100);
    assert_eq!(pad_err, 150);
}

#[test]
fn stale_frames_keep_their_old_stamp_and_sequence() {
    let mut cell = cell_with(vec![
        FaultEvent::new(0.4, FaultKind::Stale { sensor: Sensor::Fsr, duration_s: 0.25 }),
        FaultEvent::new(0.4, FaultKind::Stale { sensor: Sensor::Pad, duration_s: 0.25 }),
    ]);
    let mut max_fsr_age = 0u64;
    let mut max_pad_age = 0u64;
    let mut stale_seq = None;
    run(&mut cell, 1.0, |c| {
        let now = c.now();
        let (Ok(f), Ok(p)) = (c.read_force(), c.read_frame()) else {
            assert!(now < 10_000_000, "only the first 10 ms have no frame yet");
            return;
        };
        max_fsr_age = max_fsr_age.max(now - f.stamp);
        max_pad_age = max_pad_age.max(now - p.stamp);
        if (0.45..0.6).contains(&t_s(c)) {
            let seq = *stale_seq.get_or_insert(f.seq);
            assert_eq!(f.seq, seq, "a stale sample never advances its sequence");
            assert!(f.stamp < secs_to_nanos(0.4));
        }
    });
    // Frozen at ~0.4 s until 0.65 s: ages reach ~250 ms (vs 1 ms / 10 ms when fresh).
    assert!((249_000_000..=251_000_000).contains(&max_fsr_age), "fsr age {max_fsr_age}");
    assert!((249_000_000..=261_000_000).contains(&max_pad_age), "pad age {max_pad_age}");
    // And fresh afterwards.
    let f = cell.read_force().unwrap();
    assert!(cell.now() - f.stamp <= 1_000_000);
}

#[test]
fn spikes_replace_the_next_samples() {
    let mut cell = cell_with(vec![
        FaultEvent::new(0.3, FaultKind::FsrSpike { adc: 4095, samples: 3 }),
        FaultEvent::new(0.3, FaultKind::PadSpike { row: 2, col: 9, value: 3999, samples: 2 }),
    ]);
    let mut fsr_spikes = std::collections::BTreeSet::new();
    let mut pad_spikes = std::collections::BTreeSet::new();
    // Read every 1 ms (the FSR's rate) so no sample is missed.
    let start = cell.now();
    for k in 1..=1000u64 {
        cell.sleep_until(start + k * 1_000_000);
        let f = cell.read_force().unwrap();
        if f.adc == 4095 {
            fsr_spikes.insert(f.seq);
        }
        if let Ok(p) = cell.read_frame() {
            if p.cells[2][9] == 3999 {
                pad_spikes.insert(p.seq);
            }
        }
    }
    assert_eq!(fsr_spikes.len(), 3, "{fsr_spikes:?}");
    assert_eq!(pad_spikes.len(), 2, "{pad_spikes:?}");
    // The spikes are consecutive and start at 0.3 s (sample 300 at 1 kHz, frame 30 at 100 Hz).
    assert_eq!(fsr_spikes.into_iter().collect::<Vec<_>>(), vec![300, 301, 302]);
    assert_eq!(pad_spikes.into_iter().collect::<Vec<_>>(), vec![30, 31]);
}

#[test]
fn arm_pose_nan_fault_makes_the_reported_pose_non_finite() {
    let mut cell = cell_with(vec![FaultEvent::new(0.2, FaultKind::ArmPoseNan { duration_s: 0.1 })]);
    let mut nan_ticks = 0;
    run(&mut cell, 0.5, |c| {
        let s = c.read_state().unwrap();
        let inside = (0.2..0.3).contains(&(s.stamp as f64 / 1e9));
        assert_eq!(!s.tcp.is_finite(), inside, "at {}", s.stamp);
        assert_eq!(s.joints.iter().all(|j| j.is_finite()), !inside);
        if inside {
            nan_ticks += 1;
        }
    });
    assert_eq!(nan_ticks, 50);
    assert!(c_truth_finite(&cell), "ground truth stays finite: only the reading is corrupt");
}

fn c_truth_finite(cell: &SimCell) -> bool {
    cell.truth().tcp.is_finite()
}

#[test]
fn scripted_protective_stop_latches() {
    let mut cell = cell_with(vec![FaultEvent::new(0.1, FaultKind::ProtectiveStop)]);
    let home = cell.read_state().unwrap().tcp;
    run(&mut cell, 0.2, |_| {});
    assert_eq!(cell.read_state().unwrap().safety_mode, SafetyMode::ProtectiveStop);
    assert_eq!(cell.servo(&home), Err(ArmError::Stopped));
    assert_eq!(cell.counters().protective_stops, 1);
    assert_eq!(cell.counters().faults_fired, 1);
    // Latched: still stopped later, until cleared.
    cell.sleep_until(cell.now() + 100 * TICK);
    assert_eq!(cell.read_state().unwrap().safety_mode, SafetyMode::ProtectiveStop);
    cell.clear_stop().unwrap();
    cell.sleep_until(cell.now() + TICK);
    assert_eq!(cell.read_state().unwrap().safety_mode, SafetyMode::Normal);
    assert_eq!(cell.servo(&home), Ok(()));
    // A commanded stop works the same way.
    cell.protective_stop().unwrap();
    assert_eq!(cell.servo(&home), Err(ArmError::Stopped));
    assert_eq!(cell.counters().protective_stops, 2);
}

/// Ticks from `servo` of a 1 mm step until the reported z moves, for `trials` steps.
fn step_delays(cell: &mut SimCell, trials: usize) -> Vec<u64> {
    let mut delays = Vec::new();
    for i in 0..trials {
        // Settle, then step.
        let base = cell.read_state().unwrap().tcp;
        for _ in 0..100 {
            cell.sleep_until(cell.now() + TICK);
            cell.servo(&base).unwrap();
        }
        let z0 = cell.read_state().unwrap().tcp.position.z;
        let mut target = base;
        target.position.z += if i % 2 == 0 { 0.001 } else { -0.001 };
        cell.servo(&target).unwrap();
        let mut ticks = 0;
        loop {
            cell.sleep_until(cell.now() + TICK);
            ticks += 1;
            if (cell.read_state().unwrap().tcp.position.z - z0).abs() > 1e-9 || ticks > 50 {
                break;
            }
            cell.servo(&target).unwrap();
        }
        delays.push(ticks);
    }
    delays
}

#[test]
fn latency_jitter_varies_the_servo_delay() {
    let mut steady = cell_with(vec![]);
    let d = step_delays(&mut steady, 12);
    // latency_cycles = 1: the target takes effect at the next tick, the motion shows in the tick after.
    assert!(d.iter().all(|&x| x == 2), "{d:?}");
    let mut jittery = cell_with(vec![FaultEvent::new(
        0.0,
        FaultKind::LatencyJitter { duration_s: 100.0, extra_cycles: 3 },
    )]);
    let d = step_delays(&mut jittery, 12);
    let (min, max) = (*d.iter().min().unwrap(), *d.iter().max().unwrap());
    // 0..=3 extra cycles, uniform: 12 trials all equal has probability 4 * 4^-12 (seeded, so never flaky).
    assert!(min >= 2 && max <= 5 && max > min, "{d:?}");
}

#[test]
fn wetness_jump_raises_wetness_at_its_time() {
    let mut cell = cell_with(vec![FaultEvent::new(0.3, FaultKind::WetnessJump { delta: 0.5 })]);
    run(&mut cell, 0.29, |_| {});
    let before = cell.truth().wetness;
    run(&mut cell, 0.02, |_| {});
    let after = cell.truth().wetness;
    // Off contact nothing else changes the wetness: the jump is exactly 0.5.
    assert!((after - before - 0.5).abs() < 1e-12, "{before} -> {after}");
    assert!(cell.truth().sponge_stiffness_n_per_m < 500.0 * (1.0 - 0.45 * 0.74));
}

#[test]
fn bad_configuration_is_refused_with_the_field_named() {
    let mut cfg = SimConfig::default();
    cfg.tool.sponge_stiffness_dry_n_per_m = f64::NAN;
    let e = SimCell::new(cfg).err().expect("NaN refused");
    assert!(matches!(e, SimError::NonFinite { field: "tool.sponge_stiffness_dry_n_per_m", .. }), "{e}");

    let mut cfg = SimConfig::default();
    cfg.tool.handle_length_m = -0.1;
    assert!(matches!(
        SimCell::new(cfg).err(),
        Some(SimError::NonPositive { field: "tool.handle_length_m", .. })
    ));

    let mut cfg = SimConfig::default();
    cfg.pad.dead_cells = vec![(3, 3), (16, 0)];
    assert!(matches!(SimCell::new(cfg).err(), Some(SimError::DeadCellOffPad { index: 1, row: 16, col: 0 })));

    let mut cfg = SimConfig::default();
    cfg.faults = vec![
        FaultEvent::new(1.0, FaultKind::ProtectiveStop),
        FaultEvent::new(1.0, FaultKind::Stale { sensor: Sensor::Pad, duration_s: -1.0 }),
    ];
    assert!(matches!(SimCell::new(cfg).err(), Some(SimError::BadFault { index: 1, .. })));

    let mut cfg = SimConfig::default();
    cfg.substeps = 0;
    assert!(matches!(SimCell::new(cfg).err(), Some(SimError::CountOutOfRange { field: "substeps", .. })));

    // Unknown fields in a scenario file are refused, missing ones take defaults.
    assert!(serde_json::from_str::<SimConfig>(r#"{"seed": 3, "tool": {"handel_length_m": 0.1}}"#).is_err());
    let cfg: SimConfig = serde_json::from_str(r#"{"seed": 3, "site": {"site_wetness": 0.9}}"#).unwrap();
    assert_eq!(cfg.seed, 3);
    assert_eq!(cfg.site.site_wetness, 0.9);
    assert_eq!(cfg.tool, SimConfig::default().tool);
}

#[test]
fn bad_servo_targets_are_rejected() {
    let mut cell = cell_with(vec![]);
    let home = cell.read_state().unwrap().tcp;
    let mut nan = home;
    nan.position.x = f64::NAN;
    assert_eq!(cell.servo(&nan), Err(ArmError::Rejected));
    let mut far = home;
    far.position.z += 0.05;
    assert_eq!(cell.servo(&far), Err(ArmError::Rejected));
    let turned = Pose::new(
        home.position,
        home.orientation * nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
    );
    assert_eq!(cell.servo(&turned), Err(ArmError::Rejected));
    assert_eq!(cell.counters().servo_rejected, 3);
    // The arm did not move.
    cell.sleep_until(cell.now() + 50 * TICK);
    assert!((cell.truth().tcp.position - home.position).norm() < 1e-12);
}

#[test]
fn clock_is_monotonic_and_sleep_to_the_past_is_a_no_op() {
    let mut cell = cell_with(vec![]);
    cell.sleep_until(secs_to_nanos(0.0101));
    assert_eq!(cell.now(), 10_100_000);
    let f = cell.read_force().unwrap();
    assert_eq!(f.stamp, 10_000_000, "samples are stamped at conversion (1 kHz grid)");
    cell.sleep_until(5);
    assert_eq!(cell.now(), 10_100_000);
    assert!(matches!(cell_with(vec![]).read_force(), Err(SensorError::NoData)));
}
