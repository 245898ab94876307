//! The cell loop on the simulated cell: SA-KLQR swabs complete with the expected quality, faults latch,
//! retract and are reported, no command is built from bad data, and the 500 Hz cycle does not allocate.

use swab_agent::cell::rt::{Cycle, CycleTask};
use swab_agent::cell::safety::{Fault, SafetyConfig, Source};
use swab_agent::cell::swab::{ForceReference, Motion, Phase, SwabConfig, SwabTask};
use swab_agent::experiments::tracking::law;
use swab_agent::experiments::{default_plan as plan_result, run_swab as run_swab_counted};
use swab_agent::hal::{secs_to_nanos, Arm, Clock};
use swab_agent::identify::Identified;
use swab_agent::sim::{FaultEvent, FaultKind, Sensor, SimCell, SimConfig};
use swab_test_support::allocations;

use crate::common::ident;

fn default_plan() -> swab_common::plan::ZigzagPlan {
    plan_result().expect("the experiments' plan is valid")
}

fn run_swab(
    sim: &SimConfig,
    id: &Identified,
    law: swab_agent::cell::force::ForceLaw,
    cfg: SwabConfig,
    motion: Motion,
) -> swab_agent::cell::swab::SwabOutcome {
    run_swab_counted(sim, id, law, cfg, motion).expect("the swab runs").0
}

fn no_regulation() -> SwabConfig {
    let mut c = SwabConfig::default();
    c.centroid_regulation = false;
    c
}

fn hold(f: f64, secs: f64) -> Motion {
    Motion::Hold { duration_s: secs, reference: ForceReference::Constant(f) }
}

#[test]
fn identified_models_are_valid_and_predict_well() {
    let id = ident();
    id.models.validate().expect("the identified set validates");
    // One-step force prediction on held-out data: every region explains most of the variance
    // (the PRBS moves the force by ~1 N; noise is ~0.05 N).
    for r in &id.models.regions {
        assert!(r.validation_r2 > 0.8, "region {:?}: R^2 {}", r.centre, r.validation_r2);
        assert!(r.validation_rmse_n < 0.1, "region {:?}: RMSE {}", r.centre, r.validation_rmse_n);
    }
}

#[test]
fn saklqr_holds_a_constant_force() {
    let id = ident();
    let out =
        run_swab(&SimConfig::default(), id, law(id, "sa-klqr").unwrap(), no_regulation(), hold(8.0, 3.0));
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    // 0.3 N is ~6 x the FSR noise after calibration; a mistuned or unstable loop is far above it.
    assert!(out.metrics.force_rmse_n < 0.3, "RMSE {} N", out.metrics.force_rmse_n);
    assert!(
        out.metrics.align_s > 0.0 && out.metrics.align_s < 3.0,
        "alignment took {} s",
        out.metrics.align_s
    );
    assert!((out.metrics.tracking_s - 3.0).abs() < 0.01);
}

#[test]
fn zigzag_swab_completes_and_covers_the_site() {
    let id = ident();
    let out = run_swab(
        &SimConfig::default(),
        id,
        law(id, "sa-klqr").unwrap(),
        no_regulation(),
        Motion::Zigzag(default_plan()),
    );
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    let m = out.metrics;
    assert!(m.tracking_s >= default_plan().duration() - 0.01, "tracking {} s", m.tracking_s);
    // Strokes 20 mm apart with a 25 mm sponge: the pad sees the whole site but its rim cells.
    assert!(m.coverage_pct > 95.0, "coverage {} %", m.coverage_pct);
    assert!(m.force_error_pct < 2.0, "force error {} %", m.force_error_pct);
    // Without regulation the pressure centre trails the plan by the sponge's friction lag plus its pivot
    // (~6.5 mm + ~7 mm along each stroke at 10 N): the drift the regulation must cure is there (measured
    // 1.3 cm), but bounded by the footprint.
    assert!(
        m.centroid_error_m > 0.01 && m.centroid_error_m < 0.02,
        "centroid error {} m",
        m.centroid_error_m
    );
    assert_eq!(m.roll_corrections, 0, "regulation was off");
    assert!(out.trace.iter().all(|r| r.tilt_rad == 0.0 && r.lead_m == 0.0), "regulation was off");
}

#[test]
fn centroid_regulation_acts_during_the_zigzag() {
    let id = ident();
    let out = run_swab(
        &SimConfig::default(),
        id,
        law(id, "sa-klqr").unwrap(),
        SwabConfig::default(),
        Motion::Zigzag(default_plan()),
    );
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    assert!(out.metrics.roll_corrections > 0);
    assert!(out.trace.iter().any(|r| r.misaligned), "the regulator never saw a misalignment");
    assert!(out.metrics.fuzzy_en > 0.0, "no Fuzzy Entropy was computed");
    // The paper's targets with regulation (measured 0.40 cm, 2.2 %): the lead takes out the along-stroke
    // lag that roll cannot reach, and the force modulation stays brief.
    let m = out.metrics;
    assert!(m.centroid_error_m < 0.008, "centroid error {} m", m.centroid_error_m);
    assert!(m.force_error_pct < 3.0, "force error {} %", m.force_error_pct);
    assert!(m.coverage_pct >= 97.0, "coverage {} %", m.coverage_pct);
    // The learned lead is the physical lag (friction over lateral stiffness plus pivot, ~1.4 cm at 10 N),
    // not a runaway: well inside its 2 cm bound at the end of the zigzag.
    let lead = out.trace.iter().rev().find(|r| r.phase == Phase::Track).map(|r| r.lead_m).unwrap();
    assert!((0.005..0.019).contains(&lead), "lead {lead} m");
    assert!(out.trace.iter().all(|r| r.tilt_rad.abs() <= 0.1 + 1e-12), "tilt beyond its bound");
}

#[test]
fn strokes_along_the_handle_complete_both_ways() {
    // The plan module's default runs strokes along x, half of them pushing the raked handle toward the sponge,
    // then a perpendicular second pass. Before the face-tilt sign fix in `sim::tool` the pushing strokes drove
    // the pressure centre off the FSR, the loop rolled to its limit and the envelope stopped the swab; with the
    // face levelled by alignment, pushing and pulling are symmetric and the swab completes undistorted.
    let id = ident();
    let plan = swab_common::plan::ZigzagPlan::new(swab_common::plan::ZigzagSpec::default()).unwrap();
    let (out, counters) = run_swab_counted(
        &SimConfig::default(),
        id,
        law(id, "sa-klqr").unwrap(),
        no_regulation(),
        Motion::Zigzag(plan.clone()),
    )
    .expect("the swab runs");
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    assert_eq!(counters.distortion_events, 0, "no tool distortion on either stroke direction");
    assert!(out.metrics.tracking_s >= plan.duration() - 0.01, "tracking {} s", out.metrics.tracking_s);
    // Same force quality as the strokes across the handle (zigzag_swab_completes_and_covers_the_site).
    assert!(out.metrics.force_error_pct < 2.0, "force error {} %", out.metrics.force_error_pct);
}

/// Runs a 6 s hold at 8 N with one injected fault at 3 s (well inside tracking).
fn with_fault(kind: FaultKind) -> (swab_agent::cell::swab::SwabOutcome, SimCell) {
    let id = ident();
    let mut sim = SimConfig::default();
    sim.faults = vec![FaultEvent::new(3.0, kind)];
    let mut cell = SimCell::new(sim.clone()).unwrap();
    let period = secs_to_nanos(sim.control_period_s);
    let mut task = SwabTask::new(
        no_regulation(),
        hold(8.0, 6.0),
        law(id, "sa-klqr").unwrap(),
        id.calibration.clone(),
        *cell.geometry(),
        SafetyConfig::default(),
        period,
    )
    .expect("a valid swab configuration")
    .with_pad_origin(sim.site.pad_origin_m);
    let out = swab_agent::cell::rt::run_to_completion(
        &mut cell,
        &mut task,
        period,
        &std::sync::atomic::AtomicBool::new(false),
        &Default::default(),
    )
    .expect("the swab starts");
    (out, cell)
}

#[test]
fn nan_pose_faults_and_no_command_is_built_from_it() {
    let (out, cell) = with_fault(FaultKind::ArmPoseNan { duration_s: 0.5 });
    assert_eq!(out.fault, Some(Fault::NonFinite { sensor: Source::Arm }));
    assert!(!out.complete());
    // The sim refuses (and counts) any non-finite or jumping servo target: none was sent.
    assert_eq!(cell.counters().servo_rejected, 0);
    // Retracted from the last trusted pose: the sponge is off the surface.
    assert!(cell.truth().contact_force_n < 0.5, "still pressing {} N", cell.truth().contact_force_n);
}

#[test]
fn fsr_dropout_faults_retracts_and_is_reported_incomplete() {
    let (out, cell) = with_fault(FaultKind::Dropout { sensor: Sensor::Fsr, duration_s: 1.0, corrupt: false });
    assert_eq!(out.fault, Some(Fault::Device { sensor: Source::ForceCell }));
    assert_eq!(out.last_phase, Phase::Track);
    assert!(cell.truth().contact_force_n < 0.5);
}

#[test]
fn stale_pad_frames_fault() {
    let (out, _) = with_fault(FaultKind::Stale { sensor: Sensor::Pad, duration_s: 1.0 });
    assert!(matches!(out.fault, Some(Fault::Stale { sensor: Source::Pad, .. })), "{:?}", out.fault);
}

#[test]
fn protective_stop_is_reported() {
    let (out, mut cell) = with_fault(FaultKind::ProtectiveStop);
    assert!(matches!(out.fault, Some(Fault::RobotSafety { .. })), "{:?}", out.fault);
    assert!(cell.read_state().unwrap().safety_mode != swab_agent::hal::SafetyMode::Normal);
}

#[test]
fn the_cycle_does_not_allocate() {
    let id = ident();
    let sim = SimConfig::default();
    let mut cell = SimCell::new(sim.clone()).unwrap();
    let period = secs_to_nanos(sim.control_period_s);
    let mut cfg = SwabConfig::default();
    cfg.centroid_regulation = true;
    let mut task = SwabTask::new(
        cfg,
        Motion::Zigzag(default_plan()),
        law(id, "sa-klqr").unwrap(),
        id.calibration.clone(),
        *cell.geometry(),
        SafetyConfig::default(),
        period,
    )
    .expect("a valid swab configuration")
    .with_pad_origin(sim.site.pad_origin_m);
    let mut now = cell.now();
    task.start(&mut cell, now).expect("the swab starts");
    let mut cycles = 0u64;
    let mut allocated = 0;
    // 15,000 cycles = 30 s: transit, approach, alignment and a good part of the zigzag.
    for _ in 0..15_000 {
        let (r, counts) = allocations(|| task.cycle(&mut cell, now, false));
        allocated += counts.total();
        cycles += 1;
        if let Cycle::Done(o) = r {
            panic!("swab ended early: {:?}", o.fault);
        }
        now += period;
        cell.sleep_until(now);
    }
    assert_eq!(allocated, 0, "allocations in {cycles} cycles");
}
