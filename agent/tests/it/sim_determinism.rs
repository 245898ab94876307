//! Same seed, same run, bit for bit; a different seed, a different run. And the hot path does not allocate.

use swab_agent::sim::script::{drive, ZigzagScript};
use swab_agent::sim::{FaultEvent, FaultKind, SimCell, SimConfig};
use swab_test_support::allocations;

fn scenario(seed: u64) -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.seed = seed;
    cfg.faults = vec![
        FaultEvent::new(3.0, FaultKind::LatencyJitter { duration_s: 2.0, extra_cycles: 2 }),
        FaultEvent::new(4.0, FaultKind::WetnessJump { delta: 0.2 }),
    ];
    cfg
}

/// A digest of everything the loop could observe plus the ground truth, tick by tick.
fn run(seed: u64, secs: f64) -> Vec<u64> {
    let cfg = scenario(seed);
    let script = ZigzagScript::full_site(cfg.site.pad_origin_m);
    let mut cell = SimCell::new(cfg).unwrap();
    let mut out = Vec::new();
    drive(&mut cell, &script, secs, |c, r| {
        let a = r.arm.as_ref().unwrap();
        out.extend(a.tcp.position.iter().map(|v| v.to_bits()));
        out.extend(a.tcp.orientation.coords.iter().map(|v| v.to_bits()));
        out.push(r.force.map(|f| f.adc as u64 | (f.seq as u64) << 16).unwrap_or(u64::MAX));
        out.push(
            r.pad
                .map(|p| {
                    p.cells
                        .iter()
                        .flatten()
                        .fold(p.seq as u64, |h, &v| h.wrapping_mul(31).wrapping_add(v as u64))
                })
                .unwrap_or(u64::MAX),
        );
        let t = c.truth();
        out.push(t.contact_force_n.to_bits());
        out.push(t.pressure_centre_xy.x.to_bits());
        out.push(t.wetness.to_bits());
    });
    out
}

#[test]
fn same_seed_same_run_bit_for_bit() {
    let a = run(7, 6.0);
    let b = run(7, 6.0);
    assert_eq!(a.len(), 3000 * 12);
    assert!(a == b, "two runs with seed 7 differ");
    let c = run(8, 6.0);
    let differing = a.iter().zip(&c).filter(|(x, y)| x != y).count();
    // Noise differs with the seed (the arm's pose only under jitter): most sensor words differ.
    assert!(differing > 3000, "seed 8 differs in only {differing} words");
}

#[test]
fn stepping_and_reading_do_not_allocate() {
    let cfg = scenario(1);
    let script = ZigzagScript::full_site(cfg.site.pad_origin_m);
    let mut cell = SimCell::new(cfg).unwrap();
    // Warm up (first samples), then count over 10 s of contact-rich swabbing.
    drive(&mut cell, &script, 1.0, |_, _| {});
    let mut ticks = 0u64;
    let ((), counts) = allocations(|| drive(&mut cell, &script, 10.0, |_, _| ticks += 1));
    assert_eq!(ticks, 5000);
    assert_eq!(counts.total(), 0, "allocations in 5000 ticks: {counts:?}");
}
