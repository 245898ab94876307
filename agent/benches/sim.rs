//! Speed of the simulated cell: a full 10x10 cm zigzag swab (~95 s of robot time at 500 Hz, 4 physics
//! sub-steps per cycle, FSR at 1 kHz, pad at 100 Hz), driven by the scripted zigzag the way a loop would
//! (sleep, read arm, FSR and pad, servo). Target: >= 1000x real time (< 96 ms wall on one core).
//!
//! Before timing it prints a fidelity checksum per cell (FNV-1a over every FSR reading, every pad frame,
//! every measured TCP pose and the final ground truth): a speed-up that changes any output bit changes it.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use swab_agent::sim::script::{drive, ZigzagScript};
use swab_agent::sim::{SimCell, SimConfig};

struct Fnv(u64);

impl Fnv {
    fn add(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ *b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn f64(&mut self, x: f64) {
        self.add(&x.to_bits().to_le_bytes());
    }
}

fn checksum(cfg: &SimConfig, script: &ZigzagScript) -> (u64, f64) {
    let mut cell = SimCell::new(cfg.clone()).unwrap();
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    let mut last_pad = None;
    drive(&mut cell, script, script.duration_s(), |_, r| {
        if let Ok(f) = r.force {
            h.add(&f.adc.to_le_bytes());
        }
        if let Ok(a) = r.arm {
            for x in a.tcp.position.iter().chain(a.tcp.orientation.coords.iter()) {
                h.f64(*x);
            }
        }
        if let Ok(p) = r.pad {
            if last_pad != Some(p.seq) {
                last_pad = Some(p.seq);
                for v in p.cells.iter().flatten() {
                    h.add(&v.to_le_bytes());
                }
            }
        }
    });
    let t = cell.truth();
    for x in [t.contact_force_n, t.fsr_load_n, t.compression_m, t.handle_deflection_m, t.absorbed_ml] {
        h.f64(x);
    }
    (h.0, t.contact_force_n)
}

fn full_swab(c: &mut Criterion) {
    let cfg = SimConfig::default();
    let script = ZigzagScript::full_site(cfg.site.pad_origin_m);
    let duration = script.duration_s();
    let mut stiff = cfg.clone();
    stiff.tool.handle_bending_stiffness_n_per_m = 2000.0;
    stiff.tool.sponge_hardening_exponent = 2.0;
    for (name, c) in [("default", &cfg), ("stiff-hardening", &stiff)] {
        let (sum, f) = checksum(c, &script);
        println!("sim fidelity checksum, {name} cell: {sum:016x} (final contact force {f:.6} N)");
    }
    // CPU time of the calling thread, robust to other processes on a shared machine (wall time is not).
    let cpu = || {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: a valid out-pointer for clock_gettime; CLOCK_THREAD_CPUTIME_ID exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
    };
    println!(
        "| cell | robot time (s) | CPU per swab, min of 5 (ms) | median (ms) | real-time factor (min) |"
    );
    println!("|---|---|---|---|---|");
    for (name, c) in [("default", &cfg), ("stiff-hardening", &stiff)] {
        let mut runs: Vec<f64> = (0..5)
            .map(|_| {
                let t0 = cpu();
                let mut cell = SimCell::new(c.clone()).unwrap();
                drive(&mut cell, &script, duration, |_, r| {
                    black_box(r.force.is_ok());
                });
                black_box(cell.counters());
                cpu() - t0
            })
            .collect();
        runs.sort_by(f64::total_cmp);
        println!(
            "| {name} | {duration:.1} | {:.1} | {:.1} | {:.0}x |",
            runs[0] * 1e3,
            runs[2] * 1e3,
            duration / runs[0]
        );
    }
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
