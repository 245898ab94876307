//! Times `solve_dare` on the systems that `bench/dare_vs_scipy.py` wrote, for `bench/dare_vs_scipy.sh`.
//!
//! Usage: `cargo run --release -p swab-common --example dare_timing -- DIR`: reads DIR/dare_input.json (cases of
//! row-major A, B, Q, R), writes DIR/dare_rust.json (per case: each run's milliseconds, P row-major, the
//! relative residual, the doubling and Newton steps taken).
use faer::Mat;
use std::time::Instant;
use swab_common::control::{solve_dare, DareOptions};

#[derive(serde::Deserialize)]
struct Case {
    n: usize,
    m: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    r: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct Input {
    cases: Vec<Case>,
    runs: usize,
}

fn mat(rows: usize, cols: usize, v: &[f64]) -> Mat<f64> {
    Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).ok_or("usage: dare_timing DIR (holding dare_input.json)")?;
    let input: Input = serde_json::from_str(&std::fs::read_to_string(format!("{dir}/dare_input.json"))?)?;
    let opts = DareOptions::default();
    let mut cases = Vec::new();
    for c in &input.cases {
        let (a, b, q, r) =
            (mat(c.n, c.n, &c.a), mat(c.n, c.m, &c.b), mat(c.n, c.n, &c.q), mat(c.m, c.m, &c.r));
        let sol = solve_dare(a.as_ref(), b.as_ref(), q.as_ref(), r.as_ref(), &opts)?;
        let mut times_ms = Vec::with_capacity(input.runs);
        for _ in 0..input.runs {
            let t0 = Instant::now();
            std::hint::black_box(solve_dare(
                std::hint::black_box(a.as_ref()),
                b.as_ref(),
                q.as_ref(),
                r.as_ref(),
                &opts,
            )?);
            times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let p: Vec<f64> = (0..c.n * c.n).map(|k| sol.p[(k / c.n, k % c.n)]).collect();
        cases.push(serde_json::json!({
            "n": c.n,
            "m": c.m,
            "times_ms": times_ms,
            "p": p,
            "relative_residual": sol.relative_residual,
            "doubling_iterations": sol.doubling_iterations,
            "newton_steps": sol.newton_steps,
        }));
    }
    std::fs::write(
        format!("{dir}/dare_rust.json"),
        serde_json::to_string(&serde_json::json!({ "cases": cases }))?,
    )?;
    Ok(())
}
