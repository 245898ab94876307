//! Steps 1-2 of identification: the embedded FSR's calibration, the pressed-cell fixture and the PRBS and
//! sweep excitation runs.

use super::*;
use crate::cell::safety::Source;
use crate::hal::NANOS_PER_SEC;

/// A cell pressed into contact, driven one cycle at a time by an absolute roll (for identification and
/// the relay experiment). The TCP height is where contact was found; the face stays over `xy`.
///
/// With a [`Guard`] (a real cell), every command passes the safety envelope first, every measurement is
/// checked after the cycle, the roll increment is held to the envelope's roll-rate limit (what is logged is
/// what was sent), and a fault or the abort flag retracts the tool before the error is returned.
pub struct ContactFixture<H: Arm + ForceCell + Clock = SimCell> {
    pub cell: H,
    geometry: ToolGeometry,
    calib: ForceCalibration,
    xy: [f64; 2],
    tcp_z: f64,
    period: u64,
    /// The next cycle's deadline (guarded runs keep a fixed schedule on the wall clock).
    next: Nanos,
    guard: Option<Guard>,
    /// The guarded retract has run (it runs once: a second would find nothing to retract from).
    retracted: bool,
    pub theta: f64,
}

impl ContactFixture<SimCell> {
    /// Approaches at the pad centre of the simulated cell `cfg`, finds contact, and presses to `force_n`.
    pub fn press(cfg: &SimConfig, calib: &ForceCalibration, force_n: f64) -> Result<Self, Fault> {
        let mut bench = SimBench { sim: cfg.clone() };
        let cell = bench.hardware(None).map_err(|_| Fault::Controller)?;
        let press_cycles = (IdentifyConfig::default().press_s / cfg.control_period_s).round() as usize;
        Self::press_on(&bench, cell, calib, force_n, press_cycles)
    }
}

impl<H: Arm + ForceCell + Clock> ContactFixture<H> {
    /// Approaches the bench's press point at 5 cm/s from 1 cm above the surface, finds contact (the FSR
    /// reads 0.8 N), and presses to `force_n` for `press_cycles` with a slow integral roll loop.
    pub fn press_on<B: Bench<Hw = H>>(
        bench: &B,
        cell: H,
        calib: &ForceCalibration,
        force_n: f64,
        press_cycles: usize,
    ) -> Result<Self, Fault> {
        let geometry = bench.geometry();
        let xy = bench.press_xy();
        let period = secs_to_nanos(bench.control_period_s());
        let next = cell.now();
        let guard = bench.guard();
        let mut fx = Self {
            cell,
            geometry,
            calib: calib.clone(),
            xy,
            tcp_z: 0.0,
            period,
            next,
            guard,
            retracted: false,
            theta: 0.0,
        };
        if fx.guard.is_some() {
            fx.await_devices()?;
        }
        // Descend at 1 cm/s from 1 cm above the surface until the FSR reads contact.
        let mut interference = -0.01;
        let mut pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
        fx.move_to(&pose, 0.05)?;
        loop {
            interference += 0.01 * nanos_to_secs(period);
            if interference > 0.03 {
                return Err(fx.retract(Fault::NoContact));
            }
            pose = geometry.tcp_pose_for_sponge(xy, interference, 0.0);
            if fx.servo_cycle(&pose)? > 0.8 {
                break;
            }
        }
        fx.tcp_z = pose.position.z;
        // Press with an integral law on the roll (slow, well damped at every force level).
        let mut f = fx.read_force()?;
        for _ in 0..press_cycles {
            let theta = (fx.theta + 6e-5 * (force_n - f)).clamp(-0.3, 0.5);
            f = fx.step(theta)?;
        }
        Ok(fx)
    }

    /// Waits (at most 1 s) for the arm's and the FSR's first samples after the drivers connect; nothing
    /// moves meanwhile.
    fn await_devices(&mut self) -> Result<(), Fault> {
        let deadline = self.cell.now() + NANOS_PER_SEC;
        loop {
            match (self.cell.read_state(), self.cell.read_force()) {
                (Ok(_), Ok(_)) => return Ok(()),
                (arm, _) if self.cell.now() >= deadline => {
                    let sensor = if arm.is_err() { Source::Arm } else { Source::ForceCell };
                    return Err(Fault::Device { sensor });
                }
                _ => {
                    self.next = self.cell.now() + self.period;
                    self.cell.sleep_until(self.next);
                }
            }
        }
    }

    /// The hardware back, the tool left where it is (pressed).
    pub fn into_cell(self) -> H {
        self.cell
    }

    /// Lifts the tool off the surface through the envelope's retract (guarded runs) and returns the
    /// hardware; an unguarded run's hardware comes back as it is.
    pub fn lift(mut self) -> H {
        if self.guard.is_some() {
            // The envelope's retract runs from a latched fault; this one only ends the run.
            self.retract_logged(Fault::Aborted, false);
        }
        self.cell
    }

    fn read_force(&mut self) -> Result<f64, Fault> {
        match self.cell.read_force() {
            Ok(s) => Ok(self.calib.newtons(s.adc)),
            Err(_) => Err(self.retract(Fault::Device { sensor: Source::ForceCell })),
        }
    }

    fn servo_cycle(&mut self, pose: &Pose) -> Result<f64, Fault> {
        let Some(guard) = &mut self.guard else {
            // The simulated bench: the paper's open excitation, on virtual time.
            self.cell.servo(pose).map_err(|_| Fault::Controller)?;
            let t = self.cell.now() + self.period;
            self.cell.sleep_until(t);
            return self.read_force();
        };
        if guard.aborted() {
            return Err(self.retract(Fault::Aborted));
        }
        let target = match guard.envelope.check_command(pose) {
            Ok(p) => p,
            Err(f) => return Err(self.retract(f)),
        };
        if self.cell.servo(&target).is_err() {
            return Err(self.retract(Fault::Device { sensor: Source::Arm }));
        }
        self.next = (self.next + self.period).max(self.cell.now());
        self.cell.sleep_until(self.next);
        let (sample, state) = match (self.cell.read_force(), self.cell.read_state()) {
            (Ok(s), Ok(a)) => (s, a),
            (Err(_), _) => return Err(self.retract(Fault::Device { sensor: Source::ForceCell })),
            (_, Err(_)) => return Err(self.retract(Fault::Device { sensor: Source::Arm })),
        };
        let force_n = self.calib.newtons(sample.adc);
        let obs = crate::cell::safety::Observation {
            now: self.cell.now(),
            tcp: state.tcp,
            arm_stamp: state.stamp,
            safety_mode: state.safety_mode,
            force_n,
            force_stamp: sample.stamp,
            pad_stamp: None,
        };
        let checked = self.guard.as_mut().map(|g| g.envelope.check_observation(&obs));
        match checked {
            Some(Err(f)) => Err(self.retract(f)),
            _ => Ok(force_n),
        }
    }

    /// Latches `fault` and drives the envelope's retract (straight up at bounded speed, roll eased back)
    /// to its end; a protective stop when it has no trusted pose to retract from or the arm refuses a
    /// target. Returns `fault`. Unguarded (the simulated bench): nothing moves, the fault is returned.
    fn retract(&mut self, fault: Fault) -> Fault {
        self.retract_logged(fault, true)
    }

    fn retract_logged(&mut self, fault: Fault, log: bool) -> Fault {
        let Some(guard) = &mut self.guard else { return fault };
        if std::mem::replace(&mut self.retracted, true) {
            return guard.envelope.fault().unwrap_or(fault);
        }
        guard.envelope.latch(fault);
        let (plant, cell) = (guard.plant.clone(), guard.cell.clone());
        if log {
            tracing::warn!(%plant, %cell, task = "identify", %fault, "identification run stopped: retracting");
        }
        let mut moved = false;
        while let Some(p) = guard.envelope.retract_target() {
            if self.cell.servo(&p).is_err() {
                moved = false;
                break;
            }
            moved = true;
            self.next = (self.next + self.period).max(self.cell.now());
            self.cell.sleep_until(self.next);
        }
        if !moved {
            let _ = self.cell.protective_stop();
            tracing::error!(%plant, %cell, task = "identify", %fault, "no retract possible: protective stop");
        }
        fault
    }

    fn move_to(&mut self, goal: &Pose, speed: f64) -> Result<(), Fault> {
        let mut p = match self.cell.read_state() {
            Ok(s) => s.tcp,
            Err(_) => return Err(self.retract(Fault::Device { sensor: Source::Arm })),
        };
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
    /// calibrated force measured after it. Guarded, the increment is held to the envelope's roll-rate limit
    /// and [`theta`](Self::theta) is the roll actually sent.
    pub fn step(&mut self, theta: f64) -> Result<f64, Fault> {
        let theta = match &self.guard {
            Some(g) => {
                let max = g.envelope.config().max_roll_rate_rad_s * nanos_to_secs(self.period);
                self.theta + (theta - self.theta).clamp(-max, max)
            }
            None => theta,
        };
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

/// Runs the PRBS excitation at one operating point of the simulated cell.
pub fn excite(
    sim: &SimConfig,
    calib: &ForceCalibration,
    force_n: f64,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    excite_on(&mut SimBench { sim: sim.clone() }, calib, force_n, wetness, cfg, seed)
}

/// Presses the bench's cell for one run at `force_n` and `wetness` (the sponge the bench sets, or the
/// operator's on a real cell); a fault ends it as [`IdentifyError::Run`].
fn press_for<B: Bench>(
    bench: &mut B,
    calib: &ForceCalibration,
    force_n: f64,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ContactFixture<B::Hw>, IdentifyError> {
    let hw = bench.hardware(Some((wetness, seed)))?;
    let press_cycles = (cfg.press_s / bench.control_period_s()).round() as usize;
    ContactFixture::press_on(bench, hw, calib, force_n, press_cycles).map_err(|fault| IdentifyError::Run {
        force_n,
        wetness,
        fault,
    })
}

/// Runs the PRBS excitation at one operating point on `bench`.
pub fn excite_on<B: Bench>(
    bench: &mut B,
    calib: &ForceCalibration,
    force_n: f64,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    let run_err = |fault| IdentifyError::Run { force_n, wetness, fault };
    let mut fx = press_for(bench, calib, force_n, wetness, cfg, seed)?;
    let cycles = (cfg.excitation_s / bench.control_period_s()) as usize;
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
        f.push(fk);
        fk = fx.step(base + level).map_err(run_err)?;
        theta.push(fx.theta);
    }
    bench.give_back(fx.lift());
    Ok(ExcitationRun { force_n, wetness, f, theta })
}

/// Runs one closed-loop sweep on the simulated cell ([`excite_sweep_on`]).
pub fn excite_sweep(
    sim: &SimConfig,
    calib: &ForceCalibration,
    wetness: f64,
    cfg: &IdentifyConfig,
    seed: u64,
) -> Result<ExcitationRun, IdentifyError> {
    excite_sweep_on(&mut SimBench { sim: sim.clone() }, calib, wetness, cfg, seed)
}

/// Runs one closed-loop sweep (module doc, step 2) at sponge wetness `wetness`: pressed at the middle of the
/// span, the roll follows an integral force loop whose set-point is a multi-sine over
/// `cfg.sweep_range_n` (seeded phases), with the PRBS added to the roll — the excitation spans the operating
/// range in force, roll and rate, as the paper's demonstrations do, instead of perturbing single points.
pub fn excite_sweep_on<B: Bench>(
    bench: &mut B,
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
    let run_err = |fault| IdentifyError::Run { force_n: mid, wetness, fault };
    let mut fx = press_for(bench, calib, mid, wetness, cfg, seed)?;
    let dt = bench.control_period_s();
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
        f.push(fk);
        fk = fx.step(base + level).map_err(run_err)?;
        theta.push(fx.theta);
    }
    bench.give_back(fx.lift());
    Ok(ExcitationRun { force_n: mid, wetness, f, theta })
}
