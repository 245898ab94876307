//! Algorithm 2 state machine: sign convention, hysteresis, correction interval, force modulation.
use std::f64::consts::FRAC_PI_2;
use swab_common::contact::{
    Centroid, Contact, ContactError, Decision, RegulationInput, Regulator, RegulatorConfig, RollAxis,
};

fn at(x: f64, y: f64) -> Contact {
    Contact::Touching(Centroid { x, y, total: 5.0 })
}

fn input(contact: Contact, axis: RollAxis, fuzzy_en: Option<f64>) -> RegulationInput {
    RegulationInput { contact, target: [0.05, 0.05], roll_axis_angle: axis.angle(), fuzzy_en }
}

/// Steps until the first non-zero roll correction (at most `limit` ticks).
fn first_correction(reg: &mut Regulator, inp: &RegulationInput, limit: usize) -> (usize, Decision) {
    for k in 1..=limit {
        let d = reg.step(inp).unwrap();
        if d.roll_correction != 0.0 {
            return (k, d);
        }
    }
    panic!("no correction within {limit} ticks");
}

#[test]
fn roll_sign_convention() {
    let cfg = RegulatorConfig::default();
    // Roll axis along site +y: positive roll lowers the +x edge, so a centroid 8 mm towards +x
    // needs a negative roll of gain x offset = 2 rad/m x 0.008 m = 0.016, clamped to 0.01.
    let mut reg = Regulator::new(cfg).unwrap();
    let (_, d) = first_correction(&mut reg, &input(at(0.058, 0.05), RollAxis::SiteY, None), 100);
    assert!(d.misaligned);
    assert_eq!(d.roll_correction, -cfg.max_roll_step);
    // Roll axis along site +x: positive roll lowers the -y edge; a centroid 7 mm towards +y needs
    // a positive roll, 2 x 0.007 = 0.014 -> clamped; 6.5 mm towards -y (over d_on) gives -0.013 -> -0.01.
    let mut reg = Regulator::new(cfg).unwrap();
    let (_, d) = first_correction(&mut reg, &input(at(0.05, 0.057), RollAxis::SiteX, None), 100);
    assert_eq!(d.roll_correction, cfg.max_roll_step);
    // Unclamped: gain 0.5 rad/m x 7 mm = 3.5 mrad, opposite sign for -x offset on the +y axis.
    let mut small = cfg;
    small.roll_gain = 0.5;
    let mut reg = Regulator::new(small).unwrap();
    let (_, d) = first_correction(&mut reg, &input(at(0.043, 0.05), RollAxis::SiteY, None), 100);
    assert!((d.roll_correction - 0.5 * 0.007).abs() < 1e-12, "{}", d.roll_correction);
    // An offset along the roll axis itself needs no roll: axis +y, offset +y.
    let mut reg = Regulator::new(small).unwrap();
    let inp = RegulationInput {
        contact: at(0.05, 0.058),
        target: [0.05, 0.05],
        roll_axis_angle: FRAC_PI_2,
        fuzzy_en: None,
    };
    for _ in 0..100 {
        let d = reg.step(&inp).unwrap();
        assert!(d.misaligned && d.roll_correction.abs() < 1e-15);
    }
}

#[test]
fn misalignment_hysteresis() {
    let mut reg = Regulator::new(RegulatorConfig::default()).unwrap();
    let axis = RollAxis::SiteY;
    // d_on = 6.25 mm, d_off = 3 mm.
    let seq = [
        (0.004, false),
        (0.007, true),
        (0.005, true),
        (0.0035, true),
        (0.0025, false),
        (0.005, false),
        (0.0063, true),
    ];
    for (k, (dx, want)) in seq.into_iter().enumerate() {
        let d = reg.step(&input(at(0.05 + dx, 0.05), axis, None)).unwrap();
        assert_eq!(d.misaligned, want, "step {k}, D = {dx}");
        assert!((d.d.unwrap() - dx).abs() < 1e-15);
    }
}

#[test]
fn correction_interval_follows_stability() {
    let cfg = RegulatorConfig::default();
    let mut reg = Regulator::new(cfg).unwrap();
    let count = |reg: &mut Regulator, fuzzy: Option<f64>, ticks: usize| {
        (0..ticks)
            .filter(|_| {
                reg.step(&input(at(0.06, 0.05), RollAxis::SiteY, fuzzy)).unwrap().roll_correction != 0.0
            })
            .count()
    };
    // Stable: one correction per 25 ticks.
    assert_eq!(count(&mut reg, Some(0.2), 500), 500 / cfg.interval_nominal as usize);
    // FuzzyEn over fuzzy_on: unstable, one per 5 ticks, and the path is smoothed.
    let d = reg.step(&input(at(0.06, 0.05), RollAxis::SiteY, Some(1.2))).unwrap();
    assert!(d.unstable && d.correction_interval == cfg.interval_unstable);
    assert_eq!(d.path_smoothing, cfg.smoothing_unstable);
    assert_eq!(count(&mut reg, Some(0.8), 500), 500 / cfg.interval_unstable as usize);
    // 0.8 is between fuzzy_off (0.7) and fuzzy_on: still unstable; 0.6 leaves; None keeps the state.
    let d = reg.step(&input(at(0.06, 0.05), RollAxis::SiteY, Some(0.6))).unwrap();
    assert!(!d.unstable && d.correction_interval == cfg.interval_nominal && d.path_smoothing == 0.0);
    let d = reg.step(&input(at(0.06, 0.05), RollAxis::SiteY, None)).unwrap();
    assert!(!d.unstable);
}

#[test]
fn force_factor_is_modulated_and_rate_limited() {
    let cfg = RegulatorConfig::default();
    let mut reg = Regulator::new(cfg).unwrap();
    // D = 8 mm: target factor 1 - 20 x (0.008 - 0.003) = 0.9, reached at 0.002 per tick in 50 ticks.
    let inp = input(at(0.058, 0.05), RollAxis::SiteY, None);
    let first = reg.step(&inp).unwrap();
    assert!((first.force_factor - 0.998).abs() < 1e-12);
    let mut d = first;
    for _ in 0..49 {
        let next = reg.step(&inp).unwrap();
        assert!((d.force_factor - next.force_factor).abs() <= cfg.force_factor_rate + 1e-15);
        d = next;
    }
    assert!((d.force_factor - 0.9).abs() < 1e-9, "{}", d.force_factor);
    // Far off: floored at min_force_factor.
    for _ in 0..500 {
        d = reg.step(&input(at(0.09, 0.05), RollAxis::SiteY, None)).unwrap();
    }
    assert!((d.force_factor - cfg.min_force_factor).abs() < 1e-12);
    // Contact lost: no roll, no D, factor ramps back to 1, misaligned cleared.
    let lost = input(Contact::None { total: 0.0 }, RollAxis::SiteY, None);
    for _ in 0..200 {
        d = reg.step(&lost).unwrap();
        assert!(d.roll_correction == 0.0 && d.d.is_none() && !d.in_contact && !d.misaligned);
    }
    assert_eq!(d.force_factor, 1.0);
}

#[test]
fn config_and_input_are_validated() {
    let mut c = RegulatorConfig::default();
    c.d_off = c.d_on;
    assert!(matches!(Regulator::new(c), Err(ContactError::InvalidParameter { name: "d_off", .. })));
    let mut c = RegulatorConfig::default();
    c.fuzzy_on = f64::NAN;
    assert!(matches!(Regulator::new(c), Err(ContactError::InvalidParameter { name: "fuzzy_on", .. })));
    let mut c = RegulatorConfig::default();
    c.interval_unstable = 30;
    assert!(matches!(
        Regulator::new(c),
        Err(ContactError::InvalidParameter { name: "interval_nominal", .. })
    ));
    let mut c = RegulatorConfig::default();
    c.min_force_factor = 0.0;
    assert!(matches!(
        Regulator::new(c),
        Err(ContactError::InvalidParameter { name: "min_force_factor", .. })
    ));
    let mut reg = Regulator::new(RegulatorConfig::default()).unwrap();
    let mut inp = input(at(0.06, 0.05), RollAxis::SiteY, Some(f64::INFINITY));
    assert!(matches!(reg.step(&inp), Err(ContactError::InvalidParameter { name: "fuzzy_en", .. })));
    inp.fuzzy_en = None;
    inp.target[1] = f64::NAN;
    assert!(matches!(reg.step(&inp), Err(ContactError::InvalidParameter { name: "target.y", .. })));
}
