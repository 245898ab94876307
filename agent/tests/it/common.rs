//! Setup the agent's test modules share: the default cell's identification, an arm that holds still, and
//! bounded polling.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use swab_agent::hal::{Arm, ArmError, ArmState, Pose, RobotMode, SafetyMode};
use swab_agent::identify::{identify, Identified, IdentifyConfig};
use swab_agent::sim::SimConfig;

/// The default cell's identification, computed once for the whole binary (a reduced one saturates the
/// 8 N hold).
pub fn ident() -> &'static Identified {
    static ID: OnceLock<Identified> = OnceLock::new();
    ID.get_or_init(|| {
        identify(&SimConfig::default(), &IdentifyConfig::default())
            .expect("identification on the default cell")
    })
}

/// An arm that holds still at a fixed pose; it only latches stops.
pub struct StillArm(pub SafetyMode);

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

/// Polls `f` every half millisecond until it returns Some, or panics after `secs` seconds.
pub fn wait_for<T>(secs: u64, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_micros(500));
    }
}
