//! Tracking (phase 2): hybrid control. The plan (or a hold) drives the sponge's x, y on its own clock; the
//! force law drives the roll against the reference (scaled by the centroid loop's force factor), with the
//! TCP height held from contact. On each new pad frame the centroid loop decides a roll correction (into
//! the face tilt), a force factor and path smoothing; smoothing low-passes the set-point and slows the
//! plan's clock, and the lead moves the set-point ahead of the plan along the motion.

use super::centroid::RegulationStep;
use super::retract::Retract;
use super::{ControlMode, Cx, Measured, Motion, Next, PhaseState, RowControl};
use crate::cell::safety::Fault;
use crate::hal::CellHardware;
use swab_common::trace::Phase;

/// Tracking's state.
pub(super) struct Track {
    /// TCP height held from contact, m.
    tcp_z: f64,
    /// The plan's clock, s (slowed while smoothing).
    plan_t: f64,
    /// The smoothed set-point of the sponge's face centre, cell frame, m.
    smooth_xy: [f64; 2],
}

impl Track {
    pub fn new(tcp_z: f64, start_xy: [f64; 2]) -> Self {
        Self { tcp_z, plan_t: 0.0, smooth_xy: start_xy }
    }

    pub fn cycle<H: CellHardware>(
        &mut self,
        cx: &mut Cx<'_>,
        hw: &mut H,
        m: &Measured,
    ) -> Result<Next, Fault> {
        let s = cx.setup;
        let dt = s.dt();
        let t_motion = self.plan_t;
        let (done, plan_xy_cell, plan_v) = match &s.motion {
            Motion::Zigzag(plan) => {
                let sp = plan.at(t_motion.min(plan.duration()));
                (t_motion >= plan.duration(), sp.cell_xy(plan), [sp.vx, sp.vy])
            }
            Motion::Hold { duration_s, .. } => (t_motion >= *duration_s, s.start_xy, [0.0; 2]),
        };
        let plan_site = s.site_xy(plan_xy_cell);
        let RegulationStep {
            centroid,
            d,
            roll_correction: roll_corr,
            force_factor: factor,
            smoothing,
            misaligned,
            unstable,
        } = if m.new_pad_frame {
            cx.centroid.regulate(&cx.io.pad_forces, plan_site, plan_v)?
        } else {
            RegulationStep { force_factor: cx.centroid.force_scale, ..RegulationStep::default() }
        };
        if m.new_pad_frame {
            cx.centroid.force_scale = factor;
            let pad_origin = s.site_xy(s.pad_origin_xy);
            let fuzzy = cx.centroid.last_fuzzy;
            cx.metrics.pad_frame(d, fuzzy, &cx.io.pad_forces, pad_origin, s.cfg.pad_cell_floor * 4.0);
        }
        let scale = cx.centroid.force_scale;
        let (r, r_dot, r_ddot) = s.reference(t_motion);
        // The reference ahead, on the plan's clock as it runs this cycle (slowed while smoothing).
        let rate = 1.0 - s.cfg.smoothing_slowdown * smoothing.clamp(0.0, 1.0);
        for j in 0..cx.force.r_future.len() {
            let t = t_motion + (j + 1) as f64 * dt * rate;
            cx.force.r_future[j] = s.reference(t).0 * scale;
        }
        cx.metrics.force_error(m.force_n - r, r);
        cx.metrics.applied_force_error(m.force_n - r * scale, r * scale);
        let out = cx.force_step(m, r * scale, r_dot * scale, r_ddot * scale)?;
        if roll_corr != 0.0 {
            cx.metrics.roll_correction();
        }
        cx.force.theta = out.theta;
        // Roll corrections accumulate into the face tilt (module doc of `swab`), bounded.
        cx.centroid.tilt_by(roll_corr);
        // Path smoothing (Algorithm 2, FuzzyEn high): low-pass the set-point and slow the plan's clock.
        // The lead (zero without regulation) moves the set-point ahead of the plan along the motion.
        let a = if m.new_pad_frame { smoothing } else { 0.0 };
        let lead = cx.centroid.lead_offset;
        let goal = [plan_xy_cell[0] + lead[0], plan_xy_cell[1] + lead[1]];
        self.smooth_xy =
            [a * self.smooth_xy[0] + (1.0 - a) * goal[0], a * self.smooth_xy[1] + (1.0 - a) * goal[1]];
        let pose = s.tcp_for_tilted(self.tcp_z, self.smooth_xy, cx.force.theta, cx.centroid.tilt);
        cx.send(hw, &pose)?;
        let control = RowControl {
            mode: ControlMode::Hybrid,
            force_ref_n: r,
            region: out.region,
            beta: out.beta,
            centroid,
            centroid_error_m: d,
            misaligned,
            unstable,
        };
        cx.record(Phase::Track, m, plan_site, control);
        self.plan_t += dt * (1.0 - s.cfg.smoothing_slowdown * smoothing.clamp(0.0, 1.0));
        cx.metrics.tracked(dt);
        if done {
            Ok(Next::Enter(PhaseState::Retract(Retract::new(self.smooth_xy))))
        } else {
            Ok(Next::Stay)
        }
    }
}
