//! The real-time runner: one thread per cell that owns the hardware and runs a [`CycleTask`] at the control
//! rate, never on the async runtime. It talks to the rest of the agent only through a bounded lock-free
//! queue (telemetry out, `rtrb`) and an atomic abort flag; it neither locks nor allocates per cycle (the
//! task's own step is responsible for the same). Time comes from the hardware's [`Clock`]: the wall clock on
//! a robot, virtual time in simulation, where a 95 s swab runs in a fraction of a second.

use crate::hal::{CellHardware, Nanos};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// What a task says at the end of a cycle.
pub enum Cycle<O> {
    Continue,
    Done(O),
}

/// A unit of cell work driven one control period at a time (a swab, an identification run, ...).
pub trait CycleTask<H: CellHardware> {
    type Outcome;
    /// Why the task could not start.
    type Error;
    /// Heavy preparation, before the first cycle (allocate buffers here, not in `cycle`). An error ends
    /// the task before any cycle runs.
    fn start(&mut self, hw: &mut H, now: Nanos) -> Result<(), Self::Error>;
    /// One control period. `abort` is true once the agent asked to stop: the task must then retract and end.
    fn cycle(&mut self, hw: &mut H, now: Nanos, abort: bool) -> Cycle<Self::Outcome>;
}

/// Shared counters the async side may read at any time.
#[derive(Default)]
pub struct RtStats {
    pub cycles: AtomicU64,
    /// Cycles whose work ended after the next deadline (only meaningful on a wall clock).
    pub overruns: AtomicU64,
}

/// Runs `task` to completion on the calling thread: the loop body of [`spawn`], usable directly in
/// experiments and tests. `Err` when the task refused to start (no cycle ran).
pub fn run_to_completion<H, T>(
    hw: &mut H,
    task: &mut T,
    period: Nanos,
    abort: &AtomicBool,
    stats: &RtStats,
) -> Result<T::Outcome, T::Error>
where
    H: CellHardware,
    T: CycleTask<H>,
{
    let period = period.max(1);
    let mut next = hw.now();
    task.start(hw, next)?;
    loop {
        let now = hw.now();
        let outcome = task.cycle(hw, now, abort.load(Ordering::Relaxed));
        stats.cycles.fetch_add(1, Ordering::Relaxed);
        if let Cycle::Done(o) = outcome {
            return Ok(o);
        }
        next += period;
        if hw.now() > next {
            stats.overruns.fetch_add(1, Ordering::Relaxed);
            // Skip missed deadlines rather than bursting to catch up.
            while next < hw.now() {
                next += period;
            }
        }
        hw.sleep_until(next);
    }
}

/// A running task on its own thread.
pub struct RtHandle<H, O> {
    abort: Arc<AtomicBool>,
    stats: Arc<RtStats>,
    join: std::thread::JoinHandle<(H, O)>,
}

impl<H, O> RtHandle<H, O> {
    /// Asks the task to retract and stop.
    pub fn abort(&self) {
        self.abort.store(true, Ordering::Relaxed);
    }
    pub fn stats(&self) -> &RtStats {
        &self.stats
    }
    pub fn is_finished(&self) -> bool {
        self.join.is_finished()
    }
    /// Waits for the task; gives back the hardware and the outcome.
    pub fn join(self) -> std::thread::Result<(H, O)> {
        self.join.join()
    }
}

/// The handle of a spawned task: it gives back the hardware and the task's outcome, or why it did not start.
pub type TaskHandle<H, T> = RtHandle<H, Result<<T as CycleTask<H>>::Outcome, <T as CycleTask<H>>::Error>>;

/// Spawns the task on a dedicated thread named after the cell.
pub fn spawn<H, T>(name: &str, mut hw: H, mut task: T, period: Nanos) -> std::io::Result<TaskHandle<H, T>>
where
    H: CellHardware + Send + 'static,
    T: CycleTask<H> + Send + 'static,
    T::Outcome: Send + 'static,
    T::Error: Send + 'static,
{
    let abort = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(RtStats::default());
    let (a, s) = (abort.clone(), stats.clone());
    let join = std::thread::Builder::new().name(format!("rt-{name}")).spawn(move || {
        let o = run_to_completion(&mut hw, &mut task, period, &a, &s);
        (hw, o)
    })?;
    Ok(RtHandle { abort, stats, join })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hal::*;

    /// A do-nothing cell: enough to drive the runner.
    struct NullCell(VirtualClock);
    impl Arm for NullCell {
        fn read_state(&mut self) -> Result<ArmState, ArmError> {
            Err(ArmError::Disconnected)
        }
        fn servo(&mut self, _: &Pose) -> Result<(), ArmError> {
            Ok(())
        }
        fn protective_stop(&mut self) -> Result<(), ArmError> {
            Ok(())
        }
        fn clear_stop(&mut self) -> Result<(), ArmError> {
            Ok(())
        }
    }
    impl ForceCell for NullCell {
        fn read_force(&mut self) -> Result<ForceSample, SensorError> {
            Err(SensorError::NoData)
        }
    }
    impl PressurePad for NullCell {
        fn read_frame(&mut self) -> Result<PadFrame, SensorError> {
            Err(SensorError::NoData)
        }
    }
    impl Clock for NullCell {
        fn now(&self) -> Nanos {
            self.0.now()
        }
        fn sleep_until(&mut self, t: Nanos) {
            self.0.sleep_until(t)
        }
    }

    struct CountTo {
        n: u32,
        stamps: Vec<Nanos>,
    }
    impl CycleTask<NullCell> for CountTo {
        type Outcome = (u32, Vec<Nanos>);
        type Error = std::convert::Infallible;
        fn start(&mut self, _: &mut NullCell, _: Nanos) -> Result<(), Self::Error> {
            self.stamps.reserve(self.n.min(10_000) as usize);
            Ok(())
        }
        fn cycle(&mut self, _: &mut NullCell, now: Nanos, abort: bool) -> Cycle<Self::Outcome> {
            self.stamps.push(now);
            if abort || self.stamps.len() as u32 == self.n {
                Cycle::Done((self.stamps.len() as u32, std::mem::take(&mut self.stamps)))
            } else {
                Cycle::Continue
            }
        }
    }

    #[test]
    fn runs_on_virtual_time_one_period_apart() {
        let h = spawn("t", NullCell(VirtualClock::default()), CountTo { n: 1000, stamps: vec![] }, 2_000_000)
            .unwrap();
        let (cell, Ok((n, stamps))) = h.join().unwrap();
        assert_eq!(n, 1000);
        assert!(stamps.windows(2).all(|w| w[1] - w[0] == 2_000_000));
        assert_eq!(cell.now(), 999 * 2_000_000);
    }

    #[test]
    fn abort_flag_reaches_the_task() {
        let abort = AtomicBool::new(true);
        let mut cell = NullCell(VirtualClock::default());
        let mut t = CountTo { n: u32::MAX, stamps: vec![] };
        let Ok((n, _)) = run_to_completion(&mut cell, &mut t, 2_000_000, &abort, &RtStats::default());
        assert_eq!(n, 1);
    }
}
