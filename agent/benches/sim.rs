//! Speed of the simulated cell: a full 10x10 cm zigzag swab (~95 s of robot time at 500 Hz, 4 physics
//! sub-steps per cycle, FSR at 1 kHz, pad at 100 Hz), driven by the scripted zigzag the way a loop would
//! (sleep, read arm, FSR and pad, servo). Target: < 0.2 s wall on one core (> 475x real time).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use swab_agent::sim::script::{drive, ZigzagScript};
use swab_agent::sim::{SimCell, SimConfig};

fn full_swab(c: &mut Criterion) {
    let cfg = SimConfig::default();
    let script = ZigzagScript::full_site(cfg.site.pad_origin_m);
    let duration = script.duration_s();
    let mut group = c.benchmark_group("sim");
    group.sample_size(10);
    group.bench_function(format!("zigzag_swab_{duration:.1}s_robot_time"), |b| {
        b.iter(|| {
            let mut cell = SimCell::new(cfg.clone()).unwrap();
            let mut adc_sum = 0u64;
            drive(&mut cell, &script, duration, |_, r| {
                if let Ok(f) = r.force {
                    adc_sum += f.adc as u64;
                }
            });
            black_box((adc_sum, cell.counters()))
        })
    });
    group.finish();
}

criterion_group!(benches, full_swab);
criterion_main!(benches);
