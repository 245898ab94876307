//! Retract: position-controlled lift of `retract_height_m` at `retract_speed_m_s` from where tracking
//! ended, rolling back to nominal on the way (the safety envelope limits the roll rate); the swab is done
//! once both the lift and the roll are complete.

use super::{Cx, Measured, Next};
use crate::cell::safety::Fault;
use crate::hal::CellHardware;
use swab_common::trace::Phase;

/// Where the lift goes up from.
pub(super) struct Retract {
    /// The sponge's last set-point, cell frame, m.
    xy: [f64; 2],
}

impl Retract {
    pub fn new(xy: [f64; 2]) -> Self {
        Self { xy }
    }

    pub fn cycle<H: CellHardware>(
        &mut self,
        cx: &mut Cx<'_>,
        hw: &mut H,
        m: &Measured,
    ) -> Result<Next, Fault> {
        let s = cx.setup;
        let from = cx.io.last_target.unwrap_or(m.tcp);
        let goal = s.geometry.tcp_pose_for_sponge(self.xy, -s.cfg.retract_height_m, 0.0);
        // Roll back first while lifting: the safety envelope limits the roll rate.
        let (t, there) = s.step_toward(&from, &goal, s.cfg.retract_speed_m_s);
        cx.send(hw, &t)?;
        cx.record_position(Phase::Retract, m, s.site_xy(self.xy));
        let roll_left = (from.orientation.inverse() * goal.orientation).angle();
        if there && roll_left < 1e-6 {
            Ok(Next::Done)
        } else {
            Ok(Next::Stay)
        }
    }
}
