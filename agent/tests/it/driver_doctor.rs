//! The doctor against the three simulators (RTDE on 127.0.0.1, FSR and pad on ptys).

use std::path::{Path, PathBuf};
use std::time::Duration;
use swab_host::settings::BinarySettings;

use swab_agent::drivers::calibration::{ForceCalibration, PadCalibration};
use swab_agent::drivers::doctor::{probe, DoctorConfig, DoctorOverrides, DoctorSetupError, Probe};
use swab_agent::drivers::rtde::{RtdeConfig, RtdeSimConfig, RtdeSimServer};
use swab_agent::drivers::serial::{FsrSimulator, Injection, PadSimulator, SerialConfig};
use swab_agent::drivers::DriverError;
use swab_agent::hal::{RobotMode, SafetyMode};
use swab_agent::settings::Settings;
use swab_host::settings::SettingsError;

use crate::common::StillArm;

fn lenient(mut c: SerialConfig) -> SerialConfig {
    // The doctor's rates are not asserted here (a loaded CI machine); staleness is made lenient too.
    c.stale_after = Duration::from_millis(500);
    c
}

#[test]
fn doctor_reports_modes_rates_counters_and_calibration() {
    let rtde = RtdeSimServer::spawn(StillArm(SafetyMode::ProtectiveStop), RtdeSimConfig::default()).unwrap();
    let fsr = FsrSimulator::spawn(Duration::from_millis(1), |_| 2048).unwrap();
    let pad = PadSimulator::spawn(Duration::from_millis(10), |_, cells| cells[5][6] = 900).unwrap();
    let mut cfg = DoctorConfig::default();
    let mut arm_cfg = RtdeConfig::new(rtde.addr());
    arm_cfg.stale_after = Duration::from_millis(500);
    cfg.arm = Some(arm_cfg);
    cfg.force = Some(lenient(SerialConfig::fsr(fsr.path())));
    cfg.pad = Some(lenient(SerialConfig::pad(pad.path())));
    cfg.force_calibration = Some(ForceCalibration::new(&[(0.0, 0.0), (4095.0, 10.0)]).unwrap());
    cfg.observe = Duration::from_millis(600);
    // Damage two FSR frames during the probe window (after the 200 ms warm-up).
    let report = std::thread::scope(|scope| {
        scope.spawn(|| {
            std::thread::sleep(Duration::from_millis(350));
            fsr.inject(Injection::Corrupt);
            fsr.inject(Injection::Corrupt);
        });
        probe(&cfg)
    });
    let text = report.to_string();
    println!("{text}");

    let Probe::Seen(arm) = &report.arm else { panic!("arm not seen: {text}") };
    assert_eq!(arm.robot_mode, Some(RobotMode::Running));
    assert_eq!(arm.safety_mode, Some(SafetyMode::ProtectiveStop));
    assert_eq!(arm.controller.map(|v| v.major), Some(5));
    assert!(arm.rate_hz > 0.0);
    let Probe::Seen(f) = &report.force else { panic!("fsr not seen: {text}") };
    assert!(f.stats.frames_ok > 0);
    assert_eq!(f.stats.corrupt, 2, "{text}");
    assert!(f.last_value.contains("ADC 2048") && f.last_value.contains("5.00 N"), "{}", f.last_value);
    let Probe::Seen(p) = &report.pad else { panic!("pad not seen: {text}") };
    assert!(p.stats.frames_ok > 0);
    assert!(p.last_value.contains("peak 900") && p.last_value.contains("1/256"), "{}", p.last_value);

    let problems = report.problems();
    assert!(problems.iter().any(|p| p.contains("ProtectiveStop")), "{problems:?}");
    assert!(
        problems.iter().any(|p| p.contains("fsr: 4 frames lost or damaged")),
        "2 corrupt + 2 sequence gaps: {problems:?}"
    );
    assert!(problems.iter().any(|p| p.contains("pad: no calibration")), "{problems:?}");
    assert!(text.contains("robot mode Running, safety ProtectiveStop"), "{text}");
    assert!(text.contains("calibration: 2-point table"), "{text}");
    assert!(text.contains("verdict:"), "{text}");
}

#[test]
fn doctor_names_what_it_could_not_reach() {
    let port = swab_test_support::free_port();
    let mut cfg = DoctorConfig::default();
    cfg.arm = Some(RtdeConfig::new(format!("127.0.0.1:{port}").parse().unwrap()));
    cfg.force = Some(SerialConfig::fsr("/nonexistent/ttyFSR"));
    cfg.pad_calibration = Some(PadCalibration::uniform(0.01, 20.0).unwrap());
    cfg.observe = Duration::from_millis(50);
    let report = probe(&cfg);
    assert!(matches!(report.arm, Probe::Failed(DriverError::Io { .. })));
    assert!(matches!(report.force, Probe::Failed(DriverError::Serial { .. })));
    assert_eq!(report.pad, Probe::NotConfigured);
    let text = report.to_string();
    assert!(text.contains("/nonexistent/ttyFSR"), "{text}");
    assert!(text.contains("pad:  not configured"), "{text}");
    assert_eq!(report.problems().len(), 2, "{text}");
}

/// An agent settings file naming the simulators and calibration files, plus the key `run` would need.
fn settings_file(dir: &Path, rtde: &str, fsr: &str, pad: &str, fsr_cal: &Path) -> PathBuf {
    let key = dir.join("bundle.pub");
    let signer = ed25519_dalek::SigningKey::from_bytes(&[7; 32]);
    std::fs::write(&key, swab_common::bundle::verifying_key_file_text(&signer.verifying_key())).unwrap();
    let identity = dir.join("cell.key");
    let cell_key = ed25519_dalek::SigningKey::from_bytes(&[8; 32]);
    std::fs::write(&identity, swab_common::bundle::signing_key_file_text(&cell_key)).unwrap();
    let text = format!(
        "[agent]\nplant = \"p1\"\ncell = \"c1\"\ntool_type = \"sponge-std\"\npinned_key = {key:?}\nidentity_key = {identity:?}\n\n\
         [hardware]\nmode = \"rtde\"\nrtde_address = \"{rtde}\"\nfsr_device = {fsr:?}\npad_device = {pad:?}\n\
         serial_baud = 460800\nfsr_calibration = {fsr_cal:?}\n"
    );
    let file = dir.join("swab-agent.toml");
    std::fs::write(&file, text).unwrap();
    file
}

fn doctor_cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_swab-agent"))
        .arg("doctor")
        .args(args)
        // Only the file speaks: no SWAB__* variable of the test's environment.
        .env_clear()
        .output()
        .expect("swab-agent runs")
}

#[test]
fn doctor_cli_probes_what_the_agents_settings_name_and_shows_the_calibration_file() {
    let rtde = RtdeSimServer::spawn(StillArm(SafetyMode::Normal), RtdeSimConfig::default()).unwrap();
    let fsr = FsrSimulator::spawn(Duration::from_millis(1), |_| 1000).unwrap();
    let pad = PadSimulator::spawn(Duration::from_millis(10), |_, cells| cells[2][3] = 700).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("fsr-sponge-3.csv");
    std::fs::write(&cal, "adc,newtons\n0,0\n1000,2.5\n2000,6\n4095,20\n").unwrap();
    let file = settings_file(dir.path(), &rtde.addr().to_string(), fsr.path(), pad.path(), &cal);
    let out = doctor_cli(&["--config", file.to_str().unwrap(), "--seconds", "0.4"]);
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // The devices of the file were probed: the arm's modes, the FSR's count through the file's table.
    assert!(stdout.contains("robot mode Running, safety Normal"), "{stdout}");
    assert!(stdout.contains("ADC 1000 = 2.50 N"), "{stdout}");
    assert!(stdout.contains("peak 700 counts, 1/256 cells loaded"), "{stdout}");
    // The calibration in use: file, points, range.
    let line = format!("calibration: {}: 4-point table, ADC 0..4095 -> 0.00..20.00 N", cal.display());
    assert!(stdout.contains(&line), "{line}\n{stdout}");
    assert!(stdout.contains("pad: no calibration configured"), "{stdout}");
    // The one FSR rule: the curve `run` would swab with, and the setting and file it came from.
    let rule = stdout.lines().next().unwrap_or_default();
    let curve = format!("FSR curve in use: {} (4-point table, ADC 0..4095 -> 0.00..20.00 N", cal.display());
    let source = format!("hardware.fsr_calibration from file {}", file.display());
    assert!(rule.starts_with(&curve) && rule.contains(&source), "{curve}\n{source}\n{stdout}");

    // A flag overrides its setting: another table, and the pad's calibration from the command line.
    let other = dir.path().join("fsr-bench.csv");
    std::fs::write(&other, "adc,newtons\n0,0\n4095,10\n").unwrap();
    let pad_cal = dir.path().join("pad.json");
    let p = PadCalibration::uniform(0.01, 20.0).unwrap();
    std::fs::write(&pad_cal, serde_json::to_string(&p).unwrap()).unwrap();
    let out = doctor_cli(&[
        "--config",
        file.to_str().unwrap(),
        "--seconds",
        "0.3",
        "--fsr-calibration",
        other.to_str().unwrap(),
        "--pad-calibration",
        pad_cal.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("ADC 1000 = 2.44 N"), "1000 * 10 / 4095 N: {stdout}");
    let rule = format!("FSR curve in use: {} (--fsr-calibration, for this probe only", other.display());
    assert!(stdout.starts_with(&rule), "{rule}\n{stdout}");
    assert!(stdout.contains(&format!("calibration: {}: 2-point table", other.display())), "{stdout}");
    assert!(stdout.contains(&format!("calibration: {}: {}", pad_cal.display(), p.describe())), "{stdout}");
}

#[test]
fn doctor_refuses_a_bad_calibration_file_naming_the_file_and_the_fault() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("fsr-sponge-3.csv");
    // The force falls between the second and the third point.
    std::fs::write(&cal, "adc,newtons\n0,0\n1000,2.5\n2000,1.0\n").unwrap();
    let file = settings_file(dir.path(), "127.0.0.1:9", "/dev/null", "/dev/null", &cal);

    // In the library: the setting, the file and the point.
    let settings = Settings::load_from(Some(&file), Vec::new()).unwrap();
    let e = swab_agent::settings::doctor_config(
        Some(&settings),
        &DoctorOverrides::default(),
        Duration::from_millis(10),
    )
    .unwrap_err();
    let DoctorSetupError::Settings(SettingsError::BadValue { key, detail, .. }) = &e else { panic!("{e:?}") };
    assert_eq!(key, "hardware.fsr_calibration");
    assert!(detail.contains(&cal.display().to_string()), "{e}");
    assert!(detail.contains("force decreases as the count rises (at point 2)"), "{e}");
    // A bad file given by flag: the flag, the file and what is wrong.
    let pad_bad = dir.path().join("pad.json");
    std::fs::write(&pad_bad, "{\"gain\": [[1.0]], \"offset\": [[0.0]]}").unwrap();
    let o = DoctorOverrides { pad_calibration: Some(pad_bad.clone()), ..DoctorOverrides::default() };
    let e = swab_agent::settings::doctor_config(None, &o, Duration::from_millis(10)).unwrap_err();
    assert!(
        matches!(&e, DoctorSetupError::Calibration { flag: "--pad-calibration", source: DriverError::BadCalibrationFile { path, .. } }
            if path == &pad_bad.display().to_string()),
        "{e:?}"
    );
    assert!(e.to_string().contains("16x16"), "{e}");
    // Nothing configured and no flag: said so.
    let e = swab_agent::settings::doctor_config(None, &DoctorOverrides::default(), Duration::from_millis(10))
        .unwrap_err();
    assert_eq!(e, DoctorSetupError::NothingToProbe);

    // On the command line: refused before probing anything, with the same facts.
    let out = doctor_cli(&["--config", file.to_str().unwrap(), "--seconds", "0.1"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(out.stdout.is_empty(), "nothing probed: {}", String::from_utf8_lossy(&out.stdout));
    for needle in ["hardware.fsr_calibration", cal.to_str().unwrap(), "force decreases as the count rises"] {
        assert!(stderr.contains(needle), "{needle:?} not in: {stderr}");
    }
}
