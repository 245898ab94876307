//! The RTDE client against the loopback controller simulator, over a real 127.0.0.1 socket.
//! Every wait is bounded by a generous deadline; assertions are on values, counters and orderings.

use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use swab_agent::drivers::rtde::{RtdeArm, RtdeConfig, RtdeSimConfig, RtdeSimServer};
use swab_agent::hal::WallClock;
use swab_agent::hal::{Arm, ArmError, ArmState, Pose, RobotMode, SafetyMode};

use crate::common::wait_for;

/// A kinematic arm: the TCP tracks the last servo target with a first-order lag (tau = 20 ms) on wall
/// time; protective stops latch until `clear_stop`.
struct KinematicArm {
    origin: Instant,
    last: Instant,
    pose: Pose,
    target: Pose,
    safety: SafetyMode,
    servo_calls: u64,
}

impl KinematicArm {
    fn new(start: Pose) -> Self {
        let now = Instant::now();
        Self {
            origin: now,
            last: now,
            pose: start,
            target: start,
            safety: SafetyMode::Normal,
            servo_calls: 0,
        }
    }
}

impl Arm for KinematicArm {
    fn read_state(&mut self) -> Result<ArmState, ArmError> {
        let now = Instant::now();
        let dt = now.duration_since(self.last).as_secs_f64();
        self.last = now;
        if self.safety.allows_motion() {
            let a = (dt / 0.020).min(1.0);
            self.pose.position += (self.target.position - self.pose.position) * a;
            self.pose.orientation = self.pose.orientation.slerp(&self.target.orientation, a);
        }
        Ok(ArmState {
            stamp: now.duration_since(self.origin).as_nanos() as u64,
            tcp: self.pose,
            joints: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
            robot_mode: RobotMode::Running,
            safety_mode: self.safety,
        })
    }
    fn servo(&mut self, target: &Pose) -> Result<(), ArmError> {
        if !self.safety.allows_motion() {
            return Err(ArmError::Stopped);
        }
        self.servo_calls += 1;
        self.target = *target;
        Ok(())
    }
    fn protective_stop(&mut self) -> Result<(), ArmError> {
        self.safety = SafetyMode::ProtectiveStop;
        Ok(())
    }
    fn clear_stop(&mut self) -> Result<(), ArmError> {
        self.safety = SafetyMode::Normal;
        Ok(())
    }
}

fn home() -> Pose {
    Pose::new(Vector3::new(0.40, -0.10, 0.30), UnitQuaternion::from_euler_angles(3.1, 0.05, 0.0))
}

fn sim(window_ms: u64) -> RtdeSimServer<KinematicArm> {
    let mut cfg = RtdeSimConfig::default();
    cfg.watchdog_window = Duration::from_millis(window_ms);
    RtdeSimServer::spawn(KinematicArm::new(home()), cfg).expect("bind the loopback simulator")
}

fn client(server: &RtdeSimServer<KinematicArm>) -> RtdeArm {
    let mut cfg = RtdeConfig::new(server.addr());
    // Generous staleness for a loaded 2-core CI machine; the stall test below shortens it.
    cfg.stale_after = Duration::from_millis(200);
    RtdeArm::connect(cfg, WallClock::default()).expect("handshake with the simulator")
}

#[test]
fn handshake_reports_controller_version_and_streams_state() {
    let server = sim(1000);
    let mut arm = client(&server);
    let v = arm.controller_version().expect("version from the handshake");
    assert_eq!((v.major, v.minor), (5, 15));
    let s = wait_for(5, "a first state", || arm.read_state().ok());
    // The pose went through the rotation-vector encoding both ways: equal to rounding (1e-9 m / rad).
    assert!((s.tcp.position - home().position).norm() < 1e-9);
    assert!(s.tcp.orientation.angle_to(&home().orientation) < 1e-9);
    assert_eq!(s.robot_mode, RobotMode::Running);
    assert_eq!(s.safety_mode, SafetyMode::Normal);
    // Stamps are monotonic over many packages.
    let mut last = s.stamp;
    let first_count = arm.stats().packages;
    wait_for(5, "50 more packages", || (arm.stats().packages >= first_count + 50).then_some(()));
    for _ in 0..20 {
        let s = arm.read_state().expect("fresh state");
        assert!(s.stamp >= last, "stamp went back: {} < {last}", s.stamp);
        last = s.stamp;
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(arm.stats().bad_packages, 0);
}

#[test]
fn servo_target_in_pose_out() {
    let server = sim(1000);
    let mut arm = client(&server);
    wait_for(5, "a first state", || arm.read_state().ok());
    let target =
        Pose::new(Vector3::new(0.45, -0.05, 0.25), UnitQuaternion::from_euler_angles(3.1, 0.05, 0.0))
            .with_roll_increment(&Vector3::y_axis(), 0.1);
    // Stream the target as the loop would; the kinematic arm converges with tau = 20 ms.
    let reached = wait_for(5, "the TCP to reach the target", || {
        arm.servo(&target).ok()?;
        let s = arm.read_state().ok()?;
        let close = (s.tcp.position - target.position).norm() < 1e-4
            && s.tcp.orientation.angle_to(&target.orientation) < 1e-4;
        std::thread::sleep(Duration::from_millis(2));
        close.then_some(s)
    });
    assert!((reached.tcp.position - target.position).norm() < 1e-4);
    assert!(server.with_arm(|a| a.servo_calls) > 0);
    let snap = arm.snapshot().unwrap();
    assert!(snap.script_applied > 0, "the script echoes the applied counter");
    assert!(arm.stats().servo_packages >= server.stats().inputs_applied);
    // Non-finite targets never leave the driver.
    let mut bad = target;
    bad.position.x = f64::NAN;
    assert_eq!(arm.servo(&bad), Err(ArmError::Rejected));
}

#[test]
fn dropped_connection_reconnects_and_resumes() {
    let server = sim(5000);
    let mut arm = client(&server);
    wait_for(5, "a first state", || arm.read_state().ok());
    assert_eq!(server.stats().clients, 1);
    server.drop_client();
    // The driver notices the loss (Disconnected or a stale Timeout), then comes back on a new connection.
    wait_for(5, "the loss to be seen", || arm.read_state().err());
    let s = wait_for(5, "a state on the second connection", || {
        let s = arm.read_state().ok()?;
        (arm.snapshot()?.connection >= 2).then_some(s)
    });
    assert_eq!(s.safety_mode, SafetyMode::Normal);
    assert!(arm.stats().connections >= 2);
    assert!(server.stats().clients >= 2);
    wait_for(5, "servo accepted after reconnection", || arm.servo(&home()).ok());
}

#[test]
fn stalled_stream_is_visible_as_timeout_and_frozen_stamps() {
    let server = sim(5000);
    let mut cfg = RtdeConfig::new(server.addr());
    cfg.stale_after = Duration::from_millis(30);
    cfg.reconnect_after_silence = Duration::from_secs(30);
    let mut arm = RtdeArm::connect(cfg, WallClock::default()).unwrap();
    wait_for(5, "a first state", || arm.read_state().ok());
    server.set_stalled(true);
    let err = wait_for(5, "the stall to be reported", || arm.read_state().err());
    assert_eq!(err, ArmError::Timeout);
    // The last snapshot's stamp no longer advances while stalled.
    let frozen = arm.snapshot().unwrap().state.stamp;
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(arm.snapshot().unwrap().state.stamp, frozen);
    assert_eq!(arm.read_state(), Err(ArmError::Timeout));
    server.set_stalled(false);
    let s = wait_for(5, "the stream to resume", || arm.read_state().ok());
    assert!(s.stamp > frozen);
    assert_eq!(arm.stats().connections, 1, "a stall shorter than reconnect_after_silence keeps the link");
}

#[test]
fn protective_stop_is_reported_as_safety_mode_and_latches() {
    let server = sim(5000);
    let mut arm = client(&server);
    wait_for(5, "a first state", || arm.read_state().ok());
    wait_for(5, "a servo accepted", || arm.servo(&home()).ok());
    arm.protective_stop().expect("stop request sent");
    let s = wait_for(5, "the stop to be reported", || {
        arm.read_state().ok().filter(|s| s.safety_mode == SafetyMode::ProtectiveStop)
    });
    assert!(!s.safety_mode.allows_motion());
    assert_eq!(server.stats().stops_requested, 1);
    assert_eq!(arm.servo(&home()), Err(ArmError::Stopped));
    // The operator has not cleared it yet: the driver refuses to clear its latch.
    assert_eq!(arm.clear_stop(), Err(ArmError::Stopped));
    server.with_arm(|a| a.clear_stop()).unwrap();
    wait_for(5, "the driver to release its latch", || arm.clear_stop().ok());
    wait_for(5, "servo accepted again", || arm.servo(&home()).ok());
}

#[test]
fn dead_agent_trips_the_watchdog_into_a_protective_stop() {
    let server = sim(100);
    let mut arm = client(&server);
    wait_for(5, "a first state", || arm.read_state().ok());
    // A few updates arm the watchdog, then the agent goes silent.
    wait_for(5, "a servo accepted", || arm.servo(&home()).ok());
    let s = wait_for(5, "the watchdog to trip", || {
        arm.read_state().ok().filter(|s| s.safety_mode == SafetyMode::ProtectiveStop)
    });
    assert_eq!(s.safety_mode, SafetyMode::ProtectiveStop);
    assert_eq!(server.stats().watchdog_trips, 1);
    assert_eq!(arm.servo(&home()), Err(ArmError::Stopped));
    assert_eq!(arm.snapshot().unwrap().runtime_state, 1, "the program is stopped");
}

#[test]
fn connecting_to_a_closed_port_fails_with_a_typed_error() {
    // Bind then drop a listener to get a loopback port nobody serves.
    let port = swab_test_support::free_port();
    let cfg = RtdeConfig::new(format!("127.0.0.1:{port}").parse().unwrap());
    let err = RtdeArm::connect(cfg, WallClock::default()).err().expect("no server");
    assert!(matches!(err, swab_agent::drivers::DriverError::Io { .. }), "{err:?}");
}

/// A scripted controller that answers the handshake with `reply(type) -> payload` and then closes.
fn scripted_controller(reply: fn(u8) -> Vec<u8>) -> std::net::SocketAddr {
    use std::io::{Read, Write};
    use swab_agent::drivers::rtde::proto;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let Ok((mut s, _)) = listener.accept() else { return };
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut out = Vec::new();
        loop {
            let mut head = [0u8; 3];
            if s.read_exact(&mut head).is_err() {
                return;
            }
            let size = u16::from_be_bytes([head[0], head[1]]) as usize;
            let mut body = vec![0u8; size.saturating_sub(3)];
            if s.read_exact(&mut body).is_err() {
                return;
            }
            let payload = reply(head[2]);
            proto::encode_package(&mut out, head[2], |b| b.extend_from_slice(&payload));
            if s.write_all(&out).is_err() {
                return;
            }
        }
    });
    addr
}

#[test]
fn refused_protocol_version_is_a_typed_error() {
    let addr = scripted_controller(|kind| if kind == b'V' { vec![0] } else { vec![] });
    let err = RtdeArm::connect(RtdeConfig::new(addr), WallClock::default()).err().unwrap();
    assert_eq!(err, swab_agent::drivers::DriverError::VersionRefused { version: 2 });
}

#[test]
fn missing_output_variable_is_named() {
    let addr = scripted_controller(|kind| match kind {
        b'V' => vec![1],
        b'v' => [5u32, 4, 0, 0].iter().flat_map(|x| x.to_be_bytes()).collect(),
        // An older controller without safety_status (index 4).
        b'O' => [&[1u8][..], b"DOUBLE,VECTOR6D,VECTOR6D,INT32,NOT_FOUND,UINT32,INT32,INT32"].concat(),
        _ => vec![],
    });
    let err = RtdeArm::connect(RtdeConfig::new(addr), WallClock::default()).err().unwrap();
    assert_eq!(
        err,
        swab_agent::drivers::DriverError::VariableNotFound { index: 4, name: "safety_status".into() }
    );
}

#[test]
fn input_registers_held_by_another_client_are_named() {
    let addr = scripted_controller(|kind| match kind {
        b'V' => vec![1],
        b'v' => [5u32, 15, 0, 0].iter().flat_map(|x| x.to_be_bytes()).collect(),
        b'O' => [&[1u8][..], b"DOUBLE,VECTOR6D,VECTOR6D,INT32,INT32,UINT32,INT32,INT32"].concat(),
        b'I' => [&[0u8][..], b"IN_USE,INT32,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE"].concat(),
        _ => vec![],
    });
    let err = RtdeArm::connect(RtdeConfig::new(addr), WallClock::default()).err().unwrap();
    assert_eq!(
        err,
        swab_agent::drivers::DriverError::InputInUse { index: 0, name: "input_int_register_24".into() }
    );
}

#[test]
fn controller_restart_is_survived_with_back_off() {
    let server = sim(5000);
    let port = server.addr().port();
    let mut cfg = RtdeConfig::new(server.addr());
    cfg.stale_after = Duration::from_millis(200);
    cfg.backoff_initial = Duration::from_millis(10);
    cfg.backoff_max = Duration::from_millis(80);
    let mut arm = RtdeArm::connect(cfg, WallClock::default()).unwrap();
    wait_for(5, "a first state", || arm.read_state().ok());
    drop(server); // the controller goes away entirely
    assert_eq!(wait_for(5, "the loss", || arm.read_state().err()), ArmError::Disconnected);
    wait_for(5, "failed reconnection attempts", || (arm.stats().failed_connects >= 2).then_some(()));
    assert!(arm.last_error().is_some());
    // The controller comes back on the same port: the driver finds it again.
    let mut cfg = RtdeSimConfig::default();
    cfg.port = port;
    let _server = RtdeSimServer::spawn(KinematicArm::new(home()), cfg).expect("rebind the same port");
    wait_for(5, "a state from the restarted controller", || arm.read_state().ok());
    assert_eq!(arm.stats().connections, 2);
    assert_eq!(arm.controller_version().map(|v| v.major), Some(5));
}
