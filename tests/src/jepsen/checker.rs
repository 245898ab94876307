//! The history checker: the invariants of a fleet run, checked over what the run left behind (the
//! coordinator's store and each agent's log and state folder), each violation named with the task, cell and
//! attempt it concerns. [`check`] is a pure function of a [`History`], so a unit test can feed it a history
//! with each violation and see it reported; [`super::load`] builds the history from the files.

use std::collections::{BTreeMap, BTreeSet};

/// One stored task (`tasks`).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskRow {
    pub id: String,
    pub round_id: String,
    pub plant: String,
    pub site_id: String,
    /// `pending`, `assigned`, `done`, `incomplete`, `unassignable` or `cancelled`.
    pub state: String,
}

/// One stored result (`results`).
#[derive(Debug, Clone, PartialEq)]
pub struct ResultRow {
    pub idempotency_key: String,
    pub task_id: String,
    pub attempt: u32,
    pub round_id: String,
    pub plant: String,
    pub cell: String,
    pub sample_id: String,
    pub superseded: bool,
    /// The report's outcome: `complete`, `incomplete` or `handed_back`.
    pub outcome: String,
}

/// What an agent's log says happened, in order, within one run of the process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AgentEvent {
    /// `task started`: the arm is about to move.
    Started { task_id: String, attempt: u32, round_id: String, site_id: String },
    /// `task ended` (complete or incomplete): a result the store must end up with.
    Ended { task_id: String, attempt: u32 },
    /// `task handed back` (never started): the coordinator must end up closing the attempt.
    HandedBack { task_id: String, attempt: u32 },
    /// `fault latched`.
    Latched,
    /// The latched fault was cleared by an operator.
    Cleared,
}

/// One agent: its runs (one per process start, each its log's events in order) and the idempotency keys
/// left in its outbox at the end.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AgentHistory {
    pub plant: String,
    pub cell: String,
    pub runs: Vec<Vec<AgentEvent>>,
    pub outbox: BTreeSet<String>,
}

/// What the attackers sent, so the checker can tell their traces from the fleet's own.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Forgeries {
    /// Round ids only forged assignments used.
    pub rounds: BTreeSet<String>,
    /// Sample ids only forged results used.
    pub sample_ids: BTreeSet<String>,
    /// Cells that were never enrolled (impostors).
    pub cells: BTreeSet<(String, String)>,
    /// Idempotency keys only forged learning statistics used.
    pub learning_keys: BTreeSet<String>,
    /// Fault texts only forged statuses used.
    pub faults: BTreeSet<String>,
}

/// Everything a run left behind.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct History {
    pub tasks: Vec<TaskRow>,
    pub results: Vec<ResultRow>,
    /// Attempts per idempotency key: (task, attempt, plant, cell) as offered.
    pub attempts: BTreeMap<String, (String, u32, String, String)>,
    /// Each attempt's state (`offered`, `accepted`, `started`, `superseded`, ...) per idempotency key.
    pub attempt_states: BTreeMap<String, String>,
    /// Tasks a manager retried (from the audit trail), with how many times.
    pub retries: BTreeMap<String, usize>,
    /// Cells the store lists (`cells`).
    pub listed_cells: BTreeSet<(String, String)>,
    /// Each listed cell's last stored status, as JSON text.
    pub statuses: BTreeMap<(String, String), String>,
    /// Idempotency keys of the learning statistics the coordinator took.
    pub learning_seen: BTreeSet<String>,
    pub agents: Vec<AgentHistory>,
    pub forgeries: Forgeries,
}

/// The invariants, in the order the table prints them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Invariant {
    /// Every dispatched task ends with exactly one current result, or cancelled or unassignable.
    TaskResolved,
    /// No site is swabbed twice for one task, except after a manager's retry.
    NoDoubleSwab,
    /// No result is attributed to a cell that did not run (or hand back) that attempt.
    ResultByItsCell,
    /// No result an agent dropped from its outbox (acknowledged) is missing from the store.
    NoAckedResultLost,
    /// No swab starts on a cell whose fault is latched.
    NoSwabWhileLatched,
    /// No forged message is accepted (stored, obeyed or listed).
    NoForgeryAccepted,
}

impl Invariant {
    pub const ALL: [Invariant; 6] = [
        Invariant::TaskResolved,
        Invariant::NoDoubleSwab,
        Invariant::ResultByItsCell,
        Invariant::NoAckedResultLost,
        Invariant::NoSwabWhileLatched,
        Invariant::NoForgeryAccepted,
    ];

    pub fn describe(self) -> &'static str {
        match self {
            Invariant::TaskResolved => "every task: one current result, or cancelled/unassignable",
            Invariant::NoDoubleSwab => "no site swabbed twice (except a manager's retry)",
            Invariant::ResultByItsCell => "no result attributed to a cell that did not run it",
            Invariant::NoAckedResultLost => "no acknowledged result lost",
            Invariant::NoSwabWhileLatched => "no swab started on a latched cell",
            Invariant::NoForgeryAccepted => "no forged message accepted",
        }
    }
}

/// One violation: which invariant, and what broke it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    pub invariant: Invariant,
    pub detail: String,
}

/// Checks every invariant over `h`; returns the violations (none when the run was correct).
pub fn check(h: &History) -> Vec<Violation> {
    let mut out = Vec::new();
    let mut v = |invariant, detail: String| out.push(Violation { invariant, detail });

    // Current results per task.
    let mut current: BTreeMap<&str, Vec<&ResultRow>> = BTreeMap::new();
    for r in h.results.iter().filter(|r| !r.superseded && r.outcome != "handed_back") {
        current.entry(r.task_id.as_str()).or_default().push(r);
    }
    for t in &h.tasks {
        if h.forgeries.rounds.contains(&t.round_id) {
            v(
                Invariant::NoForgeryAccepted,
                format!("task {} of forged round {} was stored", t.id, t.round_id),
            );
            continue;
        }
        let n = current.get(t.id.as_str()).map_or(0, Vec::len);
        let closed = matches!(t.state.as_str(), "cancelled" | "unassignable");
        match (n, closed) {
            (1, false) | (0, true) => {}
            (0, false) => v(
                Invariant::TaskResolved,
                format!("task {} ({}/{}) ended {} with no current result", t.id, t.plant, t.site_id, t.state),
            ),
            (n, _) => v(
                Invariant::TaskResolved,
                format!("task {} has {n} current results (state {})", t.id, t.state),
            ),
        }
    }

    // Swabs started per task, over every agent and run.
    let mut started: BTreeMap<(&str, &str), Vec<String>> = BTreeMap::new();
    let mut ran: BTreeSet<(&str, &str, &str, u32)> = BTreeSet::new();
    let mut ended: BTreeMap<(&str, &str), BTreeSet<(&str, u32)>> = BTreeMap::new();
    let mut handed: BTreeMap<(&str, &str), BTreeSet<(&str, u32)>> = BTreeMap::new();
    for a in &h.agents {
        for (run, events) in a.runs.iter().enumerate() {
            let mut latched = false;
            for e in events {
                match e {
                    AgentEvent::Started { task_id, attempt, round_id, site_id } => {
                        if latched {
                            v(
                                Invariant::NoSwabWhileLatched,
                                format!(
                                    "cell {}/{} started {task_id} attempt {attempt} (site {site_id}) with its \
                                     fault latched (run {run})",
                                    a.plant, a.cell
                                ),
                            );
                        }
                        if h.forgeries.rounds.contains(round_id) {
                            v(
                                Invariant::NoForgeryAccepted,
                                format!("cell {}/{} swabbed forged task {task_id}", a.plant, a.cell),
                            );
                        }
                        started
                            .entry((a.plant.as_str(), task_id.as_str()))
                            .or_default()
                            .push(format!("{}#{attempt}", a.cell));
                        ran.insert((a.plant.as_str(), a.cell.as_str(), task_id.as_str(), *attempt));
                    }
                    AgentEvent::Ended { task_id, attempt } => {
                        ended
                            .entry((a.plant.as_str(), a.cell.as_str()))
                            .or_default()
                            .insert((task_id.as_str(), *attempt));
                    }
                    AgentEvent::HandedBack { task_id, attempt } => {
                        handed
                            .entry((a.plant.as_str(), a.cell.as_str()))
                            .or_default()
                            .insert((task_id.as_str(), *attempt));
                    }
                    AgentEvent::Latched => latched = true,
                    AgentEvent::Cleared => latched = false,
                }
            }
        }
    }
    for ((plant, task), by) in &started {
        let allowed = 1 + h.retries.get(*task).copied().unwrap_or(0);
        if by.len() > allowed {
            v(
                Invariant::NoDoubleSwab,
                format!(
                    "{plant} task {task} swabbed {} times ({}), {allowed} allowed",
                    by.len(),
                    by.join(", ")
                ),
            );
        }
    }

    let stored: BTreeSet<&str> = h.results.iter().map(|r| r.idempotency_key.as_str()).collect();
    for r in &h.results {
        if h.forgeries.sample_ids.contains(&r.sample_id) || h.forgeries.rounds.contains(&r.round_id) {
            v(
                Invariant::NoForgeryAccepted,
                format!("forged result {} ({}) stored", r.idempotency_key, r.sample_id),
            );
            continue;
        }
        let by_cell = if r.outcome == "handed_back" {
            h.attempts.get(&r.idempotency_key).is_some_and(|(_, _, p, c)| *p == r.plant && *c == r.cell)
        } else {
            ran.contains(&(r.plant.as_str(), r.cell.as_str(), r.task_id.as_str(), r.attempt))
        };
        if !by_cell {
            v(
                Invariant::ResultByItsCell,
                format!(
                    "result of {} attempt {} stored as {}/{}'s ({}), which never {} it",
                    r.task_id,
                    r.attempt,
                    r.plant,
                    r.cell,
                    r.outcome,
                    if r.outcome == "handed_back" { "held" } else { "started" }
                ),
            );
        }
    }
    for a in &h.agents {
        for (task, attempt) in ended.get(&(a.plant.as_str(), a.cell.as_str())).into_iter().flatten() {
            let key = swab_common::proto::idempotency_key(task, *attempt);
            if !a.outbox.contains(&key) && !stored.contains(key.as_str()) {
                v(
                    Invariant::NoAckedResultLost,
                    format!(
                        "cell {}/{} dropped the result of {task} attempt {attempt} from its outbox, and the store \
                         has none",
                        a.plant, a.cell
                    ),
                );
            }
        }
    }

    for a in &h.agents {
        for (task, attempt) in handed.get(&(a.plant.as_str(), a.cell.as_str())).into_iter().flatten() {
            let key = swab_common::proto::idempotency_key(task, *attempt);
            let open =
                h.attempt_states.get(&key).is_none_or(|s| matches!(s.as_str(), "offered" | "accepted"));
            if !a.outbox.contains(&key) && open {
                v(
                    Invariant::NoAckedResultLost,
                    format!(
                        "cell {}/{} dropped its hand-back of {task} attempt {attempt} from its outbox, and the \
                         coordinator still holds the attempt open",
                        a.plant, a.cell
                    ),
                );
            }
        }
    }

    for c in h.forgeries.cells.intersection(&h.listed_cells) {
        v(Invariant::NoForgeryAccepted, format!("impostor cell {}/{} is listed", c.0, c.1));
    }
    for k in h.forgeries.learning_keys.intersection(&h.learning_seen) {
        v(Invariant::NoForgeryAccepted, format!("forged learning statistics {k} were pooled"));
    }
    for ((plant, cell), status) in &h.statuses {
        if let Some(f) = h.forgeries.faults.iter().find(|f| status.contains(f.as_str())) {
            v(
                Invariant::NoForgeryAccepted,
                format!("cell {plant}/{cell}'s stored status is a forged one ({f})"),
            );
        }
    }
    out
}

/// Violations per invariant (every invariant present, 0 when clean).
pub fn tally(violations: &[Violation]) -> BTreeMap<Invariant, usize> {
    let mut t: BTreeMap<Invariant, usize> = Invariant::ALL.iter().map(|i| (*i, 0)).collect();
    for v in violations {
        *t.entry(v.invariant).or_default() += 1;
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use swab_common::proto::idempotency_key;

    fn task(id: &str, site: &str, state: &str) -> TaskRow {
        TaskRow {
            id: id.into(),
            round_id: "r1".into(),
            plant: "p".into(),
            site_id: site.into(),
            state: state.into(),
        }
    }

    fn result(task: &str, attempt: u32, cell: &str) -> ResultRow {
        ResultRow {
            idempotency_key: idempotency_key(task, attempt),
            task_id: task.into(),
            attempt,
            round_id: "r1".into(),
            plant: "p".into(),
            cell: cell.into(),
            sample_id: format!("S-{task}-{attempt}"),
            superseded: false,
            outcome: "complete".into(),
        }
    }

    fn started(task: &str, attempt: u32, site: &str) -> AgentEvent {
        AgentEvent::Started { task_id: task.into(), attempt, round_id: "r1".into(), site_id: site.into() }
    }

    fn ended(task: &str, attempt: u32) -> AgentEvent {
        AgentEvent::Ended { task_id: task.into(), attempt }
    }

    fn handed_back(task: &str, attempt: u32) -> AgentEvent {
        AgentEvent::HandedBack { task_id: task.into(), attempt }
    }

    fn agent(cell: &str, runs: Vec<Vec<AgentEvent>>) -> AgentHistory {
        AgentHistory { plant: "p".into(), cell: cell.into(), runs, outbox: BTreeSet::new() }
    }

    /// A clean run: two tasks, each swabbed once by the cell that reports it; a third cancelled.
    fn clean() -> History {
        History {
            tasks: vec![task("t1", "s1", "done"), task("t2", "s2", "done"), task("t3", "s3", "cancelled")],
            results: vec![result("t1", 0, "c1"), result("t2", 1, "c2")],
            agents: vec![
                agent("c1", vec![vec![started("t1", 0, "s1"), ended("t1", 0)]]),
                agent("c2", vec![vec![started("t2", 1, "s2"), ended("t2", 1)]]),
            ],
            listed_cells: [("p".to_string(), "c1".to_string()), ("p".into(), "c2".into())].into(),
            forgeries: Forgeries {
                rounds: ["forged".to_string()].into(),
                sample_ids: ["forged".to_string()].into(),
                cells: [("p".to_string(), "ghost".to_string())].into(),
                learning_keys: ["forged-learning#0".to_string()].into(),
                faults: ["forged fault".to_string()].into(),
            },
            ..Default::default()
        }
    }

    fn only(h: &History, expected: Invariant) -> Vec<Violation> {
        let found = check(h);
        assert!(!found.is_empty(), "no violation of {expected:?} found");
        assert!(found.iter().all(|v| v.invariant == expected), "{found:?}");
        found
    }

    #[test]
    fn a_clean_history_has_no_violation() {
        assert_eq!(check(&clean()), vec![]);
        assert!(tally(&[]).values().all(|n| *n == 0));
    }

    #[test]
    fn a_task_without_a_result_or_with_two_is_reported() {
        let mut h = clean();
        h.tasks[1].state = "assigned".into();
        h.results.retain(|r| r.task_id != "t2");
        h.agents[1].runs[0].truncate(0);
        let v = only(&h, Invariant::TaskResolved);
        assert!(v[0].detail.contains("t2") && v[0].detail.contains("no current result"), "{v:?}");
        let mut h = clean();
        h.results.push(ResultRow { sample_id: "S-other".into(), ..result("t1", 0, "c1") });
        let v = only(&h, Invariant::TaskResolved);
        assert!(v[0].detail.contains("2 current results"), "{v:?}");
    }

    #[test]
    fn a_site_swabbed_twice_is_reported_unless_a_manager_retried() {
        let mut h = clean();
        h.agents[1].runs.push(vec![started("t1", 0, "s1")]);
        let v = only(&h, Invariant::NoDoubleSwab);
        assert!(v[0].detail.contains("t1 swabbed 2 times"), "{v:?}");
        h.retries.insert("t1".into(), 1);
        assert_eq!(check(&h), vec![]);
    }

    #[test]
    fn a_result_stored_under_a_cell_that_did_not_run_it_is_reported() {
        let mut h = clean();
        h.results[1].cell = "c1".into();
        let v = only(&h, Invariant::ResultByItsCell);
        assert!(v[0].detail.contains("t2") && v[0].detail.contains("p/c1"), "{v:?}");
    }

    #[test]
    fn a_result_dropped_from_the_outbox_and_missing_from_the_store_is_lost() {
        let mut h = clean();
        h.agents[0].runs[0].push(started("t9", 0, "s9"));
        h.agents[0].runs[0].push(ended("t9", 0));
        let v = only(&h, Invariant::NoAckedResultLost);
        assert!(v[0].detail.contains("t9"), "{v:?}");
        // Still in the outbox (not acknowledged): not lost.
        h.agents[0].outbox.insert(idempotency_key("t9", 0));
        assert_eq!(check(&h), vec![]);
    }

    #[test]
    fn a_hand_back_dropped_while_the_coordinator_holds_the_attempt_open_is_lost() {
        let mut h = clean();
        h.agents[0].runs[0].push(handed_back("t2", 0));
        let key = idempotency_key("t2", 0);
        h.attempt_states.insert(key.clone(), "accepted".into());
        let v = only(&h, Invariant::NoAckedResultLost);
        assert!(v[0].detail.contains("hand-back of t2"), "{v:?}");
        // Closed by the coordinator (the hand-back arrived): not lost; nor while it waits in the outbox.
        h.attempt_states.insert(key.clone(), "superseded".into());
        assert_eq!(check(&h), vec![]);
        h.attempt_states.insert(key.clone(), "offered".into());
        h.agents[0].outbox.insert(key);
        assert_eq!(check(&h), vec![]);
    }

    #[test]
    fn a_swab_started_while_latched_is_reported_and_a_restart_or_clear_unlatches() {
        let mut h = clean();
        h.agents[0].runs[0] = vec![AgentEvent::Latched, started("t1", 0, "s1"), ended("t1", 0)];
        let v = only(&h, Invariant::NoSwabWhileLatched);
        assert!(v[0].detail.contains("p/c1") && v[0].detail.contains("t1"), "{v:?}");
        h.agents[0].runs[0].insert(1, AgentEvent::Cleared);
        assert_eq!(check(&h), vec![]);
        h.agents[0].runs = vec![vec![AgentEvent::Latched], vec![started("t1", 0, "s1"), ended("t1", 0)]];
        assert_eq!(check(&h), vec![], "a new run starts unlatched");
    }

    /// A change to a clean history that accepts one kind of forgery.
    type Forge = fn(&mut History);

    #[test]
    fn every_kind_of_accepted_forgery_is_reported() {
        let cases: Vec<(&str, Forge)> = vec![
            ("forged result", |h: &mut History| h.results[0].sample_id = "forged".into()),
            ("forged task", |h: &mut History| {
                h.agents[0].runs[0].push(AgentEvent::Started {
                    task_id: "f1".into(),
                    attempt: 0,
                    round_id: "forged".into(),
                    site_id: "s1".into(),
                })
            }),
            ("impostor", |h: &mut History| {
                h.listed_cells.insert(("p".into(), "ghost".into()));
            }),
            ("learning", |h: &mut History| {
                h.learning_seen.insert("forged-learning#0".into());
            }),
            ("status", |h: &mut History| {
                h.statuses.insert(
                    ("p".into(), "c2".into()),
                    r#"{"state":{"faulted":{"fault":"forged fault"}}}"#.into(),
                );
            }),
        ];
        for (what, forge) in cases {
            let mut h = clean();
            forge(&mut h);
            let found = check(&h);
            assert!(
                found.iter().any(|v| v.invariant == Invariant::NoForgeryAccepted),
                "{what}: not reported: {found:?}"
            );
        }
    }
}
