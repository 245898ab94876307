//! Transit: position-controlled travel to the approach point, the sponge `approach_clearance_m` above the
//! start of the motion, at `transit_speed_m_s`.

use super::approach::Approach;
use super::{Cx, Measured, Next, PhaseState};
use crate::cell::safety::Fault;
use crate::hal::CellHardware;
use swab_common::trace::Phase;

/// Transit carries no data of its own: it starts from wherever the arm is.
pub(super) struct Transit;

impl Transit {
    pub fn cycle<H: CellHardware>(
        &mut self,
        cx: &mut Cx<'_>,
        hw: &mut H,
        m: &Measured,
    ) -> Result<Next, Fault> {
        let s = cx.setup;
        let goal = s.geometry.tcp_pose_for_sponge(s.start_xy, -s.cfg.approach_clearance_m, 0.0);
        let from = cx.io.last_target.unwrap_or(m.tcp);
        let (t, there) = s.step_toward(&from, &goal, s.cfg.transit_speed_m_s);
        cx.send(hw, &t)?;
        cx.record_position(Phase::Transit, m, s.site_xy(s.start_xy));
        if there {
            Ok(Next::Enter(PhaseState::Approach(Approach::new(-s.cfg.approach_clearance_m))))
        } else {
            Ok(Next::Stay)
        }
    }
}
