//! Live telemetry while the swab runs: [`TelemetryFeed`] turns the swab's tap events (drained on a thread of
//! the worker's, never the real-time one: the loop only pushes into the lock-free tap) into decimated
//! [`TelemetrySample`]s for the link's publisher, each numbered so that a receiver sees what it lost.

use swab_common::proto::{TaskAssignment, TaskRef, TelemetrySample, PROTO_VERSION};

use crate::cell::tap::TapEvent;
use crate::hal::PAD_CELLS;

/// One sample in this many carries the pad frame (50 Hz samples: the pad at 10 Hz, ~3 KiB each).
pub(crate) const PAD_EVERY: u64 = 5;

/// The decimator of one task attempt's telemetry.
pub(crate) struct TelemetryFeed {
    plant: String,
    cell: String,
    task: TaskRef,
    /// One sample every this many control cycles (at least 1).
    every: usize,
    cycles: usize,
    /// The next sample's sequence number.
    seq: u64,
    /// The last pad frame the tap carried.
    pad: Option<[[f32; PAD_CELLS]; PAD_CELLS]>,
}

impl TelemetryFeed {
    /// A feed for `task` publishing one sample every `every` cycles.
    pub(crate) fn new(task: &TaskAssignment, every: usize) -> Self {
        Self {
            plant: task.plant.clone(),
            cell: task.cell.clone(),
            task: TaskRef { task_id: task.task_id.clone(), attempt: task.attempt },
            every: every.max(1),
            cycles: 0,
            seq: 0,
            pad: None,
        }
    }

    /// Samples published so far.
    pub(crate) fn published(&self) -> u64 {
        self.seq
    }

    /// What one tap event adds: a sample on every `every`-th cycle (the first included), stamped
    /// `wall_ms`. Cycles whose numbers are not finite are skipped (the receiver refuses them), without a
    /// sequence number, so that a gap still means a loss in transit.
    pub(crate) fn on_event(&mut self, event: &TapEvent, wall_ms: u64) -> Option<TelemetrySample> {
        let cycle = match event {
            TapEvent::PadFrame(p) => {
                self.pad = Some(p.forces);
                return None;
            }
            TapEvent::Safety(_) => return None,
            TapEvent::Cycle(c) => c,
        };
        let due = self.cycles % self.every == 0;
        self.cycles += 1;
        let row = &cycle.row;
        if !due || ![row.t_s, row.force_n, row.force_ref_n, row.roll_rad].iter().all(|v| v.is_finite()) {
            return None;
        }
        let centroid_mm =
            row.centroid.map(|c| [c[0] * 1000.0, c[1] * 1000.0]).filter(|c| c.iter().all(|v| v.is_finite()));
        let pad_n = if self.seq % PAD_EVERY == 0 {
            self.pad
                .as_ref()
                .map(|f| f.iter().flatten().copied().collect::<Vec<f32>>())
                .filter(|v| v.iter().all(|x| x.is_finite()))
        } else {
            None
        };
        let sample = TelemetrySample {
            proto: PROTO_VERSION,
            plant: self.plant.clone(),
            cell: self.cell.clone(),
            task: self.task.clone(),
            seq: self.seq,
            wall_ms,
            t_s: row.t_s,
            phase: format!("{:?}", row.phase).to_lowercase(),
            force_n: row.force_n,
            force_ref_n: row.force_ref_n,
            centroid_mm,
            centroid_error_mm: row.centroid_error_m.map(|e| e * 1000.0).filter(|e| e.is_finite()),
            roll_rad: row.roll_rad,
            pad_n,
        };
        self.seq += 1;
        Some(sample)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::tap::{CycleSample, PadSample};
    use swab_common::plan::ZigzagSpec;
    use swab_common::proto::{Site, Validate};
    use swab_common::trace::{ControlMode, Phase, TraceRow};

    fn task() -> TaskAssignment {
        TaskAssignment {
            proto: PROTO_VERSION,
            task_id: "t-1".into(),
            attempt: 2,
            idempotency_key: "t-1#2".into(),
            round_id: "r1".into(),
            plant: "plant-a".into(),
            cell: "cell-1".into(),
            site: Site { id: "s1".into(), zone: 1, location: "l".into(), area_cm2: 100.0 },
            plan: ZigzagSpec::default(),
            target_force_n: 10.0,
            tool_type: "sponge-std".into(),
            min_bundle_version: None,
            offer_deadline_ms: None,
        }
    }

    fn cycle(k: usize, force_n: f64) -> TapEvent {
        let row = TraceRow {
            t_s: k as f64 * 0.002,
            phase: Phase::Track,
            mode: ControlMode::Force,
            force_n,
            force_ref_n: 10.0,
            roll_rad: 0.1,
            tcp: [0.0; 3],
            plan_xy: [0.0; 2],
            region: 0,
            beta: 0.0,
            centroid: Some([0.001, -0.002]),
            centroid_error_m: Some(0.003),
            fuzzy_en: None,
            misaligned: false,
            unstable: false,
            tilt_rad: 0.0,
            lead_m: 0.0,
        };
        TapEvent::Cycle(CycleSample {
            t_ns: k as u64 * 2_000_000,
            row,
            tcp_orientation: [0.0, 0.0, 0.0, 1.0],
        })
    }

    #[test]
    fn one_sample_per_decimation_window_numbered_without_gaps_and_carrying_the_pad() {
        let task = task();
        let mut feed = TelemetryFeed::new(&task, 10);
        let mut forces = [[0.0f32; PAD_CELLS]; PAD_CELLS];
        forces[3][4] = 2.5;
        let mut out = Vec::new();
        for k in 0..100 {
            if k == 1 {
                feed.on_event(
                    &TapEvent::PadFrame(PadSample { t_ns: 0, seq: 1, phase: Phase::Track, forces }),
                    7,
                );
            }
            // A NaN force on a due cycle is skipped without consuming a sequence number.
            let f = if k == 20 { f64::NAN } else { 9.0 };
            out.extend(feed.on_event(&cycle(k, f), 1_000 + k as u64));
        }
        assert_eq!(out.len(), 9, "cycles 0, 10, ..., 90 less the NaN one at 20");
        assert_eq!(out.iter().map(|s| s.seq).collect::<Vec<_>>(), (0..9).collect::<Vec<_>>());
        assert_eq!(feed.published(), 9);
        let s = &out[1];
        assert_eq!(
            (s.plant.as_str(), s.cell.as_str(), s.task.task_id.as_str(), s.task.attempt),
            ("plant-a", "cell-1", "t-1", 2)
        );
        assert_eq!(s.wall_ms, 1_010);
        assert_eq!(s.centroid_mm, Some([1.0, -2.0]));
        assert!((s.centroid_error_mm.unwrap() - 3.0).abs() < 1e-12);
        // Before the first frame there is no pad; after it, every PAD_EVERY-th sample carries it.
        assert!(out[0].pad_n.is_none());
        let with_pad: Vec<u64> = out.iter().filter(|s| s.pad_n.is_some()).map(|s| s.seq).collect();
        assert_eq!(with_pad, vec![5]);
        let pad = out[5].pad_n.as_ref().unwrap();
        assert_eq!(pad[3 * PAD_CELLS + 4], 2.5);
        for s in &out {
            s.validate().expect("valid on the wire");
        }
    }
}
