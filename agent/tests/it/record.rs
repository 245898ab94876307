//! Swab recordings: a real swab on the simulated cell is recorded through the tap and read back channel by
//! channel against its trace; faults reach the safety channel; bad paths are clear errors; a file cut short
//! by a process death reads as truncated; the tap never blocks, counts its drops and does not allocate.

use std::sync::atomic::AtomicBool;

use swab_agent::cell::rt::{run_to_completion, Cycle, CycleTask};
use swab_agent::cell::safety::{Fault, SafetyConfig, Source};
use swab_agent::cell::swab::{
    ControlMode, ForceReference, Motion, Phase, SwabConfig, SwabOutcome, SwabTask, TraceRow,
};
use swab_agent::experiments::tracking::law;
use swab_agent::hal::{secs_to_nanos, Clock, Pose, PAD_CELLS};
use swab_agent::record::messages::*;
use swab_agent::record::{
    recording_path, spawn_recorder, tap, PadFrame, RecordError, RecorderConfig, Recording, RecordingMeta,
    RecordingWriter, TapEvent, TOPICS,
};
use swab_agent::sim::{FaultEvent, FaultKind, Sensor, SimCell, SimConfig};
use swab_test_support::allocations;

use crate::common::ident;

fn meta(task: &str) -> RecordingMeta {
    RecordingMeta {
        task_id: task.into(),
        attempt: 1,
        plant: "p1".into(),
        cell: "c1".into(),
        site: "s-04".into(),
        bundle_version: Some(3),
        start_unix_ns: 1_700_000_000_000_000_000,
        site_origin_m: [0.35, -0.05, 0.05],
        pad_cell_m: swab_agent::hal::PAD_PITCH_M,
    }
}

/// Centroid and FuzzyEn on (a short FuzzyEn window so a 2 s hold fills it), regulation off so the hold is
/// a plain SA-KLQR force hold.
fn swab_cfg() -> SwabConfig {
    let mut c = SwabConfig::default();
    c.centroid_regulation = false;
    c.fuzzy_window = 40;
    c
}

fn task(sim: &SimConfig, cell: &SimCell, hold_s: f64) -> SwabTask {
    let id = ident();
    SwabTask::new(
        swab_cfg(),
        Motion::Hold { duration_s: hold_s, reference: ForceReference::Constant(8.0) },
        law(id, "sa-klqr").unwrap(),
        id.calibration.clone(),
        *cell.geometry(),
        SafetyConfig::default(),
        secs_to_nanos(sim.control_period_s),
    )
    .expect("a valid swab configuration")
    .with_pad_origin(sim.site.pad_origin_m)
}

fn run(sim: &SimConfig, task: &mut SwabTask) -> SwabOutcome {
    let mut cell = SimCell::new(sim.clone()).unwrap();
    run_to_completion(
        &mut cell,
        task,
        secs_to_nanos(sim.control_period_s),
        &AtomicBool::new(false),
        &Default::default(),
    )
    .expect("the swab starts")
}

/// The whole swab fits the queue (a 2 s hold is ~3 000 cycles plus ~600 pad frames), so nothing may drop.
const BIG: usize = 16_384;

fn nanos(t: &Time) -> u64 {
    t.nanos()
}

#[test]
fn a_recorded_swab_reads_back_channel_by_channel() {
    let dir = tempfile::tempdir().unwrap();
    let path = recording_path(dir.path(), "r1-0000").unwrap();
    let sim = SimConfig::default();
    let cell = SimCell::new(sim.clone()).unwrap();
    let (tx, rx) = tap(BIG);
    let rec = spawn_recorder(&path, &meta("r1-0000"), rx, &RecorderConfig::default()).unwrap();
    let mut t = task(&sim, &cell, 2.0).with_tap(tx);
    let out = run(&sim, &mut t);
    drop(t);
    assert!(out.complete(), "fault {:?} in {:?}", out.fault, out.last_phase);
    let summary = rec.finish(Some(&out)).unwrap();
    assert_eq!(summary.dropped, 0);

    let r = Recording::open(&path).unwrap();
    assert!(!r.truncated);
    assert_eq!(r.meta.as_ref(), Some(&meta("r1-0000")));
    assert_eq!(r.dropped(), Some(0));
    let end = r.end.as_ref().unwrap();
    assert_eq!(end["complete"], "true");
    // Every topic is a JSON channel with a JSON Schema; the Foxglove-native ones use Foxglove's names.
    let topics: Vec<&str> = r.channels().iter().map(|c| c.topic.as_str()).collect();
    assert_eq!(topics, TOPICS.to_vec());
    for c in r.channels() {
        assert_eq!(
            (c.message_encoding.as_str(), c.schema_encoding.as_str()),
            ("json", "jsonschema"),
            "{}",
            c.topic
        );
        assert_eq!(end[&format!("count:{}", c.topic)], c.messages.to_string(), "{}", c.topic);
    }
    assert_eq!(r.channel(TOPIC_TF).unwrap().schema_name, "foxglove.FrameTransforms");
    assert_eq!(r.channel(TOPIC_PAD_GRID).unwrap().schema_name, "foxglove.Grid");
    assert_eq!(r.channel(TOPIC_LOG).unwrap().schema_name, "foxglove.Log");

    let s = r.series().unwrap();
    // The transforms: world -> tool every cycle, world -> site (fixed) with every pad frame.
    let tool: Vec<&FrameTransform> =
        s.tf.iter().flat_map(|m| &m.transforms).filter(|t| t.child_frame_id == FRAME_TOOL).collect();
    let site: Vec<&FrameTransform> =
        s.tf.iter().flat_map(|m| &m.transforms).filter(|t| t.child_frame_id == FRAME_SITE).collect();
    assert_eq!(tool.len() + site.len(), s.tf.len(), "one transform per /tf message");
    assert_eq!(site.len(), s.pad_frames.len());
    assert!(tool.iter().chain(&site).all(|t| t.parent_frame_id == FRAME_WORLD));
    for t in &site {
        assert_eq!([t.translation.x, t.translation.y, t.translation.z], meta("r1-0000").site_origin_m);
        assert_eq!(t.rotation, Quaternion::IDENTITY);
    }
    let trace = &out.trace;
    let n = trace.len();
    assert!(n > 1000, "{n} cycles");
    for (name, len) in [
        ("force", s.force.len()),
        ("roll", s.roll.len()),
        ("tool", tool.len()),
        ("phase", s.phase.len()),
        ("region", s.region.len()),
    ] {
        assert_eq!(len, n, "{name}: one message per recorded cycle");
    }
    let start = meta("r1-0000").start_unix_ns;
    let raw_force = r.raw(TOPIC_FORCE);
    for (i, row) in trace.iter().enumerate() {
        // Each value at the recording's resolution (`decimals`), exactly: serde_json's float_roundtrip
        // reads back the very double written.
        let f = &s.force[i];
        let n = |x| rounded(x, decimals::FORCE);
        let m = |x| rounded(x, decimals::LENGTH);
        assert_eq!(
            (f.t_s, f.measured_n, f.reference_n),
            (rounded(row.t_s, decimals::TIME), n(row.force_n), n(row.force_ref_n)),
            "force {i}"
        );
        assert_eq!(s.roll[i].roll_rad, rounded(row.roll_rad, decimals::ANGLE), "roll {i}");
        let p = &tool[i].translation;
        assert_eq!([p.x, p.y, p.z], row.tcp.map(m), "tcp {i}");
        assert_eq!(tool[i].timestamp, f.timestamp);
        let q = &tool[i].rotation;
        // A unit quaternion to the components' 1e-7 rounding (norm within 4 x 2 x 0.5e-7 of 1).
        assert!(((q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w) - 1.0).abs() < 4e-7, "tcp {i} orientation");
        assert_eq!((s.phase[i].phase, s.phase[i].mode), (row.phase, row.mode), "phase {i}");
        assert_eq!(s.phase[i].phase_id, phase_id(row.phase));
        assert_eq!(
            (s.region[i].region as usize, s.region[i].beta),
            (row.region, rounded(row.beta, decimals::RATIO)),
            "region {i}"
        );
        // Log time = start + time since the first cycle, and the message's own timestamp says the same.
        assert_eq!(raw_force[i].log_time, nanos(&f.timestamp));
        assert_eq!(raw_force[i].log_time, raw_force[i].publish_time);
        let expect = start + secs_to_nanos(row.t_s);
        assert!(
            raw_force[i].log_time.abs_diff(expect) <= 1,
            "force {i}: log time {} vs {expect}",
            raw_force[i].log_time
        );
    }
    assert!(raw_force.windows(2).all(|w| w[1].log_time > w[0].log_time), "log times increase");
    for phase in [Phase::Transit, Phase::Approach, Phase::Align, Phase::Track, Phase::Retract] {
        assert!(s.phase.iter().any(|m| m.phase == phase), "{phase:?} was recorded");
    }
    assert!(s.phase.iter().any(|m| m.mode == ControlMode::Hybrid));

    let with_c: Vec<&TraceRow> = trace.iter().filter(|r| r.centroid.is_some()).collect();
    assert!(!with_c.is_empty());
    assert_eq!(s.centroid.len(), with_c.len());
    let len = |x| rounded(x, decimals::LENGTH);
    for (m, row) in s.centroid.iter().zip(&with_c) {
        assert_eq!(m.t_s, rounded(row.t_s, decimals::TIME));
        assert_eq!(Some([m.x_m, m.y_m]), row.centroid.map(|c| c.map(len)));
        assert_eq!(Some(m.error_m), row.centroid_error_m.map(len));
        assert_eq!([m.plan_x_m, m.plan_y_m], row.plan_xy.map(len));
    }
    let with_f: Vec<&TraceRow> = with_c.iter().copied().filter(|r| r.fuzzy_en.is_some()).collect();
    assert!(!with_f.is_empty(), "the 40-frame FuzzyEn window filled during the hold");
    assert_eq!(s.fuzzy.len(), with_f.len());
    for (m, row) in s.fuzzy.iter().zip(&with_f) {
        let t = rounded(row.t_s, decimals::TIME);
        assert_eq!((m.t_s, Some(m.fuzzy_en)), (t, row.fuzzy_en.map(|v| rounded(v, decimals::RATIO))));
    }

    // Pad frames: the 100 Hz pad against the 500 Hz loop, every frame once, in order, each a 16x16 grid
    // whose cells add up to the frame's stated total (to the grid's 1 mN resolution: 256 cells x 0.5 mN).
    let total_s = trace.last().unwrap().t_s;
    let frames = &s.pad_frames;
    // Frames arrive every 10 ms: 1 frame of slack at each end of the swab.
    assert!((frames.len() as f64 - total_s * 100.0).abs() <= 2.0, "{} frames in {total_s} s", frames.len());
    assert!(frames.windows(2).all(|w| w[1].seq > w[0].seq && w[1].t_s > w[0].t_s));
    let frame_msgs: Vec<PadFrameMsg> = r.decode(TOPIC_PAD_FRAME).unwrap();
    for (f, m) in frames.iter().zip(&frame_msgs) {
        assert_eq!(f.forces.len(), 16);
        assert!(f.forces.iter().all(|row| row.len() == 16));
        let sum: f64 = f.forces.iter().flatten().map(|v| *v as f64).sum();
        // 256 cells x 0.5 mN of grid rounding, plus the stated total's own 0.05 mN.
        assert!((sum - m.total_n).abs() <= 256.0 * 0.0005 + 1e-4, "cells {sum} N, stated {} N", m.total_n);
        let peak = f.forces.iter().flatten().fold(0.0f32, |a, b| a.max(*b)) as f64;
        assert!((peak - m.peak_n).abs() <= 0.0005 + 1e-4, "peak {peak} N, stated {} N", m.peak_n);
    }
    // Pressing at 8 N the pad carries load; in transit (off the surface) only its noise floor: a factor 5
    // leaves room for noise and still fails if frames were shuffled between phases.
    let load = |f: &PadFrame| f.forces.iter().flatten().map(|v| *v as f64).sum::<f64>();
    let mean = |p: Phase| {
        let l: Vec<f64> = frames.iter().filter(|f| f.phase == p).map(load).collect();
        l.iter().sum::<f64>() / l.len().max(1) as f64
    };
    assert!(
        mean(Phase::Track) > 5.0 * mean(Phase::Transit),
        "track {} transit {}",
        mean(Phase::Track),
        mean(Phase::Transit)
    );
    assert!(s.safety.is_empty() && s.log.is_empty(), "a complete swab has no safety event");
}

#[test]
fn a_fault_is_recorded_on_the_safety_channel() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fault.mcap");
    let mut sim = SimConfig::default();
    sim.faults = vec![FaultEvent::new(
        3.0,
        FaultKind::Dropout { sensor: Sensor::Fsr, duration_s: 1.0, corrupt: false },
    )];
    let cell = SimCell::new(sim.clone()).unwrap();
    let (tx, mut rx) = tap(BIG);
    let mut t = task(&sim, &cell, 6.0).with_tap(tx);
    let out = run(&sim, &mut t);
    assert_eq!(out.fault, Some(Fault::Device { sensor: Source::ForceCell }));
    // The synchronous writer: drain after the run (what a test or a replay tool does).
    let mut w = RecordingWriter::create(&path, &meta("r1-0001"), &RecorderConfig::default()).unwrap();
    let mut faults = 0;
    while let Some(ev) = rx.pop() {
        faults += matches!(ev, TapEvent::Safety(_)) as usize;
        w.write(&ev).unwrap();
    }
    assert_eq!(faults, 1);
    w.finish(rx.dropped(), Some(&out)).unwrap();
    let r = Recording::open(&path).unwrap();
    let s = r.series().unwrap();
    assert_eq!(s.safety.len(), 1);
    let e = &s.safety[0];
    assert_eq!((e.kind.as_str(), e.code, e.phase), ("Device", 9, Phase::Track));
    assert_eq!(e.reason, Fault::Device { sensor: Source::ForceCell }.to_string());
    assert_eq!(serde_json::from_value::<Fault>(e.detail.clone()).unwrap(), out.fault.unwrap());
    // The fault came after the last recorded tracking cycle, within one control period.
    let last = out.trace.iter().rev().find(|r| r.phase == Phase::Track).unwrap();
    assert!(e.t_s > last.t_s && e.t_s - last.t_s < 0.0025, "fault at {} s, last cycle {} s", e.t_s, last.t_s);
    assert_eq!(s.log.len(), 1);
    assert_eq!(s.log[0].level, 4);
    assert!(s.log[0].message.contains("Device"));
    let end = r.end.as_ref().unwrap();
    assert_eq!((end["complete"].as_str(), end["last_phase"].as_str()), ("false", "Track"));
}

#[test]
fn bad_paths_and_bad_metadata_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing_dir = dir.path().join("no-such-dir").join("x.mcap");
    match RecordingWriter::create(&missing_dir, &meta("t1"), &RecorderConfig::default()) {
        Err(e @ RecordError::Io { .. }) => assert!(e.to_string().contains("no-such-dir"), "{e}"),
        other => panic!("expected an I/O error, got {:?}", other.err()),
    }
    let (_tx, rx) = tap(4);
    assert!(matches!(
        spawn_recorder(&missing_dir, &meta("t1"), rx, &RecorderConfig::default()),
        Err(RecordError::Io { .. })
    ));
    match Recording::open(&dir.path().join("absent.mcap")) {
        Err(e @ RecordError::Io { .. }) => assert!(e.to_string().contains("absent.mcap"), "{e}"),
        other => panic!("expected an I/O error, got {other:?}"),
    }
    let not_mcap = dir.path().join("notes.mcap");
    std::fs::write(&not_mcap, b"just some text, not a recording").unwrap();
    assert!(matches!(Recording::open(&not_mcap), Err(RecordError::NotMcap { .. })));
    let mut bad = meta("t1");
    bad.task_id = "../escape".into();
    assert!(matches!(
        RecordingWriter::create(&dir.path().join("y.mcap"), &bad, &RecorderConfig::default()),
        Err(RecordError::InvalidMeta { field: "task_id", .. })
    ));
    assert!(matches!(
        recording_path(dir.path(), "a/b"),
        Err(RecordError::InvalidMeta { field: "task_id", .. })
    ));
    let mut cfg = RecorderConfig::default();
    cfg.flush_every_s = f64::NAN;
    assert!(matches!(
        RecordingWriter::create(&dir.path().join("z.mcap"), &meta("t1"), &cfg),
        Err(RecordError::InvalidConfig { field: "flush_every_s", .. })
    ));
}

/// A synthetic cycle at time `k` periods: enough to exercise the file format without a simulation.
fn synthetic(k: u64) -> TraceRow {
    let t = k as f64 * 0.002;
    TraceRow {
        t_s: t,
        phase: Phase::Track,
        mode: ControlMode::Hybrid,
        force_n: 8.0 + (t * 7.0).sin(),
        force_ref_n: 8.0,
        roll_rad: 0.01 * t,
        tcp: [0.4, -0.02 + 0.001 * t, 0.2],
        plan_xy: [0.05, 0.01 * t],
        region: (k % 3) as usize,
        beta: 0.5,
        centroid: (k % 5 == 0).then_some([0.05, 0.01 * t]),
        centroid_error_m: (k % 5 == 0).then_some(0.001),
        fuzzy_en: Some(0.2),
        misaligned: false,
        unstable: false,
        tilt_rad: 0.0,
        lead_m: 0.0,
    }
}

fn write_synthetic(
    w: &mut RecordingWriter,
    from: u64,
    to: u64,
    tx: &mut swab_agent::record::Tap,
    rx: &mut swab_agent::record::TapReceiver,
) {
    let pose = Pose::new(nalgebra::Vector3::new(0.4, 0.0, 0.2), nalgebra::UnitQuaternion::identity());
    let mut pad = [[0.0; PAD_CELLS]; PAD_CELLS];
    for k in from..to {
        pad[(k % 16) as usize][3] = 1.0 + k as f64;
        tx.cycle(secs_to_nanos(k as f64 * 0.002), &synthetic(k), &pose, Some((k / 5) as u32), &pad);
        while let Some(ev) = rx.pop() {
            w.write(&ev).unwrap();
        }
    }
}

#[test]
fn a_recording_cut_by_a_process_death_reads_as_truncated() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.mcap");
    let (mut tx, mut rx) = tap(64);
    let mut w = RecordingWriter::create(&path, &meta("r1-0002"), &RecorderConfig::default()).unwrap();
    write_synthetic(&mut w, 0, 900, &mut tx, &mut rx);
    w.flush().unwrap();
    let at_flush = w.counts();
    // What a kill -9 right now leaves on disk.
    let died = std::fs::read(&path).unwrap();
    write_synthetic(&mut w, 900, 1500, &mut tx, &mut rx);
    w.finish(rx.dropped(), None).unwrap();

    let full = Recording::from_bytes("full", &std::fs::read(&path).unwrap()).unwrap();
    assert!(!full.truncated);
    assert_eq!(full.raw(TOPIC_FORCE).len(), 1500);
    assert_eq!(full.end.as_ref().unwrap()["complete"], "unknown");

    let cut = Recording::from_bytes("died", &died).unwrap();
    assert!(cut.truncated, "no data end, no end magic");
    assert!(cut.end.is_none());
    assert_eq!(cut.meta.as_ref(), Some(&meta("r1-0002")));
    for c in cut.channels() {
        assert_eq!(
            c.messages as u64, at_flush[&c.topic],
            "{}: everything before the flush survived",
            c.topic
        );
    }
    let forces = cut.decode::<ForceMsg>(TOPIC_FORCE).unwrap();
    assert_eq!(forces, full.decode::<ForceMsg>(TOPIC_FORCE).unwrap()[..900].to_vec());

    // Cut anywhere (mid-chunk, mid-record): never a panic, always a truncated prefix of the full recording.
    let bytes = std::fs::read(&path).unwrap();
    let mut last = 0;
    for frac in [0.05, 0.2, 0.45, 0.7, 0.95, 0.999] {
        let n = (bytes.len() as f64 * frac) as usize;
        let r = Recording::from_bytes("cut", &bytes[..n]).unwrap();
        assert!(r.truncated, "cut at {n} of {}", bytes.len());
        let got = r.raw(TOPIC_FORCE).len();
        assert!(got >= last && got <= 1500, "cut at {n}: {got} force messages after {last}");
        assert_eq!(r.raw(TOPIC_FORCE), &full.raw(TOPIC_FORCE)[..got]);
        last = got;
    }
    assert!(matches!(Recording::from_bytes("tiny", &bytes[..4]), Err(RecordError::NotMcap { .. })));
}

#[test]
fn the_tap_counts_drops_instead_of_blocking() {
    let (mut tx, mut rx) = tap(4);
    let pose = Pose::new(nalgebra::Vector3::new(0.4, 0.0, 0.2), nalgebra::UnitQuaternion::identity());
    let pad = [[0.0; PAD_CELLS]; PAD_CELLS];
    // Ten cycles, one pad frame (seq 0) on the first: 11 events into 4 slots.
    for k in 0..10 {
        tx.cycle(k * 2_000_000, &synthetic(k), &pose, Some(0), &pad);
    }
    assert_eq!(tx.dropped(), 7);
    assert_eq!(rx.dropped(), 7);
    assert!(matches!(rx.pop(), Some(TapEvent::PadFrame(p)) if p.seq == 0));
    assert!(matches!(rx.pop(), Some(TapEvent::Cycle(c)) if c.t_ns == 0));
    assert_eq!(rx.pending(), 2);
    assert!(!rx.is_abandoned());
    drop(tx);
    assert!(rx.is_abandoned());
}

#[test]
fn the_cycle_with_a_tap_does_not_allocate() {
    let sim = SimConfig::default();
    let mut cell = SimCell::new(sim.clone()).unwrap();
    let period = secs_to_nanos(sim.control_period_s);
    // A small queue that fills: the full-queue path must not allocate either.
    let (tx, _rx) = tap(256);
    let mut t = task(&sim, &cell, 2.0).with_tap(tx);
    let mut now = cell.now();
    t.start(&mut cell, now).expect("the swab starts");
    let mut allocated = 0;
    // 2 000 cycles = 4 s: transit, approach, alignment and the hold.
    for _ in 0..2_000 {
        let (r, counts) = allocations(|| t.cycle(&mut cell, now, false));
        allocated += counts.total();
        if let Cycle::Done(o) = r {
            assert!(o.complete(), "{:?}", o.fault);
            break;
        }
        now += period;
        cell.sleep_until(now);
    }
    assert_eq!(allocated, 0);
}
