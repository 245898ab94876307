//! The paper's embedded-FSR test ("Embedded FSR Sensor Behavior Evaluation"): a texture analyser ramps the
//! force from 0 to 25 N over 250 s onto the bare sensor and onto the sensor embedded in the sponge; the
//! embedded curve is compared with the expected (bare, noiseless) ADC curve.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::config::SimConfig;
use super::error::SimError;
use super::fsr::{transmission, FsrElectrical, FsrReadout};
use super::tool::sponge_compression;

/// The test's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct CharacterizeOptions {
    pub duration_s: f64,
    pub max_force_n: f64,
    pub sample_rate_hz: f64,
}

impl Default for CharacterizeOptions {
    /// The paper's test: 0 to 25 N over 250 s; sampled at 10 Hz.
    fn default() -> Self {
        Self { duration_s: 250.0, max_force_n: 25.0, sample_rate_hz: 10.0 }
    }
}

/// One sample of the test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CharacterizeRow {
    pub time_s: f64,
    pub force_n: f64,
    /// Noiseless bare-sensor ADC at this force.
    pub expected_adc: f64,
    /// Measured ADC, bare sensor.
    pub bare_adc: u16,
    /// Measured ADC, sensor embedded in the (initially wet) sponge.
    pub embedded_adc: u16,
    /// Sponge compression ratio at this force.
    pub compression_ratio: f64,
}

/// Summary numbers of the embedded-versus-expected comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CharacterizeSummary {
    /// Mean (embedded - expected) ADC over forces below 20% of the maximum: negative = under-registration.
    pub low_force_bias_counts: f64,
    /// Mean (embedded - expected) ADC over forces above 80% of the maximum: positive = over-registration.
    pub high_force_bias_counts: f64,
    /// Force where the embedded sensor starts to over-register, newtons (None if it never does).
    pub crossover_force_n: Option<f64>,
}

/// Runs the test on the sensor and sponge of `cfg` (seeded by `cfg.seed`).
pub fn characterize(cfg: &SimConfig, opts: &CharacterizeOptions) -> Result<Vec<CharacterizeRow>, SimError> {
    cfg.validate()?;
    let check = |field, value: f64| {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(SimError::BadCharacterization { field, value, reason: "must be finite and > 0" })
        }
    };
    check("duration_s", opts.duration_s)?;
    check("max_force_n", opts.max_force_n)?;
    check("sample_rate_hz", opts.sample_rate_hz)?;
    let n = (opts.duration_s * opts.sample_rate_hz).round() as usize;
    if !(2..=10_000_000).contains(&n) {
        return Err(SimError::BadCharacterization {
            field: "sample_rate_hz",
            value: opts.sample_rate_hz,
            reason: "duration x rate must give 2..=10^7 samples",
        });
    }
    let electrical = FsrElectrical::from_config(&cfg.fsr);
    let mut bare = FsrReadout::new(&cfg.fsr);
    let mut embedded = FsrReadout::new(&cfg.fsr);
    let mut rng_bare = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng_bare.set_stream(11);
    let mut rng_emb = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng_emb.set_stream(12);
    let t = &cfg.tool;
    let k = t.sponge_stiffness_dry_n_per_m * (1.0 - t.wet_softening * t.initial_wetness);
    let c_max = t.sponge_max_compression_ratio * t.sponge_thickness_m;
    let dt = 1.0 / opts.sample_rate_hz;
    let mut rows = Vec::with_capacity(n + 1);
    for i in 0..=n {
        let time_s = i as f64 * dt;
        let force_n = opts.max_force_n * time_s / opts.duration_s;
        // The analyser's platen compresses the sponge uniformly: the FSR at its centre sees tau(rho) F.
        let rho = sponge_compression(k, c_max, t.sponge_hardening_exponent, force_n) / c_max;
        let load = force_n * transmission(&cfg.fsr, rho);
        rows.push(CharacterizeRow {
            time_s,
            force_n,
            expected_adc: electrical.expected_adc(force_n),
            bare_adc: bare.sample(force_n, dt, &mut rng_bare),
            embedded_adc: embedded.sample(load, dt, &mut rng_emb),
            compression_ratio: rho,
        });
    }
    Ok(rows)
}

/// Under/over-registration figures of a test run.
pub fn summarize(rows: &[CharacterizeRow]) -> CharacterizeSummary {
    let max_f = rows.iter().map(|r| r.force_n).fold(0.0, f64::max);
    let mean_bias = |pred: &dyn Fn(f64) -> bool| {
        let (s, n) = rows
            .iter()
            .filter(|r| pred(r.force_n))
            .fold((0.0, 0usize), |(s, n), r| (s + r.embedded_adc as f64 - r.expected_adc, n + 1));
        if n > 0 {
            s / n as f64
        } else {
            0.0
        }
    };
    // Crossover: first force after which a 1 N running window of the bias stays positive.
    let window = rows.iter().filter(|r| r.force_n <= 1.0).count().max(1);
    let mut crossover = None;
    for w in rows.windows(window) {
        let bias: f64 = w.iter().map(|r| r.embedded_adc as f64 - r.expected_adc).sum::<f64>() / window as f64;
        if bias > 0.0 && w[0].force_n > 0.0 {
            crossover = Some(w[window / 2].force_n);
            break;
        }
    }
    CharacterizeSummary {
        low_force_bias_counts: mean_bias(&|f| f > 0.0 && f < 0.2 * max_f),
        high_force_bias_counts: mean_bias(&|f| f > 0.8 * max_f),
        crossover_force_n: crossover,
    }
}

/// Files written by [`write_characterization`].
#[derive(Debug, Clone, PartialEq)]
pub struct CharacterizeFiles {
    pub csv: PathBuf,
    pub svg: PathBuf,
    pub summary: PathBuf,
}

/// Runs the test and writes `fsr_characterization.csv`, `fsr_characterization.svg` (ADC versus applied
/// force: expected, bare and embedded) and `fsr_characterization_summary.json` into `dir` (created).
pub fn write_characterization(
    cfg: &SimConfig,
    opts: &CharacterizeOptions,
    dir: &Path,
) -> Result<(CharacterizeFiles, CharacterizeSummary), SimError> {
    let rows = characterize(cfg, opts)?;
    let summary = summarize(&rows);
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| SimError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let files = CharacterizeFiles {
        csv: dir.join("fsr_characterization.csv"),
        svg: dir.join("fsr_characterization.svg"),
        summary: dir.join("fsr_characterization_summary.json"),
    };
    let csv_err = |source| SimError::Csv { path: files.csv.display().to_string(), source };
    let mut w = csv::Writer::from_path(&files.csv).map_err(csv_err)?;
    for r in &rows {
        w.serialize(r).map_err(csv_err)?;
    }
    w.flush().map_err(io(&files.csv))?;
    let json = serde_json::to_string_pretty(&summary).expect("summary of plain numbers serialises");
    std::fs::write(&files.summary, json).map_err(io(&files.summary))?;
    plot(&rows, opts, &files.svg)?;
    Ok((files, summary))
}

fn plot(rows: &[CharacterizeRow], opts: &CharacterizeOptions, path: &Path) -> Result<(), SimError> {
    use swab_host::charts::{write_svg, Chart, Layer, LegendAt, BLACK, BLUE, RED};
    let chart = Chart::new(
        "Embedded FSR: actual vs expected ADC (0-25 N ramp, 250 s)",
        (900, 600),
        0.0..opts.max_force_n,
        0.0..4095.0,
    )
    .frame(22, 12, (45, 60))
    .axes("applied force (N)", "ADC (counts)")
    .layer(
        Layer::line(rows.iter().map(|r| (r.force_n, r.expected_adc)), BLACK)
            .width(2)
            .labelled("expected (bare, noiseless)"),
    )
    .layer(
        Layer::line(rows.iter().map(|r| (r.force_n, r.bare_adc as f64)), BLUE)
            .labelled("actual, bare sensor"),
    )
    .layer(
        Layer::line(rows.iter().map(|r| (r.force_n, r.embedded_adc as f64)), RED)
            .labelled("actual, embedded in sponge"),
    )
    .legend(LegendAt::LowerRight);
    write_svg(&chart, path)
        .map_err(|e| SimError::Plot { path: path.display().to_string(), message: e.to_string() })
}
