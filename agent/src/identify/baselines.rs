//! Step 5 of identification: the baselines of the experiments, PID from a relay experiment and the
//! sliding-mode controller from a nominal second-order model fitted to the excitation runs.

use super::*;

/// PID by Ziegler–Nichols from a relay experiment at 10 N on the cell (Astrom & Hagglund 1984), output in
/// roll (rad) about the pressed roll.
pub fn tune_pid(sim: &SimConfig, calib: &ForceCalibration) -> Result<PidConfig, IdentifyError> {
    let mut fx = ContactFixture::press(sim, calib, 10.0).map_err(|fault| IdentifyError::Run {
        force_n: 10.0,
        wetness: sim.tool.initial_wetness,
        fault,
    })?;
    let theta0 = fx.theta;
    let dt = sim.control_period_s;
    // The relay oscillates about the force the fixture actually holds (averaged over 50 cycles).
    let mut held = 0.0;
    for _ in 0..50 {
        held += fx.step(theta0).unwrap_or(f64::NAN) / 50.0;
    }
    let ug = relay_ultimate_gain(|u| fx.step(theta0 + u).unwrap_or(f64::NAN), held, 0.0, 0.03, dt, 20_000)?;
    let gains = ziegler_nichols(ug, ZnRule::Pid);
    Ok(PidConfig {
        gains,
        dt,
        derivative_filter_tau: (gains.kd / gains.kp.max(1e-12)) / 10.0,
        u_min: -0.3,
        u_max: 0.5,
        tracking_time: (gains.kp / gains.ki.max(1e-12)).max(dt) / 2.0,
    })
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
    let (a0, a1, b0) = fit_second_order(dt, runs).unwrap_or(fallback);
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

/// The state-variable-filter fit of [`tune_smc`]: (a0, a1, b0), or None when the data do not determine a
/// stable, positive-gain second-order model.
fn fit_second_order(dt: f64, runs: &[ExcitationRun]) -> Option<(f64, f64, f64)> {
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
    let mut best: Option<(f64, [f64; 3])> = None;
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
        if best.is_none_or(|(b, _)| rss < b) {
            best = Some((rss, sol));
        }
    }
    let (_, sol) = best?;
    let (a0, a1, b0) = (-sol[0], -sol[1], sol[2]);
    (a0 > 0.0 && a1 > 0.0 && b0 > 0.0 && a0.is_finite() && a1.is_finite() && b0.is_finite())
        .then_some((a0, a1, b0))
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
