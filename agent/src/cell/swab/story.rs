//! What a swab did, for the operator's log: when each phase began and, when a fault ended it, what the
//! fault was, in which phase, the last trusted pose the cell retracted from and whether it retracted or
//! stopped. Fixed-size and `Copy`: filled inside the 500 Hz step without allocating.

use swab_common::trace::Phase;

use crate::cell::safety::Fault;
use crate::hal::Pose;

/// Phase changes kept per swab: transit, approach, align, track, retract and a fault fit with room over.
pub const MAX_PHASE_CHANGES: usize = 8;

/// A phase the swab entered, seconds after its first cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseChange {
    pub phase: Phase,
    pub at_s: f64,
}

/// The phases a swab went through, in order (the first [`MAX_PHASE_CHANGES`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhaseLog {
    changes: [Option<PhaseChange>; MAX_PHASE_CHANGES],
    len: usize,
}

impl PhaseLog {
    pub(super) fn clear(&mut self) {
        *self = PhaseLog::default();
    }

    pub(super) fn enter(&mut self, phase: Phase, at_s: f64) {
        if self.len < MAX_PHASE_CHANGES {
            self.changes[self.len] = Some(PhaseChange { phase, at_s });
            self.len += 1;
        }
    }

    /// The phase changes, first one first.
    pub fn iter(&self) -> impl Iterator<Item = PhaseChange> + '_ {
        self.changes[..self.len].iter().flatten().copied()
    }
}

/// What the cell did once a fault latched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultAction {
    /// Rose from the last trusted pose at the envelope's retract speed (`safety.retract_*`).
    Retracted,
    /// No trusted pose to move from (or the retract motion was refused): a protective stop, the arm left
    /// where it was.
    ProtectiveStop,
}

impl FaultAction {
    pub fn describe(&self) -> &'static str {
        match self {
            FaultAction::Retracted => "retracted from the last trusted pose",
            FaultAction::ProtectiveStop => {
                "protective stop: no trusted pose to retract from, the arm stays put"
            }
        }
    }
}

/// The fault that ended a swab, where and what was done.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultReport {
    pub fault: Fault,
    /// The phase it was raised in.
    pub during: Phase,
    /// Seconds after the swab's first cycle.
    pub at_s: f64,
    /// The last pose the envelope trusted (the retract's start), when there was one.
    pub last_trusted: Option<Pose>,
    pub action: FaultAction,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_keeps_the_first_changes_in_order() {
        let mut log = PhaseLog::default();
        log.enter(Phase::Transit, 0.0);
        log.enter(Phase::Approach, 1.5);
        assert_eq!(log.iter().map(|c| c.phase).collect::<Vec<_>>(), [Phase::Transit, Phase::Approach]);
        for k in 0..20 {
            log.enter(Phase::Track, k as f64);
        }
        assert_eq!(log.iter().count(), MAX_PHASE_CHANGES, "bounded: the step never allocates");
        assert_eq!(log.iter().nth(1).map(|c| c.at_s), Some(1.5));
        log.clear();
        assert_eq!(log.iter().count(), 0);
    }
}
