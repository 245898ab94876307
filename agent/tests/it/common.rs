//! Setup the agent's test modules share: the default cell's identification, a fleet task and a verified
//! bundle for the executor, an arm that holds still, and bounded polling.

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

/// A 10 N pulling zigzag on site `s1` of plant-a/cell-1, as the coordinator would offer it.
pub fn bench_task(id: &str, round: &str) -> swab_common::proto::TaskAssignment {
    use swab_common::proto::{self, Site, PROTO_VERSION};
    proto::TaskAssignment {
        proto: PROTO_VERSION,
        task_id: id.into(),
        attempt: 0,
        idempotency_key: proto::idempotency_key(id, 0),
        round_id: round.into(),
        plant: "plant-a".into(),
        cell: "cell-1".into(),
        site: Site { id: "s1".into(), zone: 1, location: "bench".into(), area_cm2: 100.0 },
        plan: swab_common::plan::ZigzagSpec::pulling(),
        target_force_n: 10.0,
        tool_type: "sponge-std".into(),
        min_bundle_version: None,
        offer_deadline_ms: None,
    }
}

/// `models` signed by `key` as bundle `version` (valid for an hour) and verified as a cell verifies it.
pub fn verified_bundle(
    models: &swab_common::models::CellModelSet,
    version: u64,
    key: &ed25519_dalek::SigningKey,
) -> swab_common::bundle::VerifiedBundle<swab_common::models::CellModelSet> {
    use swab_common::bundle::{BundleSpec, SignedBundle};
    let now = (swab_agent::fleet::now_ms() / 1000) as i64;
    let spec = BundleSpec {
        tool_type: "sponge-std".into(),
        version,
        created_unix_s: now - 10,
        expires_unix_s: now + 3600,
    };
    SignedBundle::create(models, &spec, key)
        .expect("the model set signs")
        .verify(&key.verifying_key(), None, "sponge-std", now)
        .expect("the bundle verifies")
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
