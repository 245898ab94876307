//! Steps 1-2 of identification: the embedded FSR's calibration, the pressed-cell fixture and the PRBS and
//! sweep excitation runs.

use super::*;

/// A cell pressed into contact, driven one cycle at a time by an absolute roll (for identification and
/// the relay experiment). The TCP height is where contact was found; the face stays over `xy`.
pub struct ContactFixture {
    pub cell: SimCell,
    geometry: ToolGeometry,
    calib: ForceCalibration,
    xy: [f64; 2],
    tcp_z: f64,
    period: u64,
    pub theta: f64,
}

impl ContactFixture {
    /// Approaches at the pad centre, finds contact, and presses to `force_n` with a slow integral roll loop.
    pub fn press(cfg: &SimConfig, calib: &ForceCalibration, force_n: f64) -> Result<Self, Fault> {
        let cell = SimCell::new(cfg.clone()).map_err(|_| Fault::Controller)?;
        let geometry = *cell.geometry();
        let xy = [cfg.site.pad_origin_m[0] + 0.05, cfg.site.pad_origin_m[1] + 0.05];
        let period = secs_to_nanos(cfg.control_period_s);
        let mut fx = Self { cell, geometry, calib: calib.clone(), xy, tcp_z: 0.0, period, theta: 0.0 };
        // Descend at 1 cm/s from 1 cm above the surface until the FSR reads contact.
        let mut interference = -0.01;
        let mut pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
        fx.move_to(&pose, 0.05)?;
        loop {
            interference += 0.01 * nanos_to_secs(period);
            if interference > 0.03 {
                return Err(Fault::NoContact);
            }
            pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
            if fx.servo_cycle(&pose)? > 0.8 {
                break;
            }
        }
        fx.tcp_z = pose.position.z;
        // Press with an integral law on the roll (slow, well damped at every force level).
        let mut f = fx.read_force()?;
        for _ in 0..4000 {
            fx.theta = (fx.theta + 6e-5 * (force_n - f)).clamp(-0.3, 0.5);
            f = fx.step(fx.theta)?;
        }
        Ok(fx)
    }

    fn read_force(&mut self) -> Result<f64, Fault> {
        let s = self.cell.read_force().map_err(|_| Fault::Controller)?;
        Ok(self.calib.newtons(s.adc))
    }

    fn servo_cycle(&mut self, pose: &Pose) -> Result<f64, Fault> {
        self.cell.servo(pose).map_err(|_| Fault::Controller)?;
        let t = self.cell.now() + self.period;
        self.cell.sleep_until(t);
        self.read_force()
    }

    fn move_to(&mut self, goal: &Pose, speed: f64) -> Result<(), Fault> {
        let mut p = self.cell.read_state().map_err(|_| Fault::Controller)?.tcp;
        let step = speed * nanos_to_secs(self.period);
        loop {
            let d = goal.position - p.position;
            if d.norm() <= step {
                self.servo_cycle(goal)?;
                return Ok(());
            }
            p = Pose::new(p.position + d * (step / d.norm()), goal.orientation);
            self.servo_cycle(&p)?;
        }
    }

    /// Commands roll `theta` (face kept over the site point, TCP height fixed) for one cycle; returns the
    /// calibrated force measured after it.
    pub fn step(&mut self, theta: f64) -> Result<f64, Fault> {
        let p = self.geometry.tcp_pose_for_sponge(self.xy, 0.0, theta);
        let pose = Pose::new(Vector3::new(p.position.x, p.position.y, self.tcp_z), p.orientation);
        self.theta = theta;
        self.servo_cycle(&pose)
    }
}

/// Duration of the calibration's 0..25 N ramp, s (see [`embedded_calibration`]).
pub const CALIBRATION_RAMP_S: f64 = 25.0;

/// The embedded sensor's calibration table from the characterisation test (force in, counts out),
/// thinned to a monotone table for [`ForceCalibration`].
pub fn embedded_calibration(cfg: &SimConfig) -> Result<(ForceCalibration, Vec<(f64, f64)>), IdentifyError> {
    // The paper's test ramps 0..25 N over 250 s; the FSR's conductance creeps with the time it has been loaded
    // (about +2 % per decade of seconds), so a table from that slow ramp carries the creep of ~100 s of load
    // at working forces, while a swab loads the sensor for ~5-20 s: the loop would then push ~2 % (0.3 N at
    // 12 N) past the reference. The calibration ramp runs at the swab's time scale instead (25 s).
    let opts =
        CharacterizeOptions { duration_s: CALIBRATION_RAMP_S, sample_rate_hz: 100.0, ..Default::default() };
    let rows = characterize(cfg, &opts)?;
    // Bin by force (0.5 N bins), average counts: noise-free enough to be strictly increasing above contact.
    // An unloaded sensor reads 0 counts (no conductance): the table starts there so "no contact" is in range.
    let mut table: Vec<(f64, f64)> = vec![(0.0, 0.0)];
    let mut bin = 0.0;
    while bin < 25.0 {
        let sel: Vec<_> = rows.iter().filter(|r| r.force_n >= bin && r.force_n < bin + 0.5).collect();
        if !sel.is_empty() {
            let adc = sel.iter().map(|r| r.embedded_adc as f64).sum::<f64>() / sel.len() as f64;
            let f = sel.iter().map(|r| r.force_n).sum::<f64>() / sel.len() as f64;
            if table.last().is_none_or(|&(a, _)| adc > a + 0.5) {
                table.push((adc, f));
            }
        }
        bin += 0.5;
    }
    let cal = ForceCalibration::new(&table).map_err(|e| IdentifyError::Calibration(e.to_string()))?;
    Ok((cal, table))
}

/// One operating point's logged run.
#[derive(Debug, Clone)]
pub struct ExcitationRun {
    pub force_n: f64,
    pub wetness: f64,
    /// Measured force and the roll commanded after it, per cycle.
    pub f: Vec<f64>,
    pub theta: Vec<f64>,
}

impl ExcitationRun {
    /// States x_k and inputs u_k = theta_k - theta_{k-1}, as the force law sees them (`cell::force`).
    pub fn states_inputs(&self) -> (Vec<f64>, Vec<f64>) {
        let n = self.f.len();
        let mut st = ForceState::at_rest(self.f[0], self.theta[0]);
        let mut xs = Vec::with_capacity(n * NX);
        let mut us = Vec::with_capacity(n);
        for k in 1..n {
            st.push(self.f[k], self.theta[k - 1]);
            xs.extend_from_slice(st.x());
            us.push(self.theta[k] - self.theta[k - 1]);
        }
        us.pop(); // inputs between consecutive states only
        (xs, us)
    }
}

/// Runs the PRBS excitation at one operating point.
pub fn excite(
    sim: &SimConfig,
    calib: &ForceCalibration,
    force_n: f64,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    let mut sc = sim.clone();
    sc.tool.initial_wetness = wetness;
    sc.seed = seed;
    let run_err = |fault| IdentifyError::Run { force_n, wetness, fault };
    let mut fx = ContactFixture::press(&sc, calib, force_n).map_err(run_err)?;
    let cycles = (cfg.excitation_s / sc.control_period_s) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    let (mut f, mut theta) = (Vec::with_capacity(cycles), Vec::with_capacity(cycles));
    let mut base = fx.theta;
    let mut level = 0.0;
    let mut fk = fx.step(base).map_err(run_err)?;
    for k in 0..cycles {
        if k % cfg.prbs_hold_cycles.max(1) as usize == 0 {
            level = if rng.random_bool(0.5) { cfg.prbs_amplitude_rad } else { -cfg.prbs_amplitude_rad };
        }
        base += 1e-5 * (force_n - fk);
        let th = base + level;
        f.push(fk);
        theta.push(th);
        fk = fx.step(th).map_err(run_err)?;
    }
    Ok(ExcitationRun { force_n, wetness, f, theta })
}

/// Runs one closed-loop sweep (module doc, step 2) at sponge wetness `wetness`: pressed at the middle of the
/// span, the roll follows an integral force loop whose set-point is a multi-sine over
/// `cfg.sweep_range_n` (seeded phases), with the PRBS added to the roll — the excitation spans the operating
/// range in force, roll and rate, as the paper's demonstrations do, instead of perturbing single points.
pub fn excite_sweep(
    sim: &SimConfig,
    calib: &ForceCalibration,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    let [lo, hi] = cfg.sweep_range_n;
    if !(cfg.sweep_period_s.is_finite() && cfg.sweep_period_s > 0.0 && hi > lo) {
        return Err(IdentifyError::Config(format!(
            "sweep_period_s {} must be positive and sweep_range_n {:?} increasing",
            cfg.sweep_period_s, cfg.sweep_range_n
        )));
    }
    let mid = 0.5 * (lo + hi);
    let half = 0.5 * (hi - lo);
    let mut sc = sim.clone();
    sc.tool.initial_wetness = wetness;
    sc.seed = seed;
    let run_err = |fault| IdentifyError::Run { force_n: mid, wetness, fault };
    let mut fx = ContactFixture::press(&sc, calib, mid).map_err(run_err)?;
    let dt = sc.control_period_s;
    let cycles = (cfg.excitation_s / dt) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    // Multi-sine amplitudes falling with frequency, normalised to 20 % of the half-span; the triangle takes
    // the other 80 %, so the set-point stays inside the span.
    let weights: Vec<f64> = (0..cfg.sweep_hz.len()).map(|i| 1.0 / (1.0 + i as f64)).collect();
    let wsum: f64 = weights.iter().sum::<f64>().max(1e-12);
    let phases: Vec<f64> =
        cfg.sweep_hz.iter().map(|_| rng.random_range(0.0..std::f64::consts::TAU)).collect();
    let tri_phase: f64 = rng.random_range(0.0..1.0);
    let wave = |t: f64| -> f64 {
        let ph = (t / cfg.sweep_period_s + tri_phase).rem_euclid(1.0);
        let tri = if ph < 0.5 { -1.0 + 4.0 * ph } else { 3.0 - 4.0 * ph };
        let sines = cfg
            .sweep_hz
            .iter()
            .zip(&weights)
            .zip(&phases)
            .map(|((hz, w), ph)| w * (std::f64::consts::TAU * hz * t + ph).sin())
            .sum::<f64>()
            / wsum;
        0.8 * tri + 0.2 * sines
    };
    let offset = wave(0.0);
    let (mut f, mut theta) = (Vec::with_capacity(cycles), Vec::with_capacity(cycles));
    let mut base = fx.theta;
    let mut level = 0.0;
    let mut fk = fx.step(base).map_err(run_err)?;
    for k in 0..cycles {
        let t = k as f64 * dt;
        // Fade in over 1 s from the pressed force (no set-point jump at the start).
        let fade = (t / 1.0).min(1.0);
        let sp = mid + half * (wave(t) - offset * (1.0 - fade));
        if k % cfg.prbs_hold_cycles.max(1) as usize == 0 {
            let a = cfg.sweep_prbs_amplitude_rad;
            level = if rng.random_bool(0.5) { a } else { -a };
        }
        base += cfg.sweep_loop_gain * (sp - fk);
        let th = base + level;
        f.push(fk);
        theta.push(th);
        fk = fx.step(th).map_err(run_err)?;
    }
    Ok(ExcitationRun { force_n: mid, wetness, f, theta })
}
