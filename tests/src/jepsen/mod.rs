//! The fault-and-attack suite's parts that are not processes: a seeded [`Schedule`] of faults and attacks
//! between rounds of work, the [`checker`] of the run's history, its [`load`]er, and the [`Table`] a run
//! prints. The runner (processes, router, forgers) is tests/tests/it/jepsen.rs.

pub mod checker;
pub mod load;

use std::collections::BTreeMap;
use std::fmt::Write as _;

/// A fault the schedule injects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Fault {
    /// kill -9 of an agent, restarted after a while.
    KillAgent,
    /// SIGSTOP of an agent for a while, then SIGCONT.
    PauseAgent,
    /// kill -9 of the coordinator, restarted after a while.
    KillCoordinator,
    /// The router closed and reopened on the same port (every link drops).
    RestartRouter,
    /// A captured sealed message (result, acknowledgement, status) put again at once.
    Duplicate,
    /// A captured sealed message put again seconds later.
    Delay,
}

/// An attack the schedule injects: a peer on the fleet's network with a stranger's key or a real cell's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Attack {
    /// An assignment for a cell, sealed by a stranger, by another cell, and unsealed.
    Assignment,
    /// An auto-acker during a coordinator outage (the coordinator killed, restarted after): acknowledgements
    /// of the cell's open attempts, whose results wait in its outbox.
    Acknowledgement,
    /// A result for an attempt still open: a stranger's on the cell's key, another cell's on both keys.
    Result,
    /// A status saying a cell is faulted, by another cell.
    Status,
    /// Learning statistics under a never-dispatched task, and under another cell's attempt: each must be
    /// refused for who sent it.
    Learning,
    /// A liveliness token and a status for a cell never enrolled.
    ImpostorCell,
}

impl Fault {
    pub const ALL: [Fault; 6] = [
        Fault::KillAgent,
        Fault::PauseAgent,
        Fault::KillCoordinator,
        Fault::RestartRouter,
        Fault::Duplicate,
        Fault::Delay,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Fault::KillAgent => "kill -9 + restart of an agent",
            Fault::PauseAgent => "SIGSTOP/SIGCONT of an agent",
            Fault::KillCoordinator => "kill -9 + restart of the coordinator",
            Fault::RestartRouter => "router restart",
            Fault::Duplicate => "duplicated message (replayed at once)",
            Fault::Delay => "delayed message (replayed seconds later)",
        }
    }
}

impl Attack {
    pub const ALL: [Attack; 6] = [
        Attack::Assignment,
        Attack::Acknowledgement,
        Attack::Result,
        Attack::Status,
        Attack::Learning,
        Attack::ImpostorCell,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Attack::Assignment => "forged assignment",
            Attack::Acknowledgement => "forged acknowledgement",
            Attack::Result => "forged result",
            Attack::Status => "forged status",
            Attack::Learning => "forged learning statistics",
            Attack::ImpostorCell => "impostor cell",
        }
    }
}

/// One step of a schedule.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// A round over `sites` (site ids of the plant).
    Dispatch {
        sites: Vec<String>,
    },
    Fault {
        fault: Fault,
        target: usize,
        hold_ms: u64,
    },
    Attack {
        attack: Attack,
        target: usize,
    },
    /// An operator clears every latched fault (with a reason).
    ClearFaults,
}

/// SplitMix64: a small seeded generator, so a schedule is reproduced from its seed alone.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `lo..hi` (`hi > lo`).
    pub fn range(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next_u64() % (hi - lo)
    }
}

/// A seeded schedule: `faults` faults and attacks in all, every kind at least once when there is room,
/// between rounds of work over the plant's `sites` (a `faulty-` site now and then latches a cell).
#[derive(Debug, Clone)]
pub struct Schedule {
    pub seed: u64,
    pub steps: Vec<Step>,
}

impl Schedule {
    pub fn new(seed: u64, faults: usize, agents: usize, sites: &[String]) -> Schedule {
        let mut rng = Rng::new(seed);
        // Every kind first (when there is room), then drawn at random; shuffled.
        let mut kinds: Vec<Step> = Vec::new();
        let push = |rng: &mut Rng, i: usize| {
            let target = rng.range(0, agents as u64) as usize;
            let n = Fault::ALL.len() + Attack::ALL.len();
            let k = if i < n { i } else { rng.range(0, n as u64) as usize };
            let hold_ms = rng.range(300, 2500);
            if k < Fault::ALL.len() {
                Step::Fault { fault: Fault::ALL[k], target, hold_ms }
            } else {
                Step::Attack { attack: Attack::ALL[k - Fault::ALL.len()], target }
            }
        };
        for i in 0..faults {
            kinds.push(push(&mut rng, i));
        }
        for i in (1..kinds.len()).rev() {
            let j = rng.range(0, i as u64 + 1) as usize;
            kinds.swap(i, j);
        }
        let mut steps = Vec::new();
        for (i, k) in kinds.into_iter().enumerate() {
            if i % 3 == 0 {
                let n = rng.range(2, 5) as usize;
                let mut chosen: Vec<String> =
                    (0..n).map(|_| sites[rng.range(0, sites.len() as u64) as usize].clone()).collect();
                chosen.sort();
                chosen.dedup();
                if i % 12 == 6 {
                    // A faulty site first in a round of every site: the cell it latches has work queued
                    // behind it, which it must hand back rather than start.
                    chosen = std::iter::once("faulty-1".to_string()).chain(sites.iter().cloned()).collect();
                }
                steps.push(Step::Dispatch { sites: chosen });
            }
            if i % 12 == 10 {
                steps.push(Step::ClearFaults);
            }
            steps.push(k);
        }
        Schedule { seed, steps }
    }

    /// Faults and attacks per kind.
    pub fn counts(&self) -> Counts {
        let mut c = Counts::default();
        for s in &self.steps {
            c.count(s);
        }
        c
    }
}

/// Faults and attacks per kind: scheduled, or injected (a replay with nothing captured yet, or a forged
/// result with no open attempt to forge it for, is scheduled but not injected).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Counts {
    pub faults: BTreeMap<Fault, usize>,
    pub attacks: BTreeMap<Attack, usize>,
}

impl Counts {
    /// Counts `step` when it is a fault or an attack.
    pub fn count(&mut self, step: &Step) {
        match step {
            Step::Fault { fault, .. } => *self.faults.entry(*fault).or_insert(0) += 1,
            Step::Attack { attack, .. } => *self.attacks.entry(*attack).or_insert(0) += 1,
            _ => {}
        }
    }

    fn add(&mut self, other: &Counts) {
        for (k, n) in &other.faults {
            *self.faults.entry(*k).or_insert(0) += n;
        }
        for (k, n) in &other.attacks {
            *self.attacks.entry(*k).or_insert(0) += n;
        }
    }

    pub fn total(&self) -> usize {
        self.faults.values().sum::<usize>() + self.attacks.values().sum::<usize>()
    }
}

/// What a run prints: the schedules, what they scheduled and injected, and each invariant's violations.
#[derive(Debug, Default)]
pub struct Table {
    /// (seed, steps, tasks dispatched, wall seconds) per schedule run.
    pub schedules: Vec<(u64, usize, usize, f64)>,
    pub scheduled: Counts,
    pub injected: Counts,
    pub violations: Vec<checker::Violation>,
}

impl Table {
    pub fn add(
        &mut self,
        s: &Schedule,
        injected: &Counts,
        tasks: usize,
        wall_s: f64,
        violations: Vec<checker::Violation>,
    ) {
        self.schedules.push((s.seed, s.steps.len(), tasks, wall_s));
        self.scheduled.add(&s.counts());
        self.injected.add(injected);
        self.violations.extend(violations);
    }

    /// The kinds of fault and attack the schedules had but never injected.
    pub fn never_injected(&self) -> Vec<&'static str> {
        let (s, i) = (&self.scheduled, &self.injected);
        let faults = Fault::ALL
            .into_iter()
            .filter(|f| s.faults.contains_key(f) && !i.faults.contains_key(f))
            .map(Fault::name);
        let attacks = Attack::ALL
            .into_iter()
            .filter(|a| s.attacks.contains_key(a) && !i.attacks.contains_key(a))
            .map(Attack::name);
        faults.chain(attacks).collect()
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "| schedule (seed) | steps | tasks dispatched | wall s |\n|---|---|---|---|");
        for (seed, steps, tasks, wall) in &self.schedules {
            let _ = writeln!(out, "| {seed} | {steps} | {tasks} | {wall:.0} |");
        }
        let (s, i) = (&self.scheduled, &self.injected);
        let _ = writeln!(
            out,
            "\n| fault or attack | scheduled ({}) | injected ({}) |\n|---|---|---|",
            s.total(),
            i.total()
        );
        fn n<K: Ord>(m: &BTreeMap<K, usize>, k: &K) -> usize {
            m.get(k).copied().unwrap_or(0)
        }
        for f in Fault::ALL {
            let _ = writeln!(out, "| fault: {} | {} | {} |", f.name(), n(&s.faults, &f), n(&i.faults, &f));
        }
        for a in Attack::ALL {
            let _ = writeln!(out, "| attack: {} | {} | {} |", a.name(), n(&s.attacks, &a), n(&i.attacks, &a));
        }
        let _ = writeln!(out, "\n| invariant | violations |\n|---|---|");
        for (inv, n) in checker::tally(&self.violations) {
            let _ = writeln!(out, "| {} | {n} |", inv.describe());
        }
        for v in &self.violations {
            let _ = writeln!(out, "- {:?}: {}", v.invariant, v.detail);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schedule_is_reproduced_from_its_seed_and_has_every_kind_when_there_is_room() {
        let sites: Vec<String> = (1..=6).map(|i| format!("s{i}")).collect();
        let a = Schedule::new(7, 24, 3, &sites);
        assert_eq!(a.steps, Schedule::new(7, 24, 3, &sites).steps);
        assert_ne!(a.steps, Schedule::new(8, 24, 3, &sites).steps);
        let c = a.counts();
        assert_eq!(c.total(), 24);
        assert!(Fault::ALL.iter().all(|x| c.faults.contains_key(x)), "{c:?}");
        assert!(Attack::ALL.iter().all(|x| c.attacks.contains_key(x)), "{c:?}");
        assert!(a.steps.iter().any(
            |s| matches!(s, Step::Dispatch { sites } if sites.iter().any(|x| x.starts_with("faulty-")))
        ));
    }
}
