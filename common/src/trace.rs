//! What one cycle of a swab looks like on record: the phase the cell is in, which loop is in charge and the
//! row the loop writes per cycle. Shared by the agent (which writes it), recordings and the coordinator's
//! reports (which read it).

use serde::{Deserialize, Serialize};

/// Where in the swab the cell is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Phase {
    Transit,
    Approach,
    Align,
    Track,
    Retract,
    Faulted,
}

/// Which loop is in charge (the paper's force/position switch).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum ControlMode {
    Position,
    Force,
    Hybrid,
}

/// One cycle of a swab, as recorded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    pub t_s: f64,
    pub phase: Phase,
    pub mode: ControlMode,
    pub force_n: f64,
    pub force_ref_n: f64,
    pub roll_rad: f64,
    pub tcp: [f64; 3],
    /// Planned sponge position on the site (site frame), m.
    pub plan_xy: [f64; 2],
    pub region: usize,
    pub beta: f64,
    /// Pad centroid (site frame, m) and eq. D (m), when the pad sees contact.
    pub centroid: Option<[f64; 2]>,
    pub centroid_error_m: Option<f64>,
    pub fuzzy_en: Option<f64>,
    pub misaligned: bool,
    pub unstable: bool,
    /// Face tilt the centroid regulation holds on top of the force roll, rad (0 without regulation).
    pub tilt_rad: f64,
    /// Set-point lead along the motion, m (0 without regulation).
    pub lead_m: f64,
}
