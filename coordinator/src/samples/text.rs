//! Sample records and site histories as people read them in a terminal: local times with their zone,
//! the quality verdict with its reasons, the lab results with who entered them.

use std::fmt::Write;

use swab_common::proto::{FollowUpProposal, Outcome, SampleRecord, SiteHistory, SiteSelection};

use super::local_time;

/// One sample's record, a line per fact.
pub fn sample_text(r: &SampleRecord) -> String {
    let c = &r.custody;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "sample {}{}",
        c.sample_id,
        if r.superseded { "  (superseded: not in force)" } else { "" }
    );
    let site = r
        .site
        .as_ref()
        .map(|s| format!("{}/{} (zone {}, {})", c.plant, s.id, s.zone, s.location))
        .unwrap_or_else(|| format!("{}/{} (no longer registered)", c.plant, c.site_id));
    let _ = writeln!(o, "  site          {site}");
    let _ = writeln!(o, "  round / task  {} / {} attempt {}", c.round_id, c.task_id, c.attempt);
    let _ = writeln!(o, "  dispatched by {}", c.dispatched_by.as_deref().unwrap_or("(not recorded)"));
    let bundle = c.bundle_version.map(|v| format!("v{v}")).unwrap_or_else(|| "(none)".into());
    let _ = writeln!(o, "  collected by  cell {}/{} with {} bundle {bundle}", c.plant, c.cell, r.tool_type);
    if let Some(s) = c.started_at_ms {
        let _ = writeln!(o, "  started       {}", local_time(s));
    }
    let _ = writeln!(o, "  collected     {}", local_time(c.collected_at_ms));
    let _ = writeln!(o, "  received      {} (coordinator)", local_time(c.received_at_ms));
    let outcome = match &r.outcome {
        Outcome::Complete => "complete".to_string(),
        Outcome::Incomplete { reason } => format!("INCOMPLETE: {reason}"),
        Outcome::HandedBack { reason } => format!("handed back: {reason}"),
    };
    let _ = writeln!(o, "  swab          {outcome} at {:.1} N target", r.target_force_n);
    let _ = writeln!(o, "  quality       {}", if r.quality.pass { "PASS" } else { "FAIL" });
    for ch in &r.quality.checks {
        let _ = writeln!(o, "    {} {}", if ch.pass { "ok  " } else { "FAIL" }, ch.reason);
    }
    if r.lab.is_empty() {
        let _ = writeln!(o, "  lab           (no result entered)");
    }
    for (n, l) in r.lab.iter().enumerate() {
        let in_force = if n + 1 == r.lab.len() { "" } else { "  (amended)" };
        let note = if l.note.is_empty() { String::new() } else { format!(" — {}", l.note) };
        let _ = writeln!(
            o,
            "  lab           {} {}{note}, entered by {} at {}{in_force}",
            l.verdict.as_str().to_uppercase(),
            l.organism,
            l.entered_by,
            local_time(l.entered_at_ms)
        );
    }
    o
}

/// Sites with their history: a header line per site with its trend, then its samples newest first.
pub fn sites_text(sites: &[SiteHistory]) -> String {
    let mut o = String::new();
    if sites.is_empty() {
        o.push_str("no sites registered\n");
    }
    for h in sites {
        let t = &h.trend;
        let opt = |v: Option<f64>, unit: &str, d: usize| {
            v.map(|x| format!("{x:.d$}{unit}")).unwrap_or("n/a".into())
        };
        let _ = writeln!(
            o,
            "{}/{} zone {} ({}): {} samples, {} passed quality, {} positive; coverage mean {}, trend {}; force RMSE mean {}",
            h.plant,
            h.site.id,
            h.site.zone,
            h.site.location,
            t.samples,
            t.quality_passed,
            t.positives,
            opt(t.mean_coverage_pct, " %", 1),
            opt(t.coverage_slope_pct, " %/sample", 2),
            opt(t.mean_force_rmse_n, " N", 3),
        );
        for s in &h.samples {
            let lab = match (&s.lab, &s.organism) {
                (Some(v), Some(org)) => format!("{} {org}", v.as_str()),
                _ => "no lab result".into(),
            };
            let _ = writeln!(
                o,
                "  {}  {}  round {}  quality {}  coverage {}  {lab}",
                local_time(s.collected_at_ms),
                s.sample_id,
                s.round_id,
                if s.quality_pass { "pass" } else { "FAIL" },
                opt(s.coverage_pct, " %", 1),
            );
        }
    }
    o
}

/// A follow-up proposal: why, and the sites it covers.
pub fn follow_up_text(p: &FollowUpProposal) -> String {
    let mut o = format!("follow-up for sample {}: {}\n", p.sample_id, p.reason);
    let r = &p.request;
    let _ = writeln!(
        o,
        "  round {} with {} at {:.1} N:",
        r.round_id.as_deref().unwrap_or("(new)"),
        r.tool_type,
        r.target_force_n
    );
    for pl in &r.plants {
        if let SiteSelection::Sites { sites } = &pl.selection {
            for s in sites {
                let _ = writeln!(o, "    {}/{} zone {} ({})", pl.plant, s.id, s.zone, s.location);
            }
        }
    }
    o
}
