//! Physical sanity of the simulated cell, with numbers: contact, compression, wetness, centroid drift,
//! distortion, protective stop, pad.

use swab_agent::hal::{secs_to_nanos, Arm, ArmError, Clock, ForceCell, PressurePad, SafetyMode, PAD_CELLS};
use swab_agent::sim::pad::{cell_centre, PAD_PITCH_M};
use swab_agent::sim::{SimCell, SimConfig, ToolGeometry};

/// Drives the face of the (rigid) tool through straight-line moves, one servo target per control tick.
struct Rig {
    cell: SimCell,
    geometry: ToolGeometry,
    t: f64,
    period: f64,
    xy: [f64; 2],
    depth: f64,
    roll: f64,
}

impl Rig {
    fn new(cfg: SimConfig) -> Self {
        let centre = [cfg.site.pad_origin_m[0] + 0.05, cfg.site.pad_origin_m[1] + 0.05];
        let period = cfg.control_period_s;
        let cell = SimCell::new(cfg).expect("valid config");
        let geometry = *cell.geometry();
        Self { cell, geometry, t: 0.0, period, xy: centre, depth: -0.03, roll: 0.0 }
    }

    fn centre(&self) -> [f64; 2] {
        let o = self.cell.config().site.pad_origin_m;
        [o[0] + 0.05, o[1] + 0.05]
    }

    /// Moves linearly to (xy, depth, roll) over `secs`, calling `observe` after every tick.
    fn go(&mut self, xy: [f64; 2], depth: f64, roll: f64, secs: f64, mut observe: impl FnMut(&mut SimCell)) {
        let n = (secs / self.period).round().max(1.0) as usize;
        let (x0, d0, r0) = (self.xy, self.depth, self.roll);
        for k in 1..=n {
            let u = k as f64 / n as f64;
            let p = [x0[0] + u * (xy[0] - x0[0]), x0[1] + u * (xy[1] - x0[1])];
            let target = self.geometry.tcp_pose_for_sponge(p, d0 + u * (depth - d0), r0 + u * (roll - r0));
            self.t += self.period;
            self.cell.sleep_until(secs_to_nanos(self.t));
            let _ = self.cell.servo(&target);
            observe(&mut self.cell);
        }
        self.xy = xy;
        self.depth = depth;
        self.roll = roll;
    }

    /// Servos `pose(u)` for u from 1/n to 1 over `secs` (for moves the face-based `go` cannot express).
    fn tcp_path(&mut self, secs: f64, pose: impl Fn(f64) -> swab_agent::hal::Pose) {
        let n = (secs / self.period).round().max(1.0) as usize;
        for k in 1..=n {
            self.t += self.period;
            self.cell.sleep_until(secs_to_nanos(self.t));
            let _ = self.cell.servo(&pose(k as f64 / n as f64));
        }
    }

    fn hold(&mut self, secs: f64, observe: impl FnMut(&mut SimCell)) {
        self.go(self.xy, self.depth, self.roll, secs, observe);
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn zero_force_off_contact() {
    let mut rig = Rig::new(SimConfig::default());
    let mut adc = Vec::new();
    let mut max_cell = 0u16;
    let mut max_force: f64 = 0.0;
    // Hover 5 mm above the surface: no part of the tool touches it.
    let c = rig.centre();
    rig.go(c, -0.005, 0.0, 1.0, |_| {});
    rig.hold(2.0, |cell| {
        max_force = max_force.max(cell.truth().contact_force_n);
        adc.push(cell.read_force().expect("fsr").adc as f64);
        let frame = cell.read_frame().expect("pad");
        max_cell = max_cell.max(frame.cells.iter().flatten().copied().max().unwrap_or(0));
    });
    assert_eq!(max_force, 0.0, "true contact force must be exactly zero off contact");
    // Noise 2 counts (1 sigma) clipped at 0 plus drift of 0.3 counts/sqrt(s): the mean stays well under 5.
    assert!(mean(&adc) < 5.0, "FSR mean {} counts off contact", mean(&adc));
    // Pad noise floor 3 counts (1 sigma) over 256 cells x 200 frames: 6 sigma = 18 counts is never reached.
    assert!(max_cell <= 18, "pad cell read {max_cell} counts off contact");
    assert_eq!(rig.cell.truth().compression_m, 0.0);
}

#[test]
fn force_and_readings_are_monotone_in_compression() {
    let mut rig = Rig::new(SimConfig::default());
    let c = rig.centre();
    let mut rows = Vec::new();
    for i in 0..=10 {
        let depth = 0.004 * i as f64;
        rig.go(c, depth, 0.0, 0.5, |_| {});
        rig.hold(1.0, |_| {});
        let mut adc = Vec::new();
        let mut pad_sum = Vec::new();
        rig.hold(0.5, |cell| {
            adc.push(cell.read_force().unwrap().adc as f64);
            pad_sum.push(cell.read_frame().unwrap().cells.iter().flatten().map(|&v| v as f64).sum::<f64>());
        });
        let t = rig.cell.truth();
        rows.push((t.compression_m, t.contact_force_n, mean(&adc), mean(&pad_sum)));
    }
    // First touch: the sponge face is at the surface at depth 0 (gravity sag 0.4 mm presses lightly).
    assert!(rows[0].1 < 0.5, "force at zero interference {}", rows[0].1);
    for w in rows.windows(2) {
        let ((c0, f0, a0, p0), (c1, f1, a1, p1)) = (w[0], w[1]);
        assert!(c1 > c0 && f1 > f0, "compression/force not increasing: {:?} -> {:?}", w[0], w[1]);
        assert!(a1 > a0, "FSR mean ADC not increasing: {a0} -> {a1}");
        assert!(p1 > p0, "pad total not increasing: {p0} -> {p1}");
    }
    // Hardening: the secant stiffness dF/dc over the last step exceeds that of the first loaded step by 3x.
    let k_first = (rows[2].1 - rows[1].1) / (rows[2].0 - rows[1].0);
    let k_last = (rows[10].1 - rows[9].1) / (rows[10].0 - rows[9].0);
    assert!(k_last > 3.0 * k_first, "sponge must harden: {k_first} -> {k_last} N/m");
    // Series handle: at 40 mm interference most of it is handle bending, force = k_h w within 5% (sag, damping).
    let t = rig.cell.truth();
    let kh = 400.0;
    assert!(((t.contact_force_n - kh * t.handle_deflection_m) / t.contact_force_n).abs() < 0.05);
}

#[test]
fn wetness_lowers_stiffness_adds_mass_and_grows_with_contact() {
    let run = |wetness: f64, site: f64| {
        let mut cfg = SimConfig::default();
        cfg.tool.initial_wetness = wetness;
        cfg.site.site_wetness = site;
        let mut rig = Rig::new(cfg);
        let c = rig.centre();
        rig.go(c, 0.02, 0.0, 1.0, |_| {});
        let w0 = rig.cell.truth().absorbed_ml;
        rig.hold(10.0, |_| {});
        (rig.cell.truth(), w0)
    };
    let (dry, _) = run(0.0, 0.0);
    let (wet, _) = run(1.0, 0.0);
    // Softening 45% at full wetness: 500 -> 275 N/m exactly.
    assert!((dry.sponge_stiffness_n_per_m - 500.0).abs() < 1e-9);
    assert!((wet.sponge_stiffness_n_per_m - 275.0).abs() < 1e-9);
    assert!(
        wet.compression_m > 1.2 * dry.compression_m,
        "wet {} dry {}",
        wet.compression_m,
        dry.compression_m
    );
    assert!(wet.contact_force_n < dry.contact_force_n);
    // 6 ml at 1 g/ml on the tip.
    assert!((wet.tip_mass_kg - dry.tip_mass_kg - 0.006).abs() < 1e-12);
    assert!(wet.friction.0 < dry.friction.0);

    // Growth: dV/dt = rate * site * (1 - W); from W=0.25 over 10 s at rate 0.06 ml/s on a site of wetness 1:
    // V(10) - V(0) = (cap - V0)(1 - exp(-rate t / cap)) = 4.5 (1 - e^-0.1) = 0.428 ml.
    let (t, v0) = run(0.25, 1.0);
    let grown = t.absorbed_ml - v0;
    assert!((grown - 0.428).abs() < 0.02, "absorbed {grown} ml in 10 s");
    let (t_dry_site, v0) = run(0.25, 0.0);
    assert_eq!(t_dry_site.absorbed_ml, v0, "a dry site adds no liquid");
}

/// Mean position of the pad's raw-count-weighted centroid, base frame.
fn pad_centroid(cell: &mut SimCell) -> Option<[f64; 2]> {
    let frame = cell.read_frame().ok()?;
    let o = cell.config().site.pad_origin_m;
    let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
    for r in 0..PAD_CELLS {
        for c in 0..PAD_CELLS {
            let v = frame.cells[r][c] as f64;
            if v > 20.0 {
                let p = cell_centre(o, r, c);
                sx += v * p[0];
                sy += v * p[1];
                s += v;
            }
        }
    }
    (s > 0.0).then(|| [sx / s, sy / s])
}

#[test]
fn centroid_moves_against_the_direction_of_a_lateral_stroke() {
    let mut rig = Rig::new(SimConfig::default());
    let c = rig.centre();
    let start = [c[0], c[1] - 0.02];
    rig.go(start, -0.005, 0.0, 0.5, |_| {});
    rig.go(start, 0.026, 0.0, 1.0, |_| {});
    rig.hold(0.5, |_| {});
    // Stroke +y 4 cm at 1 cm/s, then back -y: skip the first second of each (stick phase and transition).
    let stroke = |rig: &mut Rig, to: [f64; 2]| {
        let (mut truth, mut pad) = (Vec::new(), Vec::new());
        let mut k = 0;
        rig.go(to, 0.026, 0.0, 4.0, |cell| {
            k += 1;
            if k > 500 {
                let t = cell.truth();
                truth.push(t.pressure_centre_xy.y - t.rigid_footprint_xy.y);
                if k % 5 == 0 {
                    if let Some(p) = pad_centroid(cell) {
                        pad.push(p[1] - t.rigid_footprint_xy.y);
                    }
                }
            }
        });
        (mean(&truth), mean(&pad))
    };
    let (up_truth, up_pad) = stroke(&mut rig, [c[0], c[1] + 0.02]);
    let (down_truth, down_pad) = stroke(&mut rig, start);
    // Footprint lag mu_k N / k_lat ~ 5 mm plus pivot h mu_k ~ 6 mm: the true centre trails by ~1 cm.
    assert!(up_truth < -0.006, "+y stroke: true centroid offset {up_truth}");
    assert!(down_truth > 0.006, "-y stroke: true centroid offset {down_truth}");
    // The pad sees it through 20% noise and 6.25 mm cells: at least half the true trail survives the mean.
    assert!(up_pad < 0.5 * up_truth, "+y stroke: pad centroid offset {up_pad} (truth {up_truth})");
    assert!(down_pad > 0.5 * down_truth, "-y stroke: pad centroid offset {down_pad} (truth {down_truth})");
    assert!(rig.cell.counters().slip_onsets >= 2, "each stroke starts with a stick-slip onset");
}

#[test]
fn rolling_too_far_under_pivot_distorts_the_tool() {
    // A: press straight down until the handle bends past the distortion deflection (40 mm, under the 60 mm
    // yield): no lateral drag, no pivot, the bend is elastic.
    let mut rig = Rig::new(SimConfig::default());
    let c = rig.centre();
    rig.go(c, 0.0, 0.0, 1.0, |_| {});
    rig.go(c, 0.056, 0.0, 3.0, |_| {});
    rig.hold(1.0, |_| {});
    let pressed = rig.cell.truth();
    assert!(pressed.handle_deflection_m > 0.04 && pressed.handle_deflection_m < 0.06);
    assert_eq!(rig.cell.counters().distortion_events, 0, "bending without pivot is elastic");
    assert_eq!(pressed.permanent_set_m, 0.0);

    // B: reach a similar bend by rolling at a fixed TCP: the sponge swings ~3.5 cm along the surface while
    // it presses, so it pivots at its friction limit and the handle distorts (the paper's failure mode).
    let mut rig = Rig::new(SimConfig::default());
    rig.go(c, 0.0, 0.0, 1.0, |_| {});
    let touch = rig.geometry.tcp_pose_for_sponge(c, 0.0, 0.0);
    let axis = ToolGeometry::roll_axis();
    rig.tcp_path(3.0, |u| touch.with_roll_increment(&axis, 0.45 * u));
    let rolled = touch.with_roll_increment(&axis, 0.45);
    rig.tcp_path(1.0, |_| rolled);
    let t = rig.cell.truth();
    assert!(t.roll_rad > 0.44, "roll {}", t.roll_rad);
    assert!(t.handle_deflection_m > 0.04, "deflection {}", t.handle_deflection_m);
    assert_eq!(rig.cell.counters().distortion_events, 1, "one event per excursion (re-armed on unload)");
    assert!((t.permanent_set_m - 0.002).abs() < 1e-12, "distortion leaves a 2 mm set: {}", t.permanent_set_m);

    // The set lifts the tip: the same path on a tool that cannot distort ends ~k_h x 2 mm = 0.8 N higher.
    let mut cfg = SimConfig::default();
    cfg.tool.distortion_deflection_m = 0.5;
    cfg.tool.yield_deflection_m = 0.9;
    let mut fresh = Rig::new(cfg);
    fresh.go(c, 0.0, 0.0, 1.0, |_| {});
    fresh.tcp_path(3.0, |u| touch.with_roll_increment(&axis, 0.45 * u));
    fresh.tcp_path(3.0, |_| rolled);
    rig.tcp_path(2.0, |_| rolled);
    let (f_distorted, f_fresh) = (rig.cell.truth().contact_force_n, fresh.cell.truth().contact_force_n);
    assert_eq!(fresh.cell.counters().distortion_events, 0);
    assert!(
        f_distorted < f_fresh - 0.5 && f_distorted > f_fresh - 1.2,
        "distorted {f_distorted} N vs fresh {f_fresh} N"
    );
}

#[test]
fn overload_latches_a_protective_stop_that_can_be_cleared_and_retracted() {
    let mut cfg = SimConfig::default();
    cfg.arm.protective_stop_force_n = 25.0;
    let mut rig = Rig::new(cfg);
    let c = rig.centre();
    rig.go(c, 0.0, 0.0, 1.0, |_| {});
    // Drive 10 cm into the surface at 2.5 cm/s: the force passes 25 N (~6.5 cm) on the way.
    rig.go(c, 0.10, 0.0, 4.0, |_| {});
    assert_eq!(rig.cell.counters().protective_stops, 1);
    let state = rig.cell.read_state().unwrap();
    assert_eq!(state.safety_mode, SafetyMode::ProtectiveStop);
    assert!(!state.safety_mode.allows_motion());
    let target = rig.geometry.tcp_pose_for_sponge(c, -0.01, 0.0);
    assert_eq!(rig.cell.servo(&target), Err(ArmError::Stopped));
    let f = rig.cell.truth().contact_force_n;
    // The stop decelerates with a 20 ms time constant (~0.5 mm more at 2.5 cm/s, ~0.2 N); at rest the
    // damping share of the crossing force (~2 N at 2.5 cm/s) is gone: the held force is 22-27 N.
    assert!(f > 22.0 && f < 27.0, "stopped near the crossing: {f} N");
    rig.cell.clear_stop().unwrap();
    rig.depth = rig.cell.truth().handle_deflection_m + rig.cell.truth().compression_m;
    rig.go(c, -0.01, 0.0, 2.0, |_| {});
    assert_eq!(rig.cell.read_state().unwrap().safety_mode, SafetyMode::Normal);
    assert_eq!(rig.cell.truth().contact_force_n, 0.0, "retracted after clearing");
    assert_eq!(rig.cell.counters().protective_stops, 1, "retracting out of overload does not re-trip");
}

#[test]
fn pad_integrates_the_footprint_and_honours_dead_cells_and_saturation() {
    let mut cfg = SimConfig::default();
    let c = [cfg.site.pad_origin_m[0] + 0.05, cfg.site.pad_origin_m[1] + 0.05];
    // The cell under the footprint centre is dead.
    let col = ((c[0] - cfg.site.pad_origin_m[0]) / PAD_PITCH_M) as usize;
    let row = ((c[1] - cfg.site.pad_origin_m[1]) / PAD_PITCH_M) as usize;
    cfg.pad.dead_cells = vec![(row, col)];
    // ~0.4 N per loaded cell reads ~1100 counts: a 800-count readout clips.
    cfg.pad.saturation_counts = 800;
    let mut rig = Rig::new(cfg);
    rig.go(c, 0.03, 0.0, 1.5, |_| {});
    rig.hold(0.5, |_| {});
    let t = rig.cell.truth();
    let total: f64 = rig.cell.true_cell_forces().iter().flatten().sum();
    // The 40 x 25 mm footprint lies inside the pad: the cells carry the whole contact force.
    assert!(
        (total - t.contact_force_n).abs() < 1e-9 * t.contact_force_n.max(1.0),
        "{total} vs {}",
        t.contact_force_n
    );
    let mut max_seen = 0;
    rig.hold(0.5, |cell| {
        let f = cell.read_frame().unwrap();
        assert_eq!(f.cells[row][col], 0, "dead cell reads 0");
        max_seen = max_seen.max(f.cells.iter().flatten().copied().max().unwrap());
    });
    assert_eq!(max_seen, 800, "loaded cells clip at the saturation value");
    // The loaded area: ~6 x 4 cells of 6.25 mm under a 40 x 25 mm footprint.
    let loaded = rig.cell.true_cell_forces().iter().flatten().filter(|&&f| f > 0.0).count();
    assert!((20..=42).contains(&loaded), "{loaded} cells loaded");
}

#[test]
fn arm_tracks_with_finite_bandwidth() {
    let mut rig = Rig::new(SimConfig::default());
    let z0 = rig.cell.read_state().unwrap().tcp.position.z;
    // A 10 mm step up (one target, held): 15 Hz, zeta 0.85: 10-90% rise ~ 20 ms, settled by 150 ms.
    let mut target = rig.cell.read_state().unwrap().tcp;
    target.position.z += 0.01;
    let mut z = Vec::new();
    for k in 1..=100 {
        rig.t += rig.period;
        rig.cell.sleep_until(secs_to_nanos(rig.t));
        rig.cell.servo(&target).unwrap();
        z.push((k, rig.cell.read_state().unwrap().tcp.position.z - z0));
    }
    assert!(z[0].1.abs() < 1e-12 && z[1].1.abs() < 1e-12, "latency: no motion in the first two ticks");
    let rise_90 = z.iter().find(|(_, dz)| *dz > 0.009).map(|(k, _)| *k).unwrap();
    assert!((8..=25).contains(&rise_90), "90% at tick {rise_90}");
    let peak = z.iter().map(|(_, dz)| *dz).fold(0.0, f64::max);
    assert!(peak < 0.0102, "overshoot {peak}");
    assert!((z[99].1 - 0.01).abs() < 5e-5);
}
