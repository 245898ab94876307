//! PID (filtered derivative, anti-windup, Ziegler–Nichols from a relay experiment) and the sliding-mode
//! baseline with its boundary layer.

use swab_common::control::pid::{
    relay_ultimate_gain, ziegler_nichols, Pid, PidConfig, PidGains, ScalarCmd, ScalarObs, ZnRule,
};
use swab_common::control::smc::{Smc, SmcConfig, SmcObs};
use swab_common::control::{ControlError, Fault};

/// G(s) = 1/(s+1)^3 simulated with RK4 at 10 sub-steps per sample (integration error ~1e-10, negligible).
struct ThirdOrder {
    x: [f64; 3],
    dt: f64,
}
impl ThirdOrder {
    fn step(&mut self, u: f64) -> f64 {
        let f = |x: [f64; 3]| [u - x[0], x[0] - x[1], x[1] - x[2]];
        let h = self.dt / 10.0;
        for _ in 0..10 {
            let add = |x: [f64; 3], k: [f64; 3], s: f64| [x[0] + s * k[0], x[1] + s * k[1], x[2] + s * k[2]];
            let k1 = f(self.x);
            let k2 = f(add(self.x, k1, h / 2.0));
            let k3 = f(add(self.x, k2, h / 2.0));
            let k4 = f(add(self.x, k3, h));
            for i in 0..3 {
                self.x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        self.x[2]
    }
}

// 1/(s+1)^3 has Ku = 8, Tu = 2 pi / sqrt 3 = 3.628 s exactly. The relay's describing function keeps only the
// first harmonic; for this plant that biases Ku low by a few percent (the third harmonic is attenuated ~27x
// relative to the first), and sampling adds a dt/2 delay. Tolerances: Tu 3 %, Ku 8 %.
#[test]
fn relay_finds_ultimate_gain_of_third_order_lag() {
    let dt = 0.005;
    let mut plant = ThirdOrder { x: [0.0; 3], dt };
    let ug = relay_ultimate_gain(|u| plant.step(u), 0.0, 0.0, 1.0, dt, 20_000).unwrap();
    let tu = 2.0 * std::f64::consts::PI / 3f64.sqrt();
    assert!((ug.tu - tu).abs() < 0.03 * tu, "Tu {} vs {tu}", ug.tu);
    assert!((ug.ku - 8.0).abs() < 0.08 * 8.0, "Ku {} vs 8", ug.ku);
    // The classic table.
    let g = ziegler_nichols(ug, ZnRule::Pid);
    assert!((g.kp - 0.6 * ug.ku).abs() < 1e-12 && (g.ki - g.kp * 2.0 / ug.tu).abs() < 1e-12);
    assert!((g.kd - g.kp * ug.tu / 8.0).abs() < 1e-12);
    let pi = ziegler_nichols(ug, ZnRule::Pi);
    assert!(
        (pi.kp - 0.45 * ug.ku).abs() < 1e-12 && (pi.ki - pi.kp * 1.2 / ug.tu).abs() < 1e-12 && pi.kd == 0.0
    );
}

#[test]
fn relay_on_a_plant_that_cannot_oscillate_fails() {
    // A plant whose output does not respond to the input never crosses the setpoint: no cycle, no Ku.
    let err = relay_ultimate_gain(|_u| 1.0, 0.0, 0.0, 1.0, 0.01, 10_000).unwrap_err();
    assert!(matches!(err, ControlError::NoSustainedOscillation { .. }), "{err}");
}

// ZN-tuned PID on the same plant tracks a step with zero steady-state error, and anti-windup keeps the
// overshoot after a long saturation bounded (back-calculation vs. a very slow tracking time = no anti-windup).
#[test]
fn pid_tracks_and_anti_windup_limits_overshoot() {
    let dt = 0.01;
    let ug = {
        let mut p = ThirdOrder { x: [0.0; 3], dt };
        relay_ultimate_gain(|u| p.step(u), 0.0, 0.0, 1.0, dt, 20_000).unwrap()
    };
    let gains = ziegler_nichols(ug, ZnRule::Pid);
    let run = |tracking_time: f64| {
        let cfg = PidConfig {
            gains,
            dt,
            derivative_filter_tau: gains.kd / gains.kp / 10.0,
            u_min: -1.5,
            u_max: 1.5,
            tracking_time,
        };
        let mut pid = Pid::new(cfg).unwrap();
        let mut plant = ThirdOrder { x: [0.0; 3], dt };
        let (mut y, mut cmd, mut peak) = (0.0, ScalarCmd::default(), 0.0f64);
        for _ in 0..6000 {
            pid.step(&ScalarObs { r: 1.0, y }, &mut cmd).unwrap();
            y = plant.step(cmd.u);
            peak = peak.max(y);
        }
        (y, peak)
    };
    let (y_aw, peak_aw) = run((gains.kp / gains.ki * gains.kd / gains.kp).sqrt());
    let (_, peak_wound) = run(1e9);
    assert!((y_aw - 1.0).abs() < 1e-4, "steady state {y_aw}");
    assert!(peak_aw < peak_wound, "anti-windup peak {peak_aw} vs wound-up {peak_wound}");
    let mut pid = Pid::new(PidConfig {
        gains,
        dt,
        derivative_filter_tau: 0.01,
        u_min: -1.0,
        u_max: 1.0,
        tracking_time: 1.0,
    })
    .unwrap();
    let mut cmd = ScalarCmd::default();
    assert!(matches!(
        pid.step(&ScalarObs { r: 1.0, y: f64::NAN }, &mut cmd),
        Err(Fault::NonFinite { field: "y", .. })
    ));
    let bad = PidConfig {
        gains: PidGains { kp: 1.0, ki: 0.0, kd: 0.0 },
        dt: 0.0,
        derivative_filter_tau: 0.0,
        u_min: 0.0,
        u_max: 1.0,
        tracking_time: 1.0,
    };
    assert!(matches!(Pid::new(bad), Err(ControlError::InvalidParameter { name: "dt", .. })));
}

// A rate-limited actuator: told the window the rate limit leaves (step_within), the integrator does not wind
// up while the actuator slews, so a large step overshoots less than when the same PID's output is rate-clamped
// behind its back; inside the window the two laws are the same.
#[test]
fn rate_aware_anti_windup_limits_the_overshoot_of_a_slewing_actuator() {
    let dt = 0.01;
    let ug = {
        let mut p = ThirdOrder { x: [0.0; 3], dt };
        relay_ultimate_gain(|u| p.step(u), 0.0, 0.0, 1.0, dt, 20_000).unwrap()
    };
    let gains = ziegler_nichols(ug, ZnRule::Pid);
    let cfg = PidConfig {
        gains,
        dt,
        derivative_filter_tau: gains.kd / gains.kp / 10.0,
        u_min: -10.0,
        u_max: 10.0,
        tracking_time: (gains.kd / gains.ki).sqrt(),
    };
    // The actuator moves at most 0.01 per sample: a unit step takes 100 samples to slew.
    let du = 0.01;
    let run = |aware: bool| {
        let mut pid = Pid::new(cfg).unwrap();
        let mut plant = ThirdOrder { x: [0.0; 3], dt };
        let (mut y, mut u_prev, mut peak, mut cmd) = (0.0, 0.0f64, 0.0f64, ScalarCmd::default());
        for _ in 0..8000 {
            let obs = ScalarObs { r: 1.0, y };
            if aware {
                pid.step_within(&obs, u_prev - du, u_prev + du, &mut cmd).unwrap();
            } else {
                pid.step(&obs, &mut cmd).unwrap();
            }
            u_prev += (cmd.u - u_prev).clamp(-du, du);
            y = plant.step(u_prev);
            peak = peak.max(y);
        }
        (y, peak)
    };
    let (y_aware, peak_aware) = run(true);
    let (_, peak_blind) = run(false);
    assert!((y_aware - 1.0).abs() < 1e-3, "steady state {y_aware}");
    assert!(peak_aware < peak_blind - 0.05, "rate-aware peak {peak_aware} vs rate-blind {peak_blind}");
}

/// Force plant y'' = -a0 y - a1 y' + b u + d, semi-implicit Euler at dt.
fn smc_run(phi: f64) -> (f64, usize) {
    let dt = 0.002;
    let cfg = SmcConfig {
        a0: 40.0,
        a1: 8.0,
        b0: 50.0, // nominal model; the plant below differs by 25 % in a0 and 20 % in b
        k1: 2.0,
        k2: 0.1,
        k_s: 1.0,
        epsilon: 0.5,
        phi,
        lambda1: 0.05,
        lambda2: 2.0,
        dt,
        derivative_filter_tau: 0.004,
        u_min: -20.0,
        u_max: 20.0,
    };
    let mut smc = Smc::new(cfg).unwrap();
    let (mut y, mut yd) = (0.0, 0.0);
    let mut cmd = ScalarCmd::default();
    let mut prev_du: f64 = 0.0;
    let mut u_prev = 0.0;
    let mut reversals = 0;
    let mut err = 0.0f64;
    for k in 0..5000 {
        let r = 5.0;
        smc.step(&SmcObs { r, r_dot: 0.0, r_ddot: 0.0, y }, &mut cmd).unwrap();
        let ydd = -50.0 * y - 8.0 * yd + 60.0 * cmd.u + 20.0;
        yd += dt * ydd;
        y += dt * yd;
        if k >= 4000 {
            let du = cmd.u - u_prev;
            if du * prev_du < 0.0 && du.abs() > 1e-3 {
                reversals += 1;
            }
            prev_du = du;
            err = err.max((r - y).abs());
        }
        u_prev = cmd.u;
    }
    (err, reversals)
}

// The boundary layer removes chattering: over the last 2 s the sign law (phi = 0) reverses the command's
// direction at a large fraction of the 1000 samples, the saturated one (phi = 0.5) almost never; both hold
// the force within 2 % of the 5 N reference despite a 25 % / 20 % model mismatch and a constant disturbance.
#[test]
fn smc_boundary_layer_removes_chattering() {
    let (err_sign, rev_sign) = smc_run(0.0);
    let (err_layer, rev_layer) = smc_run(0.5);
    assert!(err_layer < 0.1, "boundary-layer tracking error {err_layer}");
    assert!(err_sign < 0.1, "sign-law tracking error {err_sign}");
    assert!(rev_sign > 100, "sign law should chatter, reversals {rev_sign}");
    assert!(rev_layer < 10, "boundary layer should not chatter, reversals {rev_layer}");
}
