//! Alignment (phase 1): force control with the TCP held where contact was found. The force reference
//! ramps smoothly (cosine) from the contact force to the target over `align_ramp_s`; once the force has
//! stayed within `align_tolerance_n` of the target for `align_dwell_s`, the desired centroid C* is fixed
//! from the dwell's pad frames and tracking begins. Past `align_timeout_s` it is a fault.

use super::track::Track;
use super::{ControlMode, Cx, Measured, Next, PhaseState, RowControl, Setup};
use crate::cell::safety::Fault;
use crate::hal::CellHardware;
use swab_common::trace::Phase;

/// Alignment's state.
pub(super) struct Align {
    /// TCP height held from contact, m.
    tcp_z: f64,
    /// Force at first contact, N: where the ramp starts.
    contact_f: f64,
    /// Time the force has stayed in the band, s.
    dwell_s: f64,
}

impl Align {
    pub fn new(tcp_z: f64, contact_f: f64) -> Self {
        Self { tcp_z, contact_f, dwell_s: 0.0 }
    }

    /// The reference at `elapsed` s into the phase and its rate: a smooth (cosine) ramp from the contact
    /// force to the target over `align_ramp_s`, then the target.
    fn reference(&self, s: &Setup, elapsed: f64) -> (f64, f64) {
        use std::f64::consts::PI;
        let (from, to) = (self.contact_f, s.align_target());
        let ramp = (elapsed / s.cfg.align_ramp_s).min(1.0);
        let w = 0.5 - 0.5 * (PI * ramp).cos();
        let r_dot =
            if ramp < 1.0 { (to - from) * 0.5 * PI * (PI * ramp).sin() / s.cfg.align_ramp_s } else { 0.0 };
        (from + (to - from) * w, r_dot)
    }

    pub fn cycle<H: CellHardware>(
        &mut self,
        cx: &mut Cx<'_>,
        hw: &mut H,
        m: &Measured,
    ) -> Result<Next, Fault> {
        let s = cx.setup;
        let (dt, elapsed) = (s.dt(), cx.elapsed);
        let target = s.align_target();
        let ramp = (elapsed / s.cfg.align_ramp_s).min(1.0);
        let (r, r_dot) = self.reference(s, elapsed);
        for j in 0..cx.force.r_future.len() {
            cx.force.r_future[j] = self.reference(s, elapsed + (j + 1) as f64 * dt).0;
        }
        let out = cx.force_step(m, r, r_dot, 0.0)?;
        let pose = s.tcp_for(self.tcp_z, s.start_xy, out.theta);
        cx.force.theta = out.theta;
        cx.send(hw, &pose)?;
        let control = RowControl {
            mode: ControlMode::Force,
            force_ref_n: r,
            region: out.region,
            beta: out.beta,
            ..RowControl::position()
        };
        cx.record(Phase::Align, m, s.site_xy(s.start_xy), control);
        if ramp >= 1.0 && (m.force_n - target).abs() <= s.cfg.align_tolerance_n {
            self.dwell_s += dt;
            if m.new_pad_frame {
                cx.centroid.accumulate_centre(&cx.io.pad_forces, s.site_xy(s.start_xy));
            }
        } else {
            self.dwell_s = 0.0;
        }
        if self.dwell_s >= s.cfg.align_dwell_s {
            cx.metrics.align_s = elapsed;
            cx.centroid.fix_centre();
            cx.io.safety.reset_monitors();
            Ok(Next::Enter(PhaseState::Track(Track::new(self.tcp_z, s.start_xy))))
        } else if elapsed > s.cfg.align_timeout_s {
            Err(Fault::AlignmentTimeout)
        } else {
            Ok(Next::Stay)
        }
    }
}
