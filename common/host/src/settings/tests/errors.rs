//! Errors a person can act on: valid values of an enum, "did you mean", every problem at once, ignored
//! single-underscore variables, ranges.

use super::*;

/// The small schema as a binary's settings: one range, and one check of the binary's own.
#[derive(Debug)]
struct DemoSettings {
    layered: Layered<Demo>,
}

impl BinarySettings for DemoSettings {
    type Values = Demo;
    const BINARY: &'static str = "demo";
    const LIMITS: &'static [Limit] = &[Limit::new("motor.max_speed", 0.0, 3.0, "m/s")];
    fn from_layered(layered: Layered<Demo>) -> Result<Self, SettingsError> {
        if layered.values.motor.name.is_empty() {
            return Err(layered.bad("motor.name", "must not be empty"));
        }
        Ok(DemoSettings { layered })
    }
    fn layered(&self) -> &Layered<Demo> {
        &self.layered
    }
}

fn detail_of(e: &SettingsError) -> &str {
    match e {
        SettingsError::BadValue { detail, .. } => detail,
        other => panic!("expected a bad value, got {other:?}"),
    }
}

#[test]
fn a_bad_enum_value_lists_the_valid_values_not_the_type() {
    let from_env = Layered::<Demo>::load(None, env(&[("SWAB__LOG__FORMAT", "fancy")])).unwrap_err();
    let (_d, p) = file("[log]\nformat = \"jsn\"\n");
    let from_file = Layered::<Demo>::load(Some(&p), Vec::new()).unwrap_err();
    for (e, given) in [(&from_env, "fancy"), (&from_file, "jsn")] {
        let d = detail_of(e);
        assert!(d.contains(&format!("`{given}`")) && d.contains("`full`") && d.contains("`compact`"), "{d}");
        assert!(!d.contains("LogFormat"), "the Rust type leaks: {d}");
    }
    assert_eq!(from_file.key(), Some("log.format"));
}

#[test]
fn a_misspelt_key_gets_the_nearest_known_one_in_its_own_spelling() {
    let suggestion = |e: SettingsError| match e {
        SettingsError::UnknownKey { suggestion, .. } => suggestion,
        other => panic!("expected an unknown key, got {other:?}"),
    };
    let (_d, p) = file("[motor]\nmax_sped = 2.5\n");
    let e = Layered::<Demo>::load(Some(&p), Vec::new()).unwrap_err();
    assert!(e.to_string().contains("did you mean `motor.max_speed`?"), "{e}");
    assert_eq!(suggestion(e).as_deref(), Some("`motor.max_speed`"));
    let e = Layered::<Demo>::load(None, env(&[("SWAB__MOTOR__MAX_SPED", "2")])).unwrap_err();
    assert_eq!(
        suggestion(e).as_deref(),
        Some("SWAB__MOTOR__MAX_SPEED"),
        "an environment variable's spelling"
    );
    // The right name in the wrong section.
    let (_d, p) = file("[log]\nmax_speed = 2.5\n");
    let e = Layered::<Demo>::load(Some(&p), Vec::new()).unwrap_err();
    assert_eq!(suggestion(e).as_deref(), Some("`motor.max_speed`"));
    // A misspelt section.
    let (_d, p) = file("[moter]\nname = \"x\"\n");
    let e = Layered::<Demo>::load(Some(&p), Vec::new()).unwrap_err();
    assert_eq!(suggestion(e).as_deref(), Some("`motor`"), "the section is what is misspelt");
    // Nothing near: no guess.
    let (_d, p) = file("[motor]\ncolour = \"red\"\n");
    assert_eq!(suggestion(Layered::<Demo>::load(Some(&p), Vec::new()).unwrap_err()), None);
}

#[test]
fn every_problem_of_the_layers_is_reported_at_once() {
    let (_d, p) = file(
        "[motor]\nmax_sped = 2.5\nenabled = \"perhaps\"\nname = \"\"\nmax_speed = 250\n\n[log]\nformat = \"fancy\"\n",
    );
    let e = load_from::<DemoSettings>(Some(&p), env(&[("SWAB__MOTR__NAME", "x")]), Vec::new()).unwrap_err();
    let SettingsError::Several(all) = &e else { panic!("expected several problems, got {e:?}") };
    let keys: Vec<&str> = all.iter().filter_map(|e| e.key()).collect();
    // The file's unknown key, the environment's, the bad boolean and enum (in the order `config` meets
    // them), the range, then the binary's own check on what loaded.
    assert_eq!(keys.len(), 6, "{e}");
    for k in ["motor.max_sped", "motr.name", "motor.enabled", "log.format", "motor.max_speed", "motor.name"] {
        assert!(keys.contains(&k), "{k} missing from {keys:?}");
    }
    let text = e.to_string();
    assert!(text.starts_with("6 problems with the settings:\n  1. "), "{text}");
    assert!(text.contains("250 is outside its range, 0 to 3 m/s"), "{text}");
    // A key refused by the loader is not refused again by the binary's check of its replaced value.
    let (_d, p) = file("[motor]\nname = 5\nmax_speed = [1]\n");
    let e = load_from::<DemoSettings>(Some(&p), Vec::new(), Vec::new()).unwrap_err();
    assert_eq!(e.key(), Some("motor.max_speed"), "a number is a fine name; a list is no speed: {e}");
}

#[test]
fn ranges_are_checked_at_load_naming_the_source_and_nan_is_refused() {
    let e =
        load_from::<DemoSettings>(None, env(&[("SWAB__MOTOR__MAX_SPEED", "250")]), Vec::new()).unwrap_err();
    assert_eq!(e.key(), Some("motor.max_speed"));
    assert!(matches!(&e, SettingsError::BadValue { origin: Origin::Env { .. }, .. }), "{e}");
    assert_eq!(detail_of(&e), "250 is outside its range, 0 to 3 m/s");
    for bad in ["NaN", "inf", "-0.5"] {
        let e =
            load_from::<DemoSettings>(None, env(&[("SWAB__MOTOR__MAX_SPEED", bad)]), Vec::new()).unwrap_err();
        assert_eq!(e.key(), Some("motor.max_speed"), "{bad}: {e}");
    }
    for ok in ["0", "3", "2.25"] {
        let s = load_from::<DemoSettings>(None, env(&[("SWAB__MOTOR__MAX_SPEED", ok)]), Vec::new()).unwrap();
        assert_eq!(s.values().motor.max_speed, ok.parse::<f64>().unwrap());
    }
    assert_eq!(limit_gaps(&Demo::default(), DemoSettings::LIMITS), Vec::<String>::new());
    assert_eq!(limit_gaps(&Demo::default(), &[]), ["motor.max_speed has no range"]);
    assert_eq!(
        limit_gaps(
            &Demo::default(),
            &[Limit::new("motor.max_speed", 0.0, 3.0, "m/s"), Limit::new("motor.x", 0.0, 1.0, "")]
        ),
        ["limit motor.x names no setting"]
    );
    assert_eq!(
        limits_table(DemoSettings::LIMITS),
        "| setting | range | unit |\n|---|---|---|\n| `motor.max_speed` | 0 to 3 | m/s |\n"
    );
}

#[test]
fn single_underscore_variables_that_look_like_settings_are_warned_about() {
    let l = Layered::<Demo>::load(
        None,
        env(&[("SWAB_MOTOR_MAX_SPEED", "2"), ("SWAB_LOG_COLOUR", "x"), ("SWAB_REQUIRE_ZENOHD", "1")]),
    )
    .unwrap();
    assert_eq!(l.values.motor.max_speed, 1.5, "ignored, as before");
    let w = l.warnings();
    assert_eq!(w.len(), 2, "{w:?}");
    assert!(
        w[0].contains("SWAB_MOTOR_MAX_SPEED") && w[0].contains("did you mean SWAB__MOTOR__MAX_SPEED?"),
        "{w:?}"
    );
    assert!(w[1].contains("SWAB_LOG_COLOUR") && w[1].contains("[log]"), "{w:?}");
    assert!(
        l.render().contains("# warning: environment variable SWAB_MOTOR_MAX_SPEED is ignored"),
        "{}",
        l.render()
    );
}
