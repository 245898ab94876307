//! Identification on a cell through its drivers ([`DriverBench`]): an abort during a run in contact
//! retracts the tool through the safety envelope (straight up, no protective stop) and ends the run with
//! the fault named. Against [`EmulatedCell`], on the wall clock: the test holds the wall-clock guard, and
//! the staleness limits are widened as in `loop_over_drivers` (its module doc: the shared VM's pty gaps).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use swab_agent::cell::safety::{Fault, SafetyConfig};
use swab_agent::drivers::rig::{EmulatedCell, EmulatedCellConfig};
use swab_agent::identify::{embedded_calibration, excite_on, DriverBench, IdentifyConfig, IdentifyError};
use swab_agent::sim::SimConfig;
use swab_test_support::wall_clock_guard;

#[test]
fn an_abort_in_contact_retracts_through_the_envelope_and_names_the_fault() {
    let _wall = wall_clock_guard();
    let sim = SimConfig::default();
    let rig = EmulatedCell::spawn(EmulatedCellConfig::new(sim.clone())).expect("the emulated cell");
    let (calibration, _) = embedded_calibration(&sim).expect("characterised");
    let mut safety = SafetyConfig::default();
    safety.max_arm_staleness_cycles = 100;
    safety.max_fsr_staleness_cycles = 100;
    safety.max_pad_staleness_cycles = 100;
    let period = sim.control_period_s;
    let hw = rig.hardware_config().with_backstops_above(&safety, period);
    let abort = Arc::new(AtomicBool::new(false));
    let o = sim.site.pad_origin_m;
    let mut bench = DriverBench::new(
        hw,
        *rig.geometry(),
        [o[0] + 0.05, o[1] + 0.05],
        period,
        safety.clone(),
        abort.clone(),
    )
    .expect("bench")
    .with_names("p", "c");
    let mut cfg = IdentifyConfig::default();
    cfg.press_s = 2.0;
    cfg.excitation_s = 30.0;

    // The operator presses Ctrl-C once the sponge is pressed well into the pad (above 3 N of true force).
    let (contact_z, stopped_at) = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            let deadline = Instant::now() + Duration::from_secs(60);
            loop {
                let t = rig.truth().filter(|t| t.truth.contact_force_n > 3.0);
                if let Some(t) = t {
                    abort.store(true, Ordering::Relaxed);
                    return Some(t.truth.tcp.position.z);
                }
                if Instant::now() > deadline {
                    return None;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        let r = excite_on(&mut bench, &calibration, 6.0, 0.5, &cfg, 1);
        (watcher.join().unwrap(), r)
    });
    let contact_z = contact_z.expect("the sponge reached 3 N within 60 s");
    match stopped_at {
        Err(IdentifyError::Run { force_n, fault: Fault::Aborted, .. }) => assert_eq!(force_n, 6.0),
        other => panic!("expected the run to end Aborted, got {:?}", other.map(|r| r.f.len())),
    }
    // Retracted: off the surface, lifted by the envelope's retract distance (5 cm) within 1 cm (the arm's
    // tracking lag at the end of the ramp). A protective stop instead of the retract would have left the
    // tool at the contact height. (Once the run's RTDE client has gone, the script's watchdog stops the
    // program, as on a controller: the safety mode afterwards says nothing about the retract.)
    std::thread::sleep(Duration::from_millis(300));
    let t = rig.truth().expect("the plant runs");
    assert!(t.truth.contact_force_n < 0.05, "still in contact: {} N", t.truth.contact_force_n);
    let lift = t.truth.tcp.position.z - contact_z;
    assert!((lift - safety.retract_distance_m).abs() < 0.01, "lifted {lift} m");
}
