//! The doctor against the three simulators (RTDE on 127.0.0.1, FSR and pad on ptys).

use std::time::Duration;

use nalgebra::{UnitQuaternion, Vector3};
use swab_agent::drivers::calibration::{ForceCalibration, PadCalibration};
use swab_agent::drivers::doctor::{probe, DoctorConfig, Probe};
use swab_agent::drivers::rtde::{RtdeConfig, RtdeSimConfig, RtdeSimServer};
use swab_agent::drivers::serial::{FsrSimulator, Injection, PadSimulator, SerialConfig};
use swab_agent::drivers::DriverError;
use swab_agent::hal::{Arm, ArmError, ArmState, Pose, RobotMode, SafetyMode};

/// An arm that holds still; it only latches stops.
struct StillArm(SafetyMode);

impl Arm for StillArm {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        Ok(ArmState {
            stamp: 0,
            tcp: Pose::new(Vector3::new(0.4, 0.0, 0.3), UnitQuaternion::identity()),
            joints: [0.0; 6],
            robot_mode: RobotMode::Running,
            safety_mode: self.0,
        })
    }
    fn servo(&mut self, _: &Pose) -> Result<(), ArmError> {
        Ok(())
    }
    fn protective_stop(&mut self) -> Result<(), ArmError> {
        self.0 = SafetyMode::ProtectiveStop;
        Ok(())
    }
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        self.0 = SafetyMode::Normal;
        Ok(())
    }
}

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
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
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
