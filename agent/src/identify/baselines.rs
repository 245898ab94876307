//! Step 5 of identification: the baselines of the experiments — PID from an ultimate-gain experiment, the
//! `pid-ff` law (PID around a feedforward of the identified operating points) and the sliding-mode controller
//! from a nominal second-order model fitted to the excitation runs.

use super::*;

/// Where the PID's ultimate point came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum UltimateSource {
    /// A relay experiment on the pressed cell (Astrom & Hagglund 1984).
    Relay,
    /// The phase crossover of the second-order-plus-delay model fitted to the excitation runs: used where the
    /// relay gives no consistent cycle (a stiff handle with a hardening sponge puts the relay's limit cycle at
    /// 3-4 samples, where the FSR noise moves each crossing by a sample).
    FittedModel,
}

/// PID by Ziegler–Nichols from the cell's ultimate point, output in roll (rad) about the pressed roll. The
/// ultimate point comes from a relay experiment at 10 N; where the relay cannot give a consistent cycle, from
/// the phase crossover of the nominal model fitted to the excitation runs ([`model_ultimate_gain`]).
pub fn tune_pid(
    sim: &SimConfig,
    calib: &ForceCalibration,
    runs: &[ExcitationRun],
) -> Result<(PidConfig, UltimateSource), IdentifyError> {
    tune_pid_on(&mut SimBench { sim: sim.clone() }, calib, runs, &IdentifyConfig::default())
}

/// [`tune_pid`] on any bench; the relay presses for `cfg.press_s` and runs at most `cfg.relay_max_cycles`.
pub fn tune_pid_on<B: Bench>(
    bench: &mut B,
    calib: &ForceCalibration,
    runs: &[ExcitationRun],
    cfg: &IdentifyConfig,
) -> Result<(PidConfig, UltimateSource), IdentifyError> {
    let dt = bench.control_period_s();
    let (ug, source) = match relay_at(bench, calib, 10.0, cfg) {
        Ok(ug) => (ug, UltimateSource::Relay),
        Err(relay) => {
            let ug = fit_second_order(dt, runs)
                .and_then(|(a0, a1, b0, d)| model_ultimate_gain(a0, a1, b0, (d as f64 + 0.5) * dt))
                .ok_or_else(|| {
                    IdentifyError::Config(format!(
                        "PID tuning: the relay experiment failed ({relay}) and the excitation runs do not                          determine a stable second-order model to take the ultimate point from; lengthen                          excitation_s or raise prbs_amplitude_rad"
                    ))
                })?;
            tracing::info!(
                ku = ug.ku,
                tu_s = ug.tu,
                "relay experiment gave no consistent cycle ({relay}); ultimate point from the fitted model"
            );
            (ug, UltimateSource::FittedModel)
        }
    };
    let gains = ziegler_nichols(ug, ZnRule::Pid);
    Ok((
        PidConfig {
            gains,
            dt,
            derivative_filter_tau: (gains.kd / gains.kp.max(1e-12)) / 10.0,
            u_min: -0.3,
            u_max: 0.5,
            tracking_time: (gains.kp / gains.ki.max(1e-12)).max(dt) / 2.0,
        },
        source,
    ))
}

/// The relay experiment at `force_n` on the bench's cell as configured (the sim's own sponge and seed).
fn relay_at<B: Bench>(
    bench: &mut B,
    calib: &ForceCalibration,
    force_n: f64,
    cfg: &IdentifyConfig,
) -> Result<swab_common::control::UltimateGain, IdentifyError> {
    let hw = bench.hardware(None)?;
    let press_cycles = (cfg.press_s / bench.control_period_s()).round() as usize;
    let mut fx = ContactFixture::press_on(bench, hw, calib, force_n, press_cycles)
        .map_err(|fault| IdentifyError::Run { force_n, wetness: f64::NAN, fault })?;
    let theta0 = fx.theta;
    let dt = bench.control_period_s();
    // The relay oscillates about the force the fixture actually holds (averaged over 50 cycles).
    let mut held = 0.0;
    for _ in 0..50 {
        held += fx.step(theta0).unwrap_or(f64::NAN) / 50.0;
    }
    let ug = relay_ultimate_gain(
        |u| fx.step(theta0 + u).unwrap_or(f64::NAN),
        held,
        0.0,
        0.03,
        dt,
        cfg.relay_max_cycles,
    );
    bench.give_back(fx.lift());
    Ok(ug?)
}

/// The ultimate point of G(s) = b0 e^(-s tau) / (s^2 + a1 s + a0): the frequency w_u where its phase,
/// -atan2(a1 w, a0 - w^2) - w tau, reaches -pi (found by bisection; the phase falls monotonically in w), with
/// Ku = 1 / |G(j w_u)| and Tu = 2 pi / w_u — what a relay measures, by the describing function, on this model.
/// `tau` includes half a sample for the zero-order hold. None for a non-positive or non-finite model or delay.
pub fn model_ultimate_gain(
    a0: f64,
    a1: f64,
    b0: f64,
    tau: f64,
) -> Option<swab_common::control::UltimateGain> {
    if !([a0, a1, b0, tau].iter().all(|v| v.is_finite() && *v > 0.0)) {
        return None;
    }
    let phase = |w: f64| -(a1 * w).atan2(a0 - w * w) - w * tau;
    let (mut lo, mut hi) = (1e-6, std::f64::consts::PI / tau);
    if phase(hi) > -std::f64::consts::PI {
        return None;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if phase(mid) > -std::f64::consts::PI {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let w = 0.5 * (lo + hi);
    let mag = b0 / ((a0 - w * w).powi(2) + (a1 * w).powi(2)).sqrt();
    Some(swab_common::control::UltimateGain {
        ku: 1.0 / mag,
        tu: std::f64::consts::TAU / w,
        amplitude: f64::NAN,
    })
}

/// The `pid-ff` law's configuration ([`crate::cell::force::PidFf`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PidFfConfig {
    pub pid: PidConfig,
    /// (force N, roll rad) of the identified operating points, increasing in force.
    pub feedforward: Vec<(f64, f64)>,
    pub lead_s: f64,
    pub du_max: f64,
}

/// Starting reference lead of `pid-ff`, s: about the loop's delay (one cycle of latency, the arm's ~12 Hz
/// lag) before tuning.
pub const PID_FF_LEAD0_S: f64 = 0.02;

/// `pid-ff` from the PID's starting gains and the operating points the regional models are identified at:
/// the feedforward is the roll each single-point run held at its force, averaged over the wetness levels
/// (the integrator takes up what wetness shifts).
pub fn tune_pid_ff(
    pid: &PidConfig,
    runs: &[ExcitationRun],
    du_max: f64,
) -> Result<PidFfConfig, IdentifyError> {
    let mut points: Vec<(f64, f64, usize)> = Vec::new();
    for r in runs {
        let theta = r.theta.iter().sum::<f64>() / r.theta.len().max(1) as f64;
        match points.iter_mut().find(|p| (p.0 - r.force_n).abs() < 1e-9) {
            Some(p) => {
                p.1 += theta;
                p.2 += 1;
            }
            None => points.push((r.force_n, theta, 1)),
        }
    }
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let feedforward: Vec<(f64, f64)> = points.iter().map(|(f, t, n)| (*f, t / *n as f64)).collect();
    if feedforward.len() < 2 {
        return Err(IdentifyError::Config(format!(
            "pid-ff needs operating points at >= 2 force levels for its feedforward, got {}",
            feedforward.len()
        )));
    }
    Ok(PidFfConfig { pid: *pid, feedforward, lead_s: PID_FF_LEAD0_S, du_max })
}

/// SMC with a nominal model y'' = -a0 y - a1 y' + b0 u(t - d) fitted to the excitation runs' (force, roll)
/// data around each run's mean (the paper's f0(x, x') and b0), and gains designed from that model.
///
/// Fit: the state-variable-filter method (Young 1981; Garnier & Wang 2008, ch. 4): force and roll both pass
/// through the same second-order low-pass L(s) = w_f^2 / (s^2 + 2 w_f s + w_f^2), whose states give the
/// filtered y, y', y'' without differentiating noisy samples; since L commutes with the linear model the
/// regression y_f'' = -a0 y_f - a1 y_f' + b0 u_f(t - d) is unbiased by the filter. The input delay d (servo
/// latency) is chosen among 0..=4 cycles by the smallest residual. The previous version regressed raw second
/// differences, which amplify the FSR noise by 1/dt^2 and gave a model 3x too fast.
///
/// Design (written down so the baseline's starting point is as principled as PID's Ziegler–Nichols): with the
/// model inverted by the (r'' - f0) / b0 term, the error inside the boundary layer obeys
/// e'' + b0 (K2 + Ks l1) e' + b0 (K1 + Ks) e + b0 Ks l2 int(e) = 0; we place it at the model's natural
/// frequency w_c = sqrt(a0), critically damped (K1 = Ks = w_c^2 / (2 b0), K2 = w_c / b0, l1 = 2 / w_c), with a
/// slow integral corner (l2 = w_c / 20) and a boundary layer phi = 0.5 N (the alignment tolerance) whose
/// switching gain epsilon = Ks phi doubles the s-gain inside it. The experiments then fine-tune one scale on
/// K1, K2, Ks and epsilon, as they do for PID.
pub fn tune_smc(dt: f64, runs: &[ExcitationRun]) -> SmcConfig {
    let fallback = (5_000.0, 140.0, 2.0e5);
    let (a0, a1, b0) = fit_second_order(dt, runs).map_or(fallback, |(a0, a1, b0, _)| (a0, a1, b0));
    let wc = a0.sqrt();
    let (k1, k_s, k2) = (wc * wc / (2.0 * b0), wc * wc / (2.0 * b0), wc / b0);
    let phi = 0.5;
    SmcConfig {
        a0,
        a1,
        b0,
        k1,
        k2,
        k_s,
        epsilon: k_s * phi,
        phi,
        lambda1: 2.0 / wc,
        lambda2: wc / 20.0,
        dt,
        derivative_filter_tau: 0.5 / wc,
        u_min: -0.3,
        u_max: 0.5,
    }
}

/// The state-variable-filter fit of [`tune_smc`]: (a0, a1, b0, input delay in cycles), or None when the data do not determine a
/// stable, positive-gain second-order model.
fn fit_second_order(dt: f64, runs: &[ExcitationRun]) -> Option<(f64, f64, f64, usize)> {
    let wf = 2.0 * std::f64::consts::PI * 15.0;
    // Filter states (value, derivative) advanced by semi-implicit Euler; returns (x_f, x_f', x_f'') per sample.
    let svf = |x: &[f64]| -> Vec<[f64; 3]> {
        let (mut p, mut q) = (0.0, 0.0);
        x.iter()
            .map(|&v| {
                let qd = wf * wf * (v - p) - 2.0 * wf * q;
                let out = [p, q, qd];
                q += dt * qd;
                p += dt * q;
                out
            })
            .collect()
    };
    // Per run: the filtered (value, derivative, second derivative) of the force and of the roll.
    type Filtered = Vec<[f64; 3]>;
    let filtered: Vec<(Filtered, Filtered)> = runs
        .iter()
        .map(|r| {
            let fm = r.f.iter().sum::<f64>() / r.f.len() as f64;
            let tm = r.theta.iter().sum::<f64>() / r.theta.len() as f64;
            let y: Vec<f64> = r.f.iter().map(|v| v - fm).collect();
            let u: Vec<f64> = r.theta.iter().map(|v| v - tm).collect();
            (svf(&y), svf(&u))
        })
        .collect();
    // Skip the filter's start-up transient (5 time constants).
    let skip = (5.0 / wf / dt) as usize + 4;
    let mut best: Option<(f64, [f64; 3], usize)> = None;
    for d in 0..=4usize {
        let mut g = [[0.0f64; 3]; 3];
        let mut h = [0.0f64; 3];
        let mut yy = 0.0;
        for (yf, uf) in &filtered {
            for k in skip.max(d)..yf.len() {
                let phi = [yf[k][0], yf[k][1], uf[k - d][0]];
                let target = yf[k][2];
                yy += target * target;
                for i in 0..3 {
                    h[i] += phi[i] * target;
                    for j in 0..3 {
                        g[i][j] += phi[i] * phi[j];
                    }
                }
            }
        }
        let Some(sol) = solve3(g, h) else { continue };
        // Residual sum of squares of the least-squares fit: y'y - h' sol.
        let rss = yy - (0..3).map(|i| h[i] * sol[i]).sum::<f64>();
        if best.is_none_or(|(b, _, _)| rss < b) {
            best = Some((rss, sol, d));
        }
    }
    let (_, sol, delay) = best?;
    let (a0, a1, b0) = (-sol[0], -sol[1], sol[2]);
    (a0 > 0.0 && a1 > 0.0 && b0 > 0.0 && a0.is_finite() && a1.is_finite() && b0.is_finite())
        .then_some((a0, a1, b0, delay))
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    use faer::linalg::solvers::Solve;
    let m = Mat::from_fn(3, 3, |i, j| a[i][j]);
    let rhs = Mat::from_fn(3, 1, |i, _| b[i]);
    let x = m.partial_piv_lu().solve(&rhs);
    let out = [x[(0, 0)], x[(1, 0)], x[(2, 0)]];
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// PID and SMC force laws from tuned configurations.
pub fn baseline_laws(pid: &PidConfig, smc: &SmcConfig) -> Result<(ForceLaw, ForceLaw), IdentifyError> {
    Ok((
        ForceLaw::Pid { pid: Pid::new(*pid)?, theta0: 0.0 },
        ForceLaw::Smc { smc: Smc::new(*smc)?, cfg: *smc, theta0: 0.0 },
    ))
}

/// The `pid-ff` force law from its configuration.
pub fn pid_ff_law(c: &PidFfConfig) -> Result<ForceLaw, IdentifyError> {
    let law = crate::cell::force::PidFf::new(Pid::new(c.pid)?, c.feedforward.clone(), c.lead_s, c.du_max)
        .map_err(IdentifyError::Config)?;
    Ok(ForceLaw::PidFf(Box::new(law)))
}

#[cfg(test)]
mod tests {
    use super::*;

    // The model's ultimate point against a relay experiment on the same plant, simulated: y'' = -a0 y - a1 y' +
    // b0 u(t - d dt), 10 sub-steps per sample. The describing function is exact only for a sinusoidal output,
    // and a second-order plant passes the relay's square wave's harmonics, so the relay's Ku sits ~10-20 % off
    // the model's; the period agrees closer. A phase or magnitude formula off by a sign or a factor fails this.
    #[test]
    fn model_ultimate_point_matches_a_relay_on_the_same_plant() {
        let (a0, a1, b0, dt, d) = (5000.0, 140.0, 2.0e5, 0.002, 2usize);
        let ug = model_ultimate_gain(a0, a1, b0, (d as f64 + 0.5) * dt).expect("ultimate point");
        let (mut y, mut v, mut queue) = (0.0f64, 0.0f64, std::collections::VecDeque::from(vec![0.0; d]));
        let relay = relay_ultimate_gain(
            |u| {
                queue.push_back(u);
                let u_d = queue.pop_front().unwrap_or(0.0);
                for _ in 0..10 {
                    let acc = -a0 * y - a1 * v + b0 * u_d;
                    v += dt / 10.0 * acc;
                    y += dt / 10.0 * v;
                }
                y
            },
            0.0,
            0.0,
            0.01,
            dt,
            20_000,
        )
        .expect("relay on the simulated plant");
        assert!((relay.tu / ug.tu - 1.0).abs() < 0.1, "Tu relay {} model {}", relay.tu, ug.tu);
        assert!((relay.ku / ug.ku - 1.0).abs() < 0.3, "Ku relay {} model {}", relay.ku, ug.ku);
        assert!(model_ultimate_gain(a0, a1, -b0, dt).is_none(), "a negative gain has no ultimate point");
        assert!(model_ultimate_gain(a0, a1, b0, 0.0).is_none(), "no delay: the phase never reaches -pi");
    }
}
