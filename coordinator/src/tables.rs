//! The plant manager's tables: fleet status and results, as `swabctl` and the demo print them.

use swab_common::proto::{self, FleetStatus, Outcome, RoundView, StoredResult};

/// Rounds, one line each: tasks per state, then the cancellation if any.
pub fn rounds_table(rounds: &[RoundView]) -> String {
    let mut out = format!("{:<24} {:>14} {:>5}  progress\n", "round", "created_ms", "tasks");
    for r in rounds {
        let states = r.states.iter().map(|(s, n)| format!("{n} {s}")).collect::<Vec<_>>().join(", ");
        out += &format!("{:<24} {:>14} {:>5}  {states}\n", r.round_id, r.created_ms, r.tasks);
        if let Some(c) = &r.cancelled {
            out += &format!("{:<24} cancelled at {}: {}\n", "", c.at_ms, c.reason);
        }
    }
    out
}

/// The fleet status table: one line per cell, then pending tasks, current bundles and rollouts.
pub fn status_table(s: &FleetStatus) -> String {
    let mut out = format!(
        "{:<12} {:<12} {:<5} {:<10} {:>5} {:>6} {:>7}  refusal\n",
        "plant", "cell", "live", "state", "queue", "outbox", "bundle"
    );
    for c in &s.cells {
        let st = c.last_status.as_ref();
        let state = st.map(|s| match &s.state {
            proto::CellState::Idle => "idle".to_string(),
            proto::CellState::Busy { .. } => "busy".to_string(),
            proto::CellState::Faulted { fault, .. } => format!("FAULT {fault}"),
        });
        out += &format!(
            "{:<12} {:<12} {:<5} {:<10} {:>5} {:>6} {:>7}  {}\n",
            c.plant,
            c.cell,
            if c.live { "yes" } else { "no" },
            state.unwrap_or_else(|| "-".into()),
            st.map(|s| s.queue_len).unwrap_or(0),
            st.map(|s| s.outbox_len).unwrap_or(0),
            st.and_then(|s| s.bundle.as_ref())
                .map(|b| format!("v{}", b.version))
                .unwrap_or_else(|| "-".into()),
            st.and_then(|s| s.bundle_refusal.as_ref()).map(|r| r.reason.clone()).unwrap_or_default()
        );
    }
    out += &format!(
        "tasks: {} pending, {} assigned, {} unassignable, {} stuck; current bundles: {:?}\n",
        s.pending_tasks,
        s.assigned_tasks,
        s.unassignable.len(),
        s.stuck.len(),
        s.current_bundles
    );
    for t in &s.unassignable {
        out += &format!(
            "unassignable {} (round {}, {} site {}): {}\n",
            t.task_id, t.round_id, t.plant, t.site_id, t.reason
        );
    }
    for t in &s.stuck {
        out += &format!(
            "stuck {} (round {}, {} site {}) on cell {}: {}, since {}\n",
            t.task_id,
            t.round_id,
            t.plant,
            t.site_id,
            t.cell.as_deref().unwrap_or("-"),
            t.reason,
            t.since_ms
        );
    }
    for r in &s.rollouts {
        let f = |v: Option<f64>| v.map(|v| format!("{v:.3} N")).unwrap_or_else(|| "-".into());
        out += &format!(
            "rollout {} v{} (from v{}) canary {}/{}: {} — baseline RMSE {}, canary RMSE {} over {} swabs{}\n",
            r.tool_type,
            r.version,
            r.from_version,
            r.canary.plant,
            r.canary.cell,
            r.state,
            f(r.baseline_rmse_n),
            f(r.canary_rmse_n),
            r.canary_results,
            if r.note.is_empty() { String::new() } else { format!("; {}", r.note) }
        );
    }
    out
}

/// The results table, space-aligned or CSV.
pub fn results_table(results: &[StoredResult], csv: bool) -> String {
    let header = [
        "task",
        "attempt",
        "plant",
        "cell",
        "site",
        "sample",
        "outcome",
        "coverage_pct",
        "force_rmse_n",
        "centroid_mm",
        "fuzzy_en",
        "duration_s",
        "bundle",
        "superseded",
    ];
    let mut rows: Vec<Vec<String>> = vec![header.iter().map(|h| h.to_string()).collect()];
    for s in results {
        let x = &s.report;
        let m = x.metrics.as_ref();
        let f = |v: Option<f64>| v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
        let outcome = match &x.outcome {
            Outcome::Complete => "complete".to_string(),
            Outcome::Incomplete { reason } => format!("incomplete: {reason}"),
            Outcome::HandedBack { reason } => format!("handed back: {reason}"),
        };
        rows.push(vec![
            x.task_id.clone(),
            x.attempt.to_string(),
            x.plant.clone(),
            x.cell.clone(),
            x.site_id.clone(),
            x.sample_id.clone(),
            if csv { format!("\"{}\"", outcome.replace('"', "\"\"")) } else { outcome },
            f(m.map(|m| m.coverage_pct)),
            f(m.map(|m| m.force_rmse_n)),
            f(m.map(|m| m.centroid_error_mm)),
            f(m.map(|m| m.fuzzy_en)),
            f(m.map(|m| m.duration_s)),
            x.bundle_version.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            s.superseded.to_string(),
        ]);
    }
    if csv {
        return rows.iter().map(|r| r.join(",") + "\n").collect();
    }
    // Aligned columns; the outcome (free text) goes last so long reasons don't push the numbers around.
    let order = [0, 1, 2, 3, 4, 7, 8, 9, 10, 11, 12, 13, 5, 6];
    let widths: Vec<usize> =
        (0..header.len()).map(|j| rows.iter().map(|r| r[j].len()).max().unwrap_or(0)).collect();
    rows.iter()
        .map(|r| {
            let cells: Vec<String> = order
                .iter()
                .map(|&j| if j == 6 { r[j].clone() } else { format!("{:<w$}", r[j], w = widths[j]) })
                .collect();
            cells.join("  ").trim_end().to_string() + "\n"
        })
        .collect()
}
