//! Approach: position-controlled descent at `approach_speed_m_s` until the FSR reads more than
//! `contact_threshold_n`; a descent past `approach_range_m` below the nominal surface is a fault.

use super::align::Align;
use super::{Cx, Measured, Next, PhaseState};
use crate::cell::safety::Fault;
use crate::hal::CellHardware;
use swab_common::trace::Phase;

/// The descent so far.
pub(super) struct Approach {
    /// How far the rigid tool's face centre would sit below the surface, m (negative: above it).
    interference: f64,
}

impl Approach {
    pub fn new(interference: f64) -> Self {
        Self { interference }
    }

    pub fn cycle<H: CellHardware>(
        &mut self,
        cx: &mut Cx<'_>,
        hw: &mut H,
        m: &Measured,
    ) -> Result<Next, Fault> {
        let s = cx.setup;
        if m.force_n > s.cfg.contact_threshold_n {
            // Contact: the TCP height is held from here on, the force loop starts bumplessly at roll 0.
            let tcp_z = cx.io.last_target.map(|p| p.position.z).unwrap_or(m.tcp.position.z);
            cx.force.theta = 0.0;
            cx.force.law.reset(m.force_n, cx.force.theta);
            return Ok(Next::Enter(PhaseState::Align(Align::new(tcp_z, m.force_n))));
        }
        self.interference += s.cfg.approach_speed_m_s * s.dt();
        if self.interference > s.cfg.approach_range_m {
            return Err(Fault::NoContact);
        }
        let t = s.geometry.tcp_pose_for_sponge(s.start_xy, self.interference, 0.0);
        cx.send(hw, &t)?;
        cx.record_position(Phase::Approach, m, s.site_xy(s.start_xy));
        Ok(Next::Stay)
    }
}
