//! The FSR and pad drivers against their simulators over real pseudo-terminals.
//! Waits are bounded by generous deadlines; assertions are on counters, values and orderings.

use std::time::Duration;

use swab_agent::drivers::serial::{
    FsrSerial, FsrSimulator, Injection, PadSerial, PadSimulator, SerialConfig,
};
use swab_agent::hal::WallClock;
use swab_agent::hal::{Clock, ForceCell, PressurePad, SensorError, PAD_CELLS};

use crate::common::wait_for;

/// The FSR simulator's signal: a ramp, so every sample's value is checkable against its sequence number.
fn adc_of(seq: u32) -> u16 {
    (seq % 4000) as u16
}

fn pad_cell(seq: u32, r: usize, c: usize) -> u16 {
    ((seq as usize * 7 + r * PAD_CELLS + c) % 4096) as u16
}

#[test]
fn fsr_faults_are_counted_and_never_passed_on() {
    let sim = FsrSimulator::spawn(Duration::from_millis(1), adc_of).expect("pty simulator");
    let clock = WallClock::default();
    let mut cfg = SerialConfig::fsr(sim.path());
    // Generous on a loaded CI machine: this test is about framing, the staleness test below about time.
    cfg.stale_after = Duration::from_millis(500);
    let mut fsr = FsrSerial::open(cfg, clock).expect("open the pty slave");
    wait_for(5, "20 good frames", || (fsr.stats().frames_ok >= 20).then_some(()));
    let base = fsr.stats();
    let sim_base = sim.stats();

    for _ in 0..5 {
        sim.inject(Injection::Corrupt);
        sim.inject(Injection::Truncate);
    }
    sim.inject(Injection::SkipSeq(7));
    sim.inject(Injection::Noise(13));
    for _ in 0..3 {
        sim.inject(Injection::OutOfRange);
    }
    // Read as the loop would while the faults go by; every sample passed on must be intact.
    let mut seen = 0u64;
    let mut last_seq = None;
    wait_for(5, "the faults to be sent and 50 more frames", || {
        if let Ok(s) = fsr.read_force() {
            assert_eq!(s.adc, adc_of(s.seq), "a damaged sample was passed on: {s:?}");
            if last_seq != Some(s.seq) {
                assert!(last_seq.is_none_or(|l| s.seq > l), "sequence went back");
                last_seq = Some(s.seq);
                seen += 1;
            }
        }
        (sim.injections_done() && fsr.stats().frames_ok >= base.frames_ok + 50).then_some(())
    });
    let s = fsr.stats();
    let overflow = sim.stats().overflowed - sim_base.overflowed;
    assert_eq!(s.corrupt - base.corrupt, 5);
    assert_eq!(s.truncated - base.truncated, 5);
    assert_eq!(s.rejected - base.rejected, 3, "ADC 4096 has a valid CRC but is impossible");
    // 7 skipped numbers, plus the 13 damaged frames whose numbers never arrived intact, plus any frame the
    // simulator could not write (the pty was full).
    assert_eq!(s.dropped - base.dropped, 7 + 13 + overflow);
    assert!(s.bytes_skipped >= base.bytes_skipped + 13, "the noise bytes were skipped");
    assert_eq!(s.seq_resets, 0);
    assert!(seen > 0);
}

#[test]
fn fsr_going_quiet_raises_a_staleness_fault_and_recovers() {
    let sim = FsrSimulator::spawn(Duration::from_millis(1), adc_of).expect("pty simulator");
    let clock = WallClock::default();
    let cfg = SerialConfig::fsr(sim.path());
    let stale_after = cfg.stale_after.as_nanos() as u64;
    assert_eq!(stale_after, 20_000_000, "the backstop: 10 control cycles of 2 ms");
    let mut fsr = FsrSerial::open(cfg, clock).expect("open the pty slave");
    wait_for(5, "a fresh sample", || fsr.read_force().ok());
    sim.set_paused(true);
    let mut last_ok_read = 0;
    let (err, t_err) = wait_for(5, "the staleness fault", || {
        let t = clock.now();
        match fsr.read_force() {
            Ok(_) => {
                last_ok_read = t;
                None
            }
            Err(e) => Some((e, clock.now())),
        }
    });
    assert_eq!(err, SensorError::Stale);
    let s = fsr.stats();
    let last_rx = s.last_rx.expect("frames were received");
    // The fault is raised only once the newest frame is older than 20 ms, and any read that still succeeded
    // saw a frame at most 20 ms old: nothing past the backstop is ever passed on.
    assert!(t_err - last_rx > stale_after, "fault too early");
    assert!(last_ok_read.saturating_sub(last_rx) <= stale_after, "a stale sample was passed on");
    assert_eq!(s.stale_faults, 1);
    // Repeated reads during the silence stay faulted and count one fault, not one per read.
    assert_eq!(fsr.read_force(), Err(SensorError::Stale));
    assert_eq!(fsr.stats().stale_faults, 1);
    sim.set_paused(false);
    let sample = wait_for(5, "fresh samples after the device resumes", || fsr.read_force().ok());
    assert_eq!(sample.adc, adc_of(sample.seq));
    assert_eq!(fsr.stats().stale_faults, 1);
}

#[test]
fn unplugged_device_reports_disconnected() {
    let sim = FsrSimulator::spawn(Duration::from_millis(1), adc_of).expect("pty simulator");
    let mut cfg = SerialConfig::fsr(sim.path());
    cfg.stale_after = Duration::from_millis(500);
    let mut fsr = FsrSerial::open(cfg, WallClock::default()).expect("open the pty slave");
    wait_for(5, "a fresh sample", || fsr.read_force().ok());
    drop(sim); // closes the pty master: the line hangs up
    wait_for(5, "the link loss", || fsr.stats().link_lost.then_some(()));
    assert_eq!(fsr.read_force(), Err(SensorError::Disconnected));
}

#[test]
fn pad_frames_arrive_intact_and_faults_are_skipped() {
    let sim = PadSimulator::spawn(Duration::from_millis(10), |seq, cells| {
        for (r, row) in cells.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = pad_cell(seq, r, c);
            }
        }
    })
    .expect("pty simulator");
    let mut cfg = SerialConfig::pad(sim.path());
    cfg.stale_after = Duration::from_millis(500);
    let mut pad = PadSerial::open(cfg, WallClock::default()).expect("open the pty slave");
    let first = wait_for(5, "a first frame", || pad.read_frame().ok());
    let base = pad.stats();
    for _ in 0..3 {
        sim.inject(Injection::Corrupt);
        sim.inject(Injection::Truncate);
    }
    sim.inject(Injection::OutOfRange);
    let mut frames = vec![first];
    wait_for(8, "the faults to pass and 10 more frames", || {
        if let Ok(f) = pad.read_frame() {
            if frames.last().map(|l| l.seq) != Some(f.seq) {
                frames.push(f);
            }
        }
        (sim.injections_done() && pad.stats().frames_ok >= base.frames_ok + 10).then_some(())
    });
    for f in &frames {
        for r in 0..PAD_CELLS {
            for c in 0..PAD_CELLS {
                assert_eq!(f.cells[r][c], pad_cell(f.seq, r, c), "frame {} cell [{r}][{c}]", f.seq);
            }
        }
    }
    let s = pad.stats();
    assert_eq!(s.corrupt - base.corrupt, 3);
    assert_eq!(s.truncated - base.truncated, 3);
    assert_eq!(s.rejected - base.rejected, 1, "a well-formed frame of the wrong device");
    assert!(frames.windows(2).all(|w| w[1].seq > w[0].seq && w[1].stamp >= w[0].stamp));
}

#[test]
fn pad_staleness_backstop_is_five_frame_periods() {
    let sim =
        PadSimulator::spawn(Duration::from_millis(10), |_, cells| cells[0][0] = 1).expect("pty simulator");
    let cfg = SerialConfig::pad(sim.path());
    assert_eq!(cfg.stale_after, Duration::from_millis(50));
    let mut pad = PadSerial::open(cfg, WallClock::default()).expect("open the pty slave");
    wait_for(5, "a first frame", || pad.read_frame().ok());
    sim.set_paused(true);
    assert_eq!(wait_for(5, "the staleness fault", || pad.read_frame().err()), SensorError::Stale);
    assert_eq!(pad.stats().stale_faults, 1);
}

#[test]
fn opening_a_missing_device_is_a_typed_error() {
    let err = FsrSerial::open(SerialConfig::fsr("/nonexistent/ttyFSR"), WallClock::default()).err().unwrap();
    assert!(
        matches!(err, swab_agent::drivers::DriverError::Serial { ref path, .. } if path == "/nonexistent/ttyFSR")
    );
}
