//! Writing a recording: [`RecordingWriter`] turns tap events into MCAP messages (chunked, zstd), and
//! [`spawn_recorder`] runs one on its own non-real-time thread, draining a [`TapReceiver`].

use super::tap::{TapEvent, TapReceiver};
use super::{fault_code, RecordError, RecordingMeta};
use crate::cell::swab::SwabOutcome;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use swab_host::recording::messages::*;

/// The `swab_task` record as written: the metadata, the pad grid's colour range and the version of the
/// agent that wrote it.
fn meta_map(meta: &RecordingMeta) -> BTreeMap<String, String> {
    let mut m = meta.to_map();
    m.insert("agent_version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert("pad_range_mn".into(), format!("{},{}", PAD_RANGE_MN.0, PAD_RANGE_MN.1));
    m
}

/// How recordings are written.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct RecorderConfig {
    /// Target uncompressed chunk size, bytes.
    pub chunk_size: u64,
    /// Swab time between forced flushes (chunk closed and written to disk), s: what a process death can
    /// lose at most.
    pub flush_every_s: f64,
    /// zstd level (0: the library's default, 3).
    pub compression_level: u32,
    /// How long the recorder thread sleeps when the queue is empty.
    pub poll: Duration,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self { chunk_size: 1 << 20, flush_every_s: 1.0, compression_level: 0, poll: Duration::from_millis(5) }
    }
}

impl RecorderConfig {
    pub fn validate(&self) -> Result<(), RecordError> {
        if self.chunk_size == 0 {
            return Err(RecordError::InvalidConfig { field: "chunk_size", why: "must be > 0".into() });
        }
        if !(self.flush_every_s.is_finite() && self.flush_every_s > 0.0) {
            return Err(RecordError::InvalidConfig {
                field: "flush_every_s",
                why: format!("{} must be finite and > 0", self.flush_every_s),
            });
        }
        if self.compression_level > 22 {
            return Err(RecordError::InvalidConfig {
                field: "compression_level",
                why: format!("{} is above zstd's maximum 22", self.compression_level),
            });
        }
        Ok(())
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingSummary {
    pub path: PathBuf,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// Events the tap discarded (queue full).
    pub dropped: u64,
}

/// Writes one recording file.
pub struct RecordingWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: [u16; TOPICS.len()],
    counts: [u64; TOPICS.len()],
    start_unix_ns: u64,
    site_origin_m: [f64; 3],
    pad_cell_m: f64,
    flush_every_ns: u64,
    last_flush_ns: u64,
    grid_bytes: Vec<u8>,
    json: Vec<u8>,
}

fn topic_index(topic: &str) -> usize {
    TOPICS.iter().position(|t| *t == topic).expect("a known topic")
}

impl RecordingWriter {
    /// Creates `path` (its directory must exist) and writes the header, schemas, channels and the task
    /// metadata.
    pub fn create(path: &Path, meta: &RecordingMeta, cfg: &RecorderConfig) -> Result<Self, RecordError> {
        meta.validate()?;
        cfg.validate()?;
        let merr = |source| RecordError::Mcap { path: path.display().to_string(), source };
        let file = File::create(path)
            .map_err(|source| RecordError::Io { path: path.display().to_string(), source })?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(cfg.compression_level)
            // One thread: the recorder shares the agent's cores with the real-time loop.
            .compression_threads(0)
            .chunk_size(Some(cfg.chunk_size))
            .profile("")
            .create(BufWriter::new(file))
            .map_err(merr)?;
        writer
            .write_metadata(&mcap::records::Metadata { name: META_TASK.into(), metadata: meta_map(meta) })
            .map_err(merr)?;
        let mut channels = [0u16; TOPICS.len()];
        for (i, topic) in TOPICS.iter().enumerate() {
            let (name, schema) = schema_for(topic).expect("every topic has a schema");
            let sid = writer.add_schema(name, "jsonschema", schema.to_string().as_bytes()).map_err(merr)?;
            channels[i] = writer.add_channel(sid, topic, "json", &BTreeMap::new()).map_err(merr)?;
        }
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            channels,
            counts: [0; TOPICS.len()],
            start_unix_ns: meta.start_unix_ns,
            site_origin_m: meta.site_origin_m,
            pad_cell_m: meta.pad_cell_m,
            flush_every_ns: (cfg.flush_every_s * 1e9) as u64,
            last_flush_ns: 0,
            grid_bytes: Vec::with_capacity(crate::hal::PAD_CELLS * crate::hal::PAD_CELLS * 2),
            json: Vec::with_capacity(16 * 1024),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn put<T: serde::Serialize>(&mut self, topic: &str, t_ns: u64, msg: &T) -> Result<(), RecordError> {
        let i = topic_index(topic);
        self.json.clear();
        serde_json::to_writer(&mut self.json, msg)
            .map_err(|e| RecordError::Encode { topic: TOPICS[i], detail: e.to_string() })?;
        let time = self.start_unix_ns.saturating_add(t_ns);
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[i],
            sequence: self.counts[i] as u32,
            log_time: time,
            publish_time: time,
        };
        self.writer
            .write_to_known_channel(&header, &self.json)
            .map_err(|source| RecordError::Mcap { path: self.path.display().to_string(), source })?;
        self.counts[i] += 1;
        Ok(())
    }

    /// Writes one tap event as its messages; flushes every `flush_every_s` of swab time.
    pub fn write(&mut self, event: &TapEvent) -> Result<(), RecordError> {
        let t_ns = event.t_ns();
        let timestamp = Time::from_nanos(self.start_unix_ns.saturating_add(t_ns));
        let t_s = rounded(crate::hal::nanos_to_secs(t_ns), decimals::TIME);
        // Values at the resolution the recording keeps (`decimals`): forces, lengths, angles, ratios.
        let n = |x: f64| rounded(x, decimals::FORCE);
        let m = |x: f64| rounded(x, decimals::LENGTH);
        let rad = |x: f64| rounded(x, decimals::ANGLE);
        let ratio = |x: f64| rounded(x, decimals::RATIO);
        match event {
            TapEvent::Cycle(c) => {
                let r = &c.row;
                self.put(
                    TOPIC_FORCE,
                    t_ns,
                    &ForceMsg { timestamp, t_s, measured_n: n(r.force_n), reference_n: n(r.force_ref_n) },
                )?;
                self.put(TOPIC_ROLL, t_ns, &RollMsg { timestamp, t_s, roll_rad: rad(r.roll_rad) })?;
                let [x, y, z, w] = c.tcp_orientation.map(|q| rounded(q, decimals::QUATERNION));
                let tool = FrameTransform {
                    timestamp,
                    parent_frame_id: FRAME_WORLD.into(),
                    child_frame_id: FRAME_TOOL.into(),
                    translation: Vector3 { x: m(r.tcp[0]), y: m(r.tcp[1]), z: m(r.tcp[2]) },
                    rotation: Quaternion { x, y, z, w },
                };
                self.put(TOPIC_TF, t_ns, &FrameTransforms { transforms: vec![tool] })?;
                self.put(
                    TOPIC_PHASE,
                    t_ns,
                    &PhaseMsg {
                        timestamp,
                        t_s,
                        phase: r.phase,
                        phase_id: phase_id(r.phase),
                        mode: r.mode,
                        mode_id: mode_id(r.mode),
                    },
                )?;
                self.put(
                    TOPIC_REGION,
                    t_ns,
                    &RegionMsg { timestamp, t_s, region: r.region as u32, beta: ratio(r.beta) },
                )?;
                if let (Some([cx, cy]), Some(d)) = (r.centroid, r.centroid_error_m) {
                    self.put(
                        TOPIC_CENTROID,
                        t_ns,
                        &CentroidMsg {
                            timestamp,
                            t_s,
                            x_m: m(cx),
                            y_m: m(cy),
                            plan_x_m: m(r.plan_xy[0]),
                            plan_y_m: m(r.plan_xy[1]),
                            error_m: m(d),
                            misaligned: r.misaligned,
                            unstable: r.unstable,
                        },
                    )?;
                    // A new D entered the FuzzyEn window this cycle: the value is current, not held.
                    if let Some(v) = r.fuzzy_en {
                        self.put(TOPIC_FUZZY, t_ns, &FuzzyMsg { timestamp, t_s, fuzzy_en: ratio(v) })?;
                    }
                }
            }
            TapEvent::PadFrame(p) => {
                let [x, y, z] = self.site_origin_m;
                let site = FrameTransform {
                    timestamp,
                    parent_frame_id: FRAME_WORLD.into(),
                    child_frame_id: FRAME_SITE.into(),
                    translation: Vector3 { x, y, z },
                    rotation: Quaternion::IDENTITY,
                };
                self.put(TOPIC_TF, t_ns, &FrameTransforms { transforms: vec![site] })?;
                let cells = p.forces.iter().flatten();
                let total_n = n(cells.clone().map(|v| *v as f64).sum());
                let peak_n = n(cells.map(|v| *v as f64).fold(0.0, f64::max));
                self.put(
                    TOPIC_PAD_FRAME,
                    t_ns,
                    &PadFrameMsg { timestamp, t_s, seq: p.seq, phase: p.phase, total_n, peak_n },
                )?;
                let grid = GridMsg::pad(timestamp, &p.forces, self.pad_cell_m, &mut self.grid_bytes);
                self.put(TOPIC_PAD_GRID, t_ns, &grid)?;
            }
            TapEvent::Safety(s) => {
                let (kind, code) = fault_code(&s.fault);
                let reason = s.fault.to_string();
                let detail = serde_json::to_value(s.fault)
                    .map_err(|e| RecordError::Encode { topic: TOPIC_SAFETY, detail: e.to_string() })?;
                self.put(
                    TOPIC_SAFETY,
                    t_ns,
                    &SafetyMsg {
                        timestamp,
                        t_s,
                        phase: s.phase,
                        kind: kind.into(),
                        code,
                        reason: reason.clone(),
                        detail,
                    },
                )?;
                self.put(
                    TOPIC_LOG,
                    t_ns,
                    &LogMsg {
                        timestamp,
                        level: 4,
                        message: format!("fault {kind} (code {code}) in {:?}: {reason}", s.phase),
                        name: "safety".into(),
                        file: String::new(),
                        line: 0,
                    },
                )?;
            }
        }
        if t_ns.saturating_sub(self.last_flush_ns) >= self.flush_every_ns {
            self.last_flush_ns = t_ns;
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk and pushes everything written so far to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer
            .flush()
            .map_err(|source| RecordError::Mcap { path: self.path.display().to_string(), source })
    }

    /// Messages written so far, per topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        TOPICS.iter().zip(self.counts).map(|(t, n)| (t.to_string(), n)).collect()
    }

    /// Writes the `swab_end` metadata (counts, drops, outcome when known) and the summary section.
    pub fn finish(
        mut self,
        dropped: u64,
        outcome: Option<&SwabOutcome>,
    ) -> Result<RecordingSummary, RecordError> {
        let merr = |source| RecordError::Mcap { path: self.path.display().to_string(), source };
        let mut end: BTreeMap<String, String> =
            self.counts().into_iter().map(|(t, n)| (format!("count:{t}"), n.to_string())).collect();
        end.insert("dropped".into(), dropped.to_string());
        match outcome {
            Some(o) => {
                end.insert("complete".into(), o.complete().to_string());
                end.insert("last_phase".into(), format!("{:?}", o.last_phase));
                end.insert("fault".into(), o.fault.map(|f| f.to_string()).unwrap_or_default());
                end.insert(
                    "metrics".into(),
                    serde_json::to_string(&o.metrics)
                        .map_err(|e| RecordError::Encode { topic: "metadata", detail: e.to_string() })?,
                );
            }
            None => {
                end.insert("complete".into(), "unknown".into());
            }
        }
        self.writer
            .write_metadata(&mcap::records::Metadata { name: META_END.into(), metadata: end })
            .map_err(merr)?;
        self.writer.finish().map_err(merr)?;
        Ok(RecordingSummary { path: self.path.clone(), counts: self.counts(), dropped })
    }
}

/// A recorder running on its own thread.
pub struct RecorderHandle {
    stop: Arc<AtomicBool>,
    join: Option<std::thread::JoinHandle<Result<(RecordingWriter, TapReceiver), RecordError>>>,
}

/// Creates the recording file (errors here, on the caller's thread: bad path, bad metadata) and starts a
/// thread that drains `rx` into it until [`RecorderHandle::finish`].
pub fn spawn_recorder(
    path: &Path,
    meta: &RecordingMeta,
    mut rx: TapReceiver,
    cfg: &RecorderConfig,
) -> Result<RecorderHandle, RecordError> {
    let mut writer = RecordingWriter::create(path, meta, cfg)?;
    let stop = Arc::new(AtomicBool::new(false));
    let stop_t = stop.clone();
    let poll = cfg.poll;
    let join = std::thread::Builder::new()
        .name(format!("rec-{}", meta.task_id))
        .spawn(move || {
            rx.drain_until(&stop_t, poll, |ev| writer.write(ev))?;
            Ok((writer, rx))
        })
        .map_err(|e| RecordError::Thread(e.to_string()))?;
    Ok(RecorderHandle { stop, join: Some(join) })
}

impl RecorderHandle {
    /// Drains what the tap has pushed, writes the end record (with the swab's outcome when given) and
    /// closes the file. Call it after the swab ended (its last push is then already queued).
    pub fn finish(mut self, outcome: Option<&SwabOutcome>) -> Result<RecordingSummary, RecordError> {
        self.stop.store(true, Ordering::Release);
        let join = self.join.take().expect("joined once");
        let (writer, rx) =
            join.join().map_err(|_| RecordError::Thread("the recorder thread panicked".into()))??;
        writer.finish(rx.dropped(), outcome)
    }
}

impl Drop for RecorderHandle {
    fn drop(&mut self) {
        // Not finished: stop the thread; the writer's own drop still closes the file.
        self.stop.store(true, Ordering::Release);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}
