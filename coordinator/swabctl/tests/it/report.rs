//! Round reports: a store with a round (complete, faulted, complete without recording, pending with a
//! damaged recording) and recordings on disk gives one HTML with the results table, a section per site,
//! the faults, the missing-recording note, each swab's quality verdict and lab result, a colour scale beside
//! each heat map and well-formed inline SVGs.

use swab_agent::cell::safety::{Fault, Source};
use swab_agent::hal::{secs_to_nanos, Pose, PAD_CELLS};
use swab_agent::record::{recording_path, tap, RecorderConfig, RecordingMeta, RecordingWriter};
use swab_common::proto::{Outcome, ResultMetrics, ResultReport, Site, PROTO_VERSION};
use swab_common::trace::{ControlMode, Phase, TraceRow};
use swab_coordinator::report::{write_round_report, ReportError};
use swab_coordinator::Store;

fn site(id: &str) -> Site {
    Site { id: id.into(), zone: 1, location: format!("line 1 <{id}>"), area_cm2: 100.0 }
}

fn row(k: u64, phase: Phase) -> TraceRow {
    let t = k as f64 * 0.002;
    let track = phase == Phase::Track;
    TraceRow {
        t_s: t,
        phase,
        mode: if track { ControlMode::Hybrid } else { ControlMode::Position },
        force_n: if track { 8.0 + 0.2 * (t * 9.0).sin() } else { 0.0 },
        force_ref_n: if track { 8.0 } else { 0.0 },
        roll_rad: 0.0,
        tcp: [0.4, 0.0, 0.2],
        plan_xy: [0.05, 0.05],
        region: 0,
        beta: 1.0,
        centroid: (track && k % 5 == 0).then_some([0.05, 0.05]),
        centroid_error_m: (track && k % 5 == 0).then_some(0.001 + 0.0005 * (t * 3.0).cos()),
        fuzzy_en: None,
        misaligned: false,
        unstable: false,
        tilt_rad: 0.0,
        lead_m: 0.0,
    }
}

/// A synthetic recording: 0.2 s transit, then tracking that presses a 4x4 patch of the pad; `fault` ends it.
fn record(dir: &std::path::Path, task: &str, attempt: u32, fault: Option<Fault>) {
    let meta = RecordingMeta {
        task_id: task.into(),
        attempt,
        plant: "p1".into(),
        cell: "c1".into(),
        site: "x".into(),
        bundle_version: Some(2),
        start_unix_ns: 1_700_000_000_000_000_000,
        site_origin_m: [0.35, -0.05, 0.05],
        pad_cell_m: swab_agent::hal::PAD_PITCH_M,
    };
    let mut w =
        RecordingWriter::create(&recording_path(dir, task).unwrap(), &meta, &RecorderConfig::default())
            .unwrap();
    let (mut tx, mut rx) = tap(64);
    let pose = Pose::new(nalgebra::Vector3::new(0.4, 0.0, 0.2), nalgebra::UnitQuaternion::identity());
    let mut pad = [[0.0; PAD_CELLS]; PAD_CELLS];
    for k in 0..1000u64 {
        let phase = if k < 100 { Phase::Transit } else { Phase::Track };
        if phase == Phase::Track {
            for line in &mut pad[4..8] {
                line[4..8].fill(1.0);
            }
        }
        tx.cycle(secs_to_nanos(k as f64 * 0.002), &row(k, phase), &pose, Some((k / 5) as u32), &pad);
        while let Some(e) = rx.pop() {
            w.write(&e).unwrap();
        }
    }
    if let Some(f) = fault {
        tx.safety(secs_to_nanos(2.0), Phase::Track, f);
        while let Some(e) = rx.pop() {
            w.write(&e).unwrap();
        }
    }
    w.finish(rx.dropped(), None).unwrap();
}

fn result(t: &swab_common::proto::TaskAssignment, outcome: Outcome) -> ResultReport {
    ResultReport {
        proto: PROTO_VERSION,
        task_id: t.task_id.clone(),
        attempt: t.attempt,
        idempotency_key: t.idempotency_key.clone(),
        round_id: t.round_id.clone(),
        plant: t.plant.clone(),
        cell: t.cell.clone(),
        site_id: t.site.id.clone(),
        sample_id: format!("S-{}", t.task_id),
        bundle_version: Some(2),
        started_at_ms: Some(1),
        finished_at_ms: 2,
        metrics: Some(ResultMetrics {
            coverage_pct: 97.25,
            force_rmse_n: 0.125,
            centroid_error_mm: 1.5,
            fuzzy_en: 0.3,
            duration_s: 95.0,
        }),
        outcome,
        canary_guard: None,
    }
}

#[test]
fn a_round_report_has_its_tables_sections_notes_and_well_formed_plots() {
    let dir = tempfile::tempdir().unwrap();
    let recordings = dir.path().join("recordings");
    std::fs::create_dir_all(&recordings).unwrap();
    let mut store = Store::open(&dir.path().join("c.db")).unwrap();
    let sites: Vec<(String, Site)> =
        ["a", "b", "c", "d"].iter().map(|s| ("p1".to_string(), site(s))).collect();
    for (p, s) in &sites {
        store.upsert_site(p, s).unwrap();
    }
    store
        .create_round("r1", "{}", &sites, "sponge", 8.0, &swab_common::plan::ZigzagSpec::default(), None, 0)
        .unwrap();
    // Offer and report the first three tasks; the fourth stays pending.
    for (n, outcome) in [
        Outcome::Complete,
        Outcome::Incomplete { reason: "Device error from ForceCell".into() },
        Outcome::Complete,
    ]
    .into_iter()
    .enumerate()
    {
        let t =
            store.pending_tasks().unwrap().into_iter().find(|t| t.task_id == format!("r1-{n:04}")).unwrap();
        let a = t.assignment("c1");
        store.record_offer(&a, 1).unwrap();
        store.record_accepted(&a.idempotency_key).unwrap();
        assert!(store.ingest_result(&result(&a, outcome), 3).unwrap());
    }
    record(&recordings, "r1-0000", 0, None);
    record(&recordings, "r1-0001", 0, Some(Fault::Device { sensor: Source::ForceCell }));
    // r1-0002: no recording. r1-0003: a damaged file.
    std::fs::write(recordings.join("r1-0003.mcap"), b"not an mcap").unwrap();

    let lab = swab_common::proto::LabResult {
        verdict: swab_common::proto::LabVerdict::Positive,
        organism: "Listeria monocytogenes".into(),
        note: String::new(),
        entered_by: "carol".into(),
        entered_at_ms: 10,
    };
    store.record_lab_result("S-r1-0000", &lab, &Default::default()).unwrap();

    let out = dir.path().join("out");
    let files = write_round_report(&store, "r1", &recordings, &out).unwrap();
    assert_eq!(files.html, out.join("round-r1.html"));
    assert_eq!(files.tasks, 4);
    assert_eq!(files.missing_recordings, vec!["r1-0002".to_string()]);
    assert_eq!(files.damaged_recordings, vec!["r1-0003".to_string()]);
    let html = std::fs::read_to_string(&files.html).unwrap();

    // Self-contained: no external references.
    assert!(!html.contains("src=\"http") && !html.contains("href=\"http") && !html.contains("<link"));
    assert!(html.contains("4 tasks: 2 complete, 1 incomplete, 1 without a result."));
    // The results table: a header and one row per task, the numbers formatted.
    let table = &html[html.find("<table id=\"results\">").unwrap()..];
    let table = &table[..table.find("</table>").unwrap()];
    assert_eq!(table.matches("<tr class=\"done\">").count(), 2);
    assert_eq!(table.matches("<tr class=\"incomplete\">").count(), 1);
    assert_eq!(table.matches("<tr class=\"pending\">").count(), 1);
    assert!(table.contains("<td>97.2</td>") || table.contains("<td>97.3</td>"));
    assert!(table.contains("<td>0.125</td>") && table.contains("S-r1-0000"));
    // Each swab's quality verdict with its reasons, and the lab result in force with who entered it.
    assert_eq!(table.matches("<td class=\"l\">PASS</td>").count(), 2, "{table}");
    assert!(table.contains("FAIL: cut short: Device error from ForceCell"), "{table}");
    assert!(table.contains("positive Listeria monocytogenes (carol, 19"), "{table}");
    assert_eq!(table.matches("awaiting lab").count(), 2);
    assert!(html.contains("Plant(s): p1. Sampled from 19") && html.contains("Report generated 20"));
    assert!(html.contains("<section id=\"signature\">") && html.contains("Reviewed by"));
    // Site locations are escaped, not injected.
    assert!(html.contains("line 1 &lt;a&gt;") && !html.contains("line 1 <a>"));
    // Faults and incomplete swabs.
    let faults = &html[html.find("<ul id=\"faults\">").unwrap()..];
    let faults = &faults[..faults.find("</ul>").unwrap()];
    assert!(faults.contains("r1-0001 at b: incomplete: Device error from ForceCell"));
    assert!(faults.contains("fault Device (code 9) in Track at 2.000 s"));
    assert!(faults.contains("r1-0003 at d: no result yet"));
    // A section per site, with the missing and damaged recordings said so.
    for s in ["a", "b", "c", "d"] {
        assert!(html.contains(&format!("<section class=\"site\" id=\"site-p1-{s}\">")), "site {s}");
    }
    assert!(html.contains("No recording for task r1-0002 was provided."));
    assert!(html.contains("The recording of task r1-0003 could not be read"));
    // Three plots per recorded task, each a well-formed SVG document.
    let mut svgs = Vec::new();
    let mut rest = html.as_str();
    while let Some(i) = rest.find("<svg") {
        let j = rest[i..].find("</svg>").unwrap() + i + "</svg>".len();
        svgs.push(&rest[i..j]);
        rest = &rest[j..];
    }
    // Per recorded task: heat map, its colour scale, force tracking, centroid error.
    assert_eq!(svgs.len(), 8);
    assert_eq!(svgs.iter().filter(|s| s.starts_with("<svg class=\"scale\"")).count(), 2);
    for svg in &svgs {
        let doc = roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("malformed SVG: {e}"));
        assert_eq!(doc.root_element().tag_name().name(), "svg");
    }
    // The heat map counts the 16 pressed cells of the 4x4 patch.
    assert_eq!(html.matches("(16/256 cells touched)").count(), 2);

    assert!(matches!(
        write_round_report(&store, "r9", &recordings, &out),
        Err(ReportError::UnknownRound(r)) if r == "r9"
    ));
    assert!(matches!(
        write_round_report(&store, "../r1", &recordings, &out),
        Err(ReportError::InvalidRound { .. })
    ));
}
