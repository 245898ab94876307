//! The physical range of every numeric setting of `swab-agent`, checked at load
//! ([`swab_host::settings::Limit`]); `docs/configuration.md` lists them (a test keeps the two equal).
//!
//! Where the ranges come from: the paper's cell (a UR5e; an FSR characterised from 0 to 25 N on a texture
//! analyser, paper §"Sensor characterisation"), the 500 Hz control loop (one cycle is 2 ms), the sensors'
//! rates (FSR 1 kHz, pad 100 Hz: one frame per 5 cycles) and the UR5e's data sheet (TCP speed up to 1 m/s,
//! wrist joints up to 180 deg/s = pi rad/s, reach 850 mm from the shoulder, 163 mm above the base).

use swab_host::settings::Limit;

const MAX_PREVIEW: f64 = swab_common::control::MAX_PREVIEW_HORIZON as f64;

pub(super) const LIMITS: &[Limit] = &[
    Limit::new("agent.queue_capacity", 1.0, 10_000.0, "tasks"),
    Limit::new("hardware.serial_baud", 9_600.0, 4_000_000.0, "baud"),
    // The FSR is characterised to 25 N: a limit above it trusts counts nothing has calibrated.
    Limit::new("safety.max_force_n", 1.0, 25.0, "N"),
    Limit::new("safety.max_roll_rad", 0.01, 1.2, "rad"),
    Limit::new("safety.max_roll_rate_rad_s", 0.01, std::f64::consts::PI, "rad/s"),
    Limit::new("safety.max_tcp_speed_m_s", 0.001, 1.0, "m/s"),
    Limit::new("safety.workspace_min_m", -1.0, 1.0, "m"),
    Limit::new("safety.workspace_max_m", -1.0, 1.0, "m"),
    // A loop blind for over a second is not closed, whatever the link; a cell emulated over sockets and
    // ptys on a loaded machine needs up to half a second (the commissioning test). The pad's floor is its
    // frame period. The defaults (3, 3, 15) are what a real cell runs with.
    Limit::new("safety.max_arm_staleness_cycles", 1.0, 500.0, "cycles"),
    Limit::new("safety.max_fsr_staleness_cycles", 1.0, 500.0, "cycles"),
    Limit::new("safety.max_pad_staleness_cycles", 5.0, 500.0, "cycles"),
    Limit::new("safety.max_saturated_cycles", 1.0, 5_000.0, "cycles"),
    Limit::new("safety.mismatch_window", 10.0, 5_000.0, "cycles"),
    Limit::new("safety.max_mean_prediction_error_n", 0.1, 25.0, "N"),
    Limit::new("safety.retract_speed_m_s", 0.005, 0.25, "m/s"),
    Limit::new("safety.retract_distance_m", 0.005, 0.3, "m"),
    Limit::new("timings.status_period_ms", 10.0, 60_000.0, "ms"),
    Limit::new("timings.outbox_retry_ms", 10.0, 60_000.0, "ms"),
    Limit::new("timings.bundle_poll_ms", 100.0, 3_600_000.0, "ms"),
    Limit::new("timings.reconcile_timeout_ms", 100.0, 60_000.0, "ms"),
    Limit::new("timings.query_timeout_ms", 100.0, 60_000.0, "ms"),
    // Under the systemd unit's TimeoutStopSec (60 s), with room for the retract and the flush.
    Limit::new("timings.stop_timeout_ms", 1.0, 50_000.0, "ms"),
    Limit::new("timings.stop_flush_ms", 1.0, 30_000.0, "ms"),
    // Below the Zenoh lease (10 s).
    Limit::new("timings.offer_recheck_ms", 100.0, 10_000.0, "ms"),
    // Identification: `identify::check_config`'s own bounds where it has them.
    Limit::new("identify.forces_n", 0.5, 20.0, "N"),
    Limit::new("identify.wetness", 0.0, 1.0, "fraction"),
    Limit::new("identify.excitation_s", 0.5, 600.0, "s"),
    Limit::new("identify.press_s", 0.5, 60.0, "s"),
    Limit::new("identify.relay_max_cycles", 500.0, 200_000.0, "cycles"),
    Limit::new("identify.sweep_runs", 0.0, 20.0, "runs"),
    Limit::new("identify.sweep_range_n", 0.5, 20.0, "N"),
    Limit::new("identify.sweep_period_s", 0.5, 60.0, "s"),
    // Below the 250 Hz Nyquist rate of the 500 Hz loop, and well below the arm's ~12 Hz bandwidth.
    Limit::new("identify.sweep_hz", 0.01, 10.0, "Hz"),
    Limit::new("identify.sweep_loop_gain", 0.0, 0.01, "rad/N/cycle"),
    Limit::new("identify.prbs_amplitude_rad", 0.0, 0.05, "rad"),
    Limit::new("identify.sweep_prbs_amplitude_rad", 0.0, 0.05, "rad"),
    Limit::new("identify.prbs_hold_cycles", 1.0, 500.0, "cycles"),
    Limit::new("identify.rbf_centres", 0.0, 64.0, "observables"),
    Limit::new("identify.q_force", 0.0, 1e6, "weight"),
    Limit::new("identify.q_integral", 0.0, 1e6, "weight"),
    Limit::new("identify.r_roll_increment", 1e-6, 1e9, "weight"),
    Limit::new("identify.q_lifted", 0.0, 1e3, "weight"),
    Limit::new("identify.max_roll_increment_rad", 1e-5, 0.05, "rad/cycle"),
    Limit::new("identify.preview_horizon", 0.0, MAX_PREVIEW, "control periods"),
    // A random seed: any value up to 2^53 (exact in the range check's f64).
    Limit::new("identify.seed", 0.0, 9_007_199_254_740_992.0, "seed"),
    Limit::new("identify.press_xy_m", -1.0, 1.0, "m"),
    // The force estimate (`cell::estimate`): its own checks (positive, gain_min <= 1 <= gain_max) within
    // the sensors' rates (a pad frame is 10 ms, an FSR sample 1 ms) and the FSR's 0 to 25 N.
    Limit::new("force_estimate.forgetting_s", 0.02, 60.0, "s"),
    Limit::new("force_estimate.prior_frames", 0.01, 1_000.0, "frames"),
    Limit::new("force_estimate.prior_force_n", 0.5, 25.0, "N"),
    Limit::new("force_estimate.gain_min", 0.1, 1.0, "gain"),
    Limit::new("force_estimate.gain_max", 1.0, 10.0, "gain"),
    Limit::new("force_estimate.max_offset_n", 0.01, 10.0, "N"),
    Limit::new("force_estimate.min_force_n", 0.1, 25.0, "N"),
    Limit::new("force_estimate.cell_floor_n", 0.0, 1.0, "N"),
    Limit::new("force_estimate.max_skew_s", 0.0005, 0.05, "s"),
];
