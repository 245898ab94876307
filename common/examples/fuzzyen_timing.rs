//! Times the batch FuzzyEn (and the sliding form's push) on the series that `bench/fuzzyen_vs_entropyhub.py`
//! wrote, for `bench/fuzzyen_vs_entropyhub.sh`.
//!
//! Usage: `cargo run --release -p swab-common --example fuzzyen_timing -- DIR`: reads DIR/fuzzyen_input.json,
//! writes DIR/fuzzyen_rust.json (the value, each run's milliseconds, the sliding push's nanoseconds a sample).
use std::time::Instant;
use swab_common::contact::{fuzzy_entropy, FuzzyEnParams, SlidingFuzzyEn, Tolerance};

#[derive(serde::Deserialize)]
struct Input {
    series: Vec<f64>,
    m: usize,
    n: f64,
    r: f64,
    runs: usize,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).ok_or("usage: fuzzyen_timing DIR (holding fuzzyen_input.json)")?;
    let input: Input = serde_json::from_str(&std::fs::read_to_string(format!("{dir}/fuzzyen_input.json"))?)?;
    let params = FuzzyEnParams { m: input.m, r: Tolerance::Absolute(input.r), n: input.n };
    let value = fuzzy_entropy(&input.series, &params)?;
    let mut times_ms = Vec::with_capacity(input.runs);
    for _ in 0..input.runs {
        let t0 = Instant::now();
        let v = fuzzy_entropy(std::hint::black_box(&input.series), &params)?;
        times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        assert_eq!(v.to_bits(), value.to_bits(), "the batch form must be deterministic");
    }
    // The sliding form at the controller's window: blocks of pushes over the series, ns a sample.
    let window = 256;
    let mut sliding = SlidingFuzzyEn::new(window, &params)?;
    let (block, blocks) = (1000, 50);
    let mut per_push_ns = Vec::with_capacity(blocks);
    let mut k = 0;
    for _ in 0..blocks {
        let t0 = Instant::now();
        for _ in 0..block {
            std::hint::black_box(sliding.push(input.series[k % input.series.len()])?);
            k += 1;
        }
        per_push_ns.push(t0.elapsed().as_secs_f64() * 1e9 / block as f64);
    }
    let sliding_min = per_push_ns.iter().cloned().fold(f64::INFINITY, f64::min);
    let out = serde_json::json!({
        "value": value,
        "times_ms": times_ms,
        "sliding_window": window,
        "sliding_pushes": block * blocks,
        "sliding_push_ns_min": sliding_min,
        "sliding_push_ns_median": median(&mut per_push_ns),
    });
    std::fs::write(format!("{dir}/fuzzyen_rust.json"), serde_json::to_string(&out)?)?;
    Ok(())
}
