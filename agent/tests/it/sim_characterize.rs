//! The paper's embedded-FSR test: under-registration at low force, over-registration near full
//! compression, the bare sensor on the expected curve; the files the CLI writes.

use swab_agent::sim::characterize::{characterize, summarize, write_characterization, CharacterizeOptions};
use swab_agent::sim::{FsrElectrical, SimConfig, SimError};

#[test]
fn embedded_sensor_under_then_over_registers() {
    let cfg = SimConfig::default();
    let rows = characterize(&cfg, &CharacterizeOptions::default()).unwrap();
    assert_eq!(rows.len(), 2501, "250 s at 10 Hz, both ends");
    assert_eq!(rows.last().unwrap().force_n, 25.0);
    let s = summarize(&rows);
    // tau(rho) = 0.55 at no compression: at 1-5 N the embedded sensor reads hundreds of counts low.
    assert!(s.low_force_bias_counts < -150.0, "low-force bias {}", s.low_force_bias_counts);
    // rho ~ 0.77-0.79 above 20 N: tau ~ 1.3, +100..+200 counts.
    assert!(s.high_force_bias_counts > 80.0, "high-force bias {}", s.high_force_bias_counts);
    // tau = 1 at rho = sqrt(0.45/1.25) = 0.6, reached at F = k c_max rho/(1 - rho) = 6.56 * 1.5 ~ 9.8 N for
    // the pre-moistened sponge (k = 500 (1 - 0.45 * 0.25)); the windowed estimate lands within 2 N.
    let x = s.crossover_force_n.expect("over-registers at some force");
    assert!((x - 9.8).abs() < 2.0, "crossover at {x} N");
    // The bare sensor follows the expected curve within noise plus creep (2%/decade: < 2.5% of counts).
    for r in rows.iter().filter(|r| r.force_n > 1.0) {
        let rel = (r.bare_adc as f64 - r.expected_adc) / r.expected_adc;
        assert!(rel.abs() < 0.025, "bare {} vs expected {} at {} N", r.bare_adc, r.expected_adc, r.force_n);
    }
    // The calibration curve maps the bare readings back to the applied force within 6% (noise + creep,
    // amplified by the curve's flattening at high force).
    let e = FsrElectrical::from_config(&cfg.fsr);
    for r in rows.iter().filter(|r| r.force_n > 2.0).step_by(50) {
        let f = e.adc_to_newtons(r.bare_adc).unwrap();
        assert!((f - r.force_n).abs() / r.force_n < 0.06, "calibrated {f} N vs applied {} N", r.force_n);
    }
}

#[test]
fn characterization_writes_csv_svg_and_summary() {
    let dir = std::env::temp_dir().join(format!("swab-sim-characterize-{}", std::process::id()));
    let (files, summary) =
        write_characterization(&SimConfig::default(), &CharacterizeOptions::default(), &dir).unwrap();
    let csv = std::fs::read_to_string(&files.csv).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap(), "time_s,force_n,expected_adc,bare_adc,embedded_adc,compression_ratio");
    assert_eq!(lines.count(), 2501);
    let svg = std::fs::read_to_string(&files.svg).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"), "an SVG with line series");
    assert!(svg.contains("actual, embedded in sponge"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files.summary).unwrap()).unwrap();
    assert_eq!(json["low_force_bias_counts"].as_f64().unwrap(), summary.low_force_bias_counts);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_options_are_refused() {
    let mut o = CharacterizeOptions::default();
    o.duration_s = f64::NAN;
    assert!(matches!(
        characterize(&SimConfig::default(), &o),
        Err(SimError::BadCharacterization { field: "duration_s", .. })
    ));
}
