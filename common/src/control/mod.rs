//! Control: DARE, LQR with integral action, SA-KLQR, PID and sliding-mode baselines.
//! (Being written: see issue 2.)

/// Errors of controller synthesis and configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {}
