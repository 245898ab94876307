//! Recordings as Foxglove reads them: every message on a `foxglove.*` channel validates against Foxglove's
//! published JSON Schema (from the folder `SWAB_FOXGLOVE_SCHEMAS` names) and carries every field it names; every
//! other channel against the schema the file itself carries, which is the one generated from the Rust
//! type; a pad frame rendered through the colour map a viewer uses, over the range the recording states,
//! has visible structure with the contact patch where the centroid says; the shipped layout names only
//! topics the recording has and colours the grid over the same range; a whole default swab stays under its measured size.

use std::sync::atomic::AtomicBool;

use serde_json::Value;
use swab_agent::cell::rt::run_to_completion;
use swab_agent::cell::safety::SafetyConfig;
use swab_agent::cell::swab::{ForceReference, Motion, Phase, SwabConfig, SwabOutcome, SwabTask};
use swab_agent::experiments::default_plan;
use swab_agent::experiments::tracking::law;
use swab_agent::hal::{secs_to_nanos, PAD_CELLS, PAD_PITCH_M};
use swab_agent::record::messages::*;
use swab_agent::record::{spawn_recorder, tap, RecorderConfig, Recording, RecordingMeta, TOPICS};
use swab_agent::sim::{SimCell, SimConfig};

use crate::common::ident;

fn meta(task: &str, sim: &SimConfig, cell: &SimCell) -> RecordingMeta {
    let [x, y] = sim.site.pad_origin_m;
    RecordingMeta {
        task_id: task.into(),
        attempt: 1,
        plant: "p1".into(),
        cell: "c1".into(),
        site: "s-07".into(),
        bundle_version: None,
        start_unix_ns: 1_700_000_000_000_000_000,
        site_origin_m: [x, y, cell.geometry().surface_z()],
        pad_cell_m: PAD_PITCH_M,
    }
}

/// Records one swab of `motion` on the default simulated cell into `dir/<task>.mcap`.
fn record(dir: &std::path::Path, task: &str, motion: Motion) -> (Recording, SwabOutcome, u64) {
    let sim = SimConfig::default();
    let mut cell = SimCell::new(sim.clone()).unwrap();
    let id = ident();
    let period = secs_to_nanos(sim.control_period_s);
    let mut cfg = SwabConfig::default();
    cfg.centroid_regulation = false;
    let swab = SwabTask::new(
        cfg,
        motion,
        law(id, "sa-klqr").unwrap(),
        id.calibration.clone(),
        *cell.geometry(),
        SafetyConfig::default(),
        period,
    )
    .expect("a valid swab")
    .with_pad_origin(sim.site.pad_origin_m);
    let path = dir.join(format!("{task}.mcap"));
    // The whole swab fits the queue: nothing may drop (the recorder drains it as the swab runs).
    let (tx, rx) = tap(1 << 16);
    let rec = spawn_recorder(&path, &meta(task, &sim, &cell), rx, &RecorderConfig::default()).unwrap();
    let mut swab = swab.with_tap(tx);
    let out = run_to_completion(&mut cell, &mut swab, period, &AtomicBool::new(false), &Default::default())
        .expect("the swab starts");
    drop(swab);
    let summary = rec.finish(Some(&out)).unwrap();
    assert_eq!(summary.dropped, 0);
    let size = std::fs::metadata(&path).unwrap().len();
    (Recording::open(&path).unwrap(), out, size)
}

/// Foxglove's published schema for `name`, from the folder `SWAB_FOXGLOVE_SCHEMAS` names
/// (`bench/foxglove_schemas.sh DIR` writes it from the npm package); `None` when the variable is unset.
fn published(name: &str) -> Option<Value> {
    let dir = std::env::var("SWAB_FOXGLOVE_SCHEMAS").ok()?;
    let file = name.strip_prefix("foxglove.").expect("a foxglove schema");
    let path = format!("{dir}/{file}.json");
    Some(
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}")))
            .expect("Foxglove's schema is JSON"),
    )
}

/// Every property `schema` names is in `value` and `value` has none it does not name, down through
/// objects and arrays: Foxglove's schemas list every field but require none, so the validator alone would
/// accept a message with a misspelt or missing field that Foxglove then shows as absent.
fn same_fields(schema: &Value, value: &Value, path: &str) -> Result<(), String> {
    if let (Some(props), Some(obj)) = (schema.get("properties").and_then(Value::as_object), value.as_object())
    {
        for k in props.keys() {
            if !obj.contains_key(k) {
                return Err(format!("{path}.{k} is missing"));
            }
        }
        for (k, v) in obj {
            let sub = props.get(k).ok_or_else(|| format!("{path}.{k} is not in the schema"))?;
            same_fields(sub, v, &format!("{path}.{k}"))?;
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), value.as_array()) {
        for (i, v) in arr.iter().enumerate() {
            same_fields(items, v, &format!("{path}[{i}]"))?;
        }
    }
    Ok(())
}

/// Turbo (Mikhailov 2019, "Turbo, an improved rainbow colormap for visualization", Google AI blog): the
/// polynomial approximation Foxglove's 3D panel evaluates for its "turbo" colour map, with the same
/// clamping of the fraction to [0, 1] and its shift to [0.01, 1]. Returns sRGB in [0, 1].
fn turbo(frac: f64) -> [f64; 3] {
    let x = frac.clamp(0.0, 1.0) * 0.99 + 0.01;
    let v4 = [1.0, x, x * x, x * x * x];
    let v2 = [v4[2] * v4[2], v4[3] * v4[2]];
    let dot = |k4: [f64; 4], k2: [f64; 2]| {
        (v4[0] * k4[0] + v4[1] * k4[1] + v4[2] * k4[2] + v4[3] * k4[3] + v2[0] * k2[0] + v2[1] * k2[1])
            .clamp(0.0, 1.0)
    };
    [
        dot([0.13572138, 4.6153926, -42.66032258, 132.13108234], [-152.94239396, 59.28637943]),
        dot([0.09140261, 2.19418839, 4.84296658, -14.18503333], [4.27729857, 2.82956604]),
        dot([0.1066733, 12.64194608, -60.58204836, 110.36276771], [-89.90310912, 27.34824973]),
    ]
}

/// The recording's stated pad colour range, mN.
fn stated_range(r: &Recording) -> (f64, f64) {
    let m = r.meta_map().expect("the task metadata");
    let s = &m["pad_range_mn"];
    let (lo, hi) = s.split_once(',').unwrap_or_else(|| panic!("pad_range_mn {s:?}"));
    (lo.parse().unwrap(), hi.parse().unwrap())
}

#[test]
fn a_recorded_swab_validates_against_foxglove_schemas_and_its_pad_renders_with_structure() {
    let dir = tempfile::tempdir().unwrap();
    let (r, out, _) = record(
        dir.path(),
        "fx-0000",
        Motion::Hold { duration_s: 1.0, reference: ForceReference::Constant(8.0) },
    );
    assert!(out.complete(), "fault {:?}", out.fault);

    // Schemas: the file carries the generated one for every channel; Foxglove's own for foxglove.*.
    let mut validated = 0;
    for c in r.channels() {
        let (name, generated) = schema_for(&c.topic).expect("a known topic");
        assert_eq!(c.schema_name, name);
        let carried: Value = serde_json::from_str(&c.schema).expect("the carried schema is JSON");
        assert_eq!(carried, generated, "{}: the file's schema is the type's", c.topic);
        let own = jsonschema::validator_for(&carried).expect("the generated schema compiles");
        let foxglove = name.starts_with("foxglove.").then(|| published(name)).flatten();
        let theirs = foxglove.as_ref().map(|s| jsonschema::validator_for(s).expect("Foxglove's compiles"));
        for (i, m) in r.raw(&c.topic).iter().enumerate() {
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            if let Err(e) = own.validate(&v) {
                panic!("{} message {i} against its own schema: {e}", c.topic);
            }
            if let (Some(schema), Some(theirs)) = (&foxglove, &theirs) {
                if let Err(e) = theirs.validate(&v) {
                    panic!("{} message {i} against Foxglove's {name}: {e}", c.topic);
                }
                same_fields(schema, &v, &c.topic).unwrap_or_else(|e| panic!("message {i}: {e}"));
                validated += 1;
            }
        }
    }
    let s = r.series().unwrap();
    if let Some(grid_schema) = published("foxglove.Grid") {
        assert_eq!(validated, s.tf.len() + s.pad_frames.len(), "every /tf and /pad/grid message was checked");
        // A message Foxglove would misread fails the same checks: a grid whose `type` is a name, not a number.
        let mut bad: Value = serde_json::from_slice(&r.raw(TOPIC_PAD_GRID)[0].data).unwrap();
        bad["fields"][0]["type"] = "uint16".into();
        assert!(!jsonschema::validator_for(&grid_schema).unwrap().is_valid(&bad));
        bad["fields"][0]["type"] = NUMERIC_UINT16.into();
        bad["cellsize"] = bad["cell_size"].take();
        bad.as_object_mut().unwrap().remove("cell_size");
        assert!(same_fields(&grid_schema, &bad, "grid").is_err());
    } else {
        eprintln!("SWAB_FOXGLOVE_SCHEMAS is unset: not validated against Foxglove's published schemas");
    }

    // Render a tracking frame as the 3D panel would: the UINT16 field through turbo over the stated range.
    let (lo, hi) = stated_range(&r);
    let grids: Vec<GridMsg> = r.decode(TOPIC_PAD_GRID).unwrap();
    let frames: Vec<PadFrameMsg> = r.decode(TOPIC_PAD_FRAME).unwrap();
    let i = frames.iter().rposition(|f| f.phase == Phase::Track).expect("a tracking frame");
    let grid = &grids[i];
    // The centroid computed on that frame: the cycle that received it (same time) or, at most one pad
    // period later, the next one in contact.
    let t = grid.timestamp.nanos();
    let centroid = s
        .centroid
        .iter()
        .filter(|c| c.timestamp.nanos() >= t)
        .min_by_key(|c| c.timestamp.nanos() - t)
        .filter(|c| c.timestamp.nanos() - t <= 10_000_000)
        .expect("the centroid of that frame");
    assert_eq!((grid.frame_id.as_str(), grid.column_count), (FRAME_SITE, PAD_CELLS as u32));
    let cells = grid.cells_n().unwrap();
    let frac = |n: f32| (n as f64 * 1e3 - lo) / (hi - lo);
    let image: Vec<[f64; 3]> = cells.iter().flatten().map(|n| turbo(frac(*n))).collect();
    let luminance: Vec<f64> = image.iter().map(|[r, g, b]| 0.2126 * r + 0.7152 * g + 0.0722 * b).collect();
    let mean = luminance.iter().sum::<f64>() / luminance.len() as f64;
    let sd = (luminance.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / luminance.len() as f64).sqrt();
    // Not flat: the 32FC1 image of 0-26 rendered as one white square (sd 0); turbo from its dark floor to a
    // loaded cell spans ~0.5 of luminance, so 0.05 is far above flat and far below a real patch.
    assert!(sd > 0.05, "luminance sd {sd}: the frame renders flat");
    // Not saturated: at most a few cells at the top of the scale (30 against loaded cells of ~10-25).
    let clipped = cells.iter().flatten().filter(|n| frac(**n) >= 1.0).count();
    assert!(clipped <= 3, "{clipped} of 256 cells clipped at the top of the colour range");
    let floor = turbo(0.0);
    let lit: Vec<(usize, usize)> = (0..PAD_CELLS * PAD_CELLS)
        .filter(|k| image[*k].iter().zip(floor).map(|(a, b)| (a - b).abs()).sum::<f64>() > 0.3)
        .map(|k| (k / PAD_CELLS, k % PAD_CELLS))
        .collect();
    // The patch: a 25 mm sponge pressed over ~4 x 4 cells of 6.25 mm, give or take its rim.
    assert!((6..=80).contains(&lit.len()), "{} lit cells", lit.len());
    // Where the centroid says: the lit cells' centre, in the grid's frame (the site frame, cell (r, c) at
    // (c + 0.5, r + 0.5) * cell size), within 1.5 cells of the frame's centroid (the centroid weighs the
    // load, the patch counts the cells: a lopsided patch moves them apart by under a cell).
    let n = lit.len() as f64;
    let cx =
        lit.iter().map(|(_, c)| (*c as f64 + 0.5) * grid.cell_size.x).sum::<f64>() / n + grid.pose.position.x;
    let cy =
        lit.iter().map(|(r, _)| (*r as f64 + 0.5) * grid.cell_size.y).sum::<f64>() / n + grid.pose.position.y;
    let d = ((cx - centroid.x_m).powi(2) + (cy - centroid.y_m).powi(2)).sqrt();
    assert!(
        d < 1.5 * PAD_PITCH_M,
        "patch at ({cx}, {cy}), centroid ({}, {}): {d} m",
        centroid.x_m,
        centroid.y_m
    );

    // The shipped layout: every topic it names is in the recording; the grid is coloured by our field over
    // the stated range.
    let layout_path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/foxglove/swab-layout.json");
    let layout: Value = serde_json::from_str(&std::fs::read_to_string(layout_path).unwrap()).unwrap();
    let mut named = Vec::new();
    for (panel, cfg) in layout["configById"].as_object().unwrap() {
        for p in cfg["paths"].as_array().into_iter().flatten() {
            let v = p["value"].as_str().unwrap();
            named.push((panel.clone(), v.split('.').next().unwrap().to_string()));
        }
        for t in cfg["topics"].as_object().into_iter().flat_map(|o| o.keys()) {
            named.push((panel.clone(), t.clone()));
        }
        if let Some(t) = cfg["topicToRender"].as_str() {
            named.push((panel.clone(), t.to_string()));
        }
    }
    assert!(named.len() >= 8, "{named:?}");
    for (panel, topic) in &named {
        assert!(TOPICS.contains(&topic.as_str()), "{panel} names {topic}, which no recording has");
    }
    let g = &layout["configById"]["3D!swab"]["topics"][TOPIC_PAD_GRID];
    assert_eq!((g["colorField"].as_str(), g["colorMode"].as_str()), (Some(PAD_FIELD), Some("colormap")));
    assert_eq!((g["minValue"].as_f64(), g["maxValue"].as_f64()), (Some(lo), Some(hi)));
    assert_eq!(layout["configById"]["3D!swab"]["followTf"], FRAME_SITE);
}

/// One default swab (the experiments' pulling zigzag over the 10 cm site, ~50 s of tracking) on disk.
#[test]
fn a_whole_swab_recording_stays_under_its_measured_size() {
    let dir = tempfile::tempdir().unwrap();
    let plan = default_plan().unwrap();
    let (r, out, size) = record(dir.path(), "fx-0001", Motion::Zigzag(plan));
    assert!(out.complete(), "fault {:?}", out.fault);
    let s = r.series().unwrap();
    let cycles = out.trace.len();
    println!(
        "recording of a {:.1} s swab: {size} bytes ({:.0} bytes per cycle), {cycles} cycles, {} pad frames",
        out.trace.last().unwrap().t_s,
        size as f64 / cycles as f64,
        s.pad_frames.len()
    );
    assert_eq!(s.force.len(), cycles);
    // The target is 3 MB (issue #18); measured 6.0 MB. This bounds it where it is, so it cannot grow unseen.
    assert!(size <= 6_500_000, "{size} bytes");
}
