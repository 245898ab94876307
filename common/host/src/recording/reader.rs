//! Reading a recording back: channels, metadata, typed messages. A file cut short by a process death
//! (no data-end record, no end magic) is read up to its last complete chunk and reported as truncated.

use super::messages::*;
use super::RecordError;
use super::RecordingMeta;
use serde::de::DeserializeOwned;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One channel of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// The schema the file carries for this channel (JSON Schema text).
    pub schema: String,
    /// Messages read on this channel.
    pub messages: usize,
}

/// One message, undecoded.
#[derive(Debug, Clone, PartialEq)]
pub struct RawMessage {
    pub log_time: u64,
    pub publish_time: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

/// A recording read into memory.
#[derive(Debug, Clone)]
pub struct Recording {
    source: String,
    /// The `swab_task` record (None only if the file was cut before it).
    pub meta: Option<RecordingMeta>,
    /// The `swab_task` record as written, with the keys [`RecordingMeta`] leaves out (`agent_version`,
    /// `pad_range_mn`).
    task: Option<BTreeMap<String, String>>,
    /// The `swab_end` record: counts, drops and outcome (absent when truncated).
    pub end: Option<BTreeMap<String, String>>,
    /// The file ended early: no data-end record or no end magic. Messages up to the cut are kept.
    pub truncated: bool,
    channels: Vec<ChannelInfo>,
    messages: Vec<Vec<RawMessage>>,
}

/// One pad frame read back: its `/pad/frame` message and the cells of its `/pad/grid`.
#[derive(Debug, Clone, PartialEq)]
pub struct PadFrame {
    pub t_s: f64,
    pub seq: u32,
    pub phase: swab_common::trace::Phase,
    /// `forces[row][col]`, N (the grid's mN resolution).
    pub forces: Vec<Vec<f32>>,
}

/// Every channel decoded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SwabSeries {
    pub force: Vec<ForceMsg>,
    pub roll: Vec<RollMsg>,
    pub phase: Vec<PhaseMsg>,
    pub region: Vec<RegionMsg>,
    pub centroid: Vec<CentroidMsg>,
    pub fuzzy: Vec<FuzzyMsg>,
    pub tf: Vec<FrameTransforms>,
    pub pad_frames: Vec<PadFrame>,
    pub safety: Vec<SafetyMsg>,
    pub log: Vec<LogMsg>,
}

impl Recording {
    /// Reads the file at `path`.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let bytes = std::fs::read(path)
            .map_err(|source| RecordError::Io { path: path.display().to_string(), source })?;
        Self::from_bytes(&path.display().to_string(), &bytes)
    }

    /// Reads a recording held in memory (e.g. fetched from an agent); `source` names it in errors.
    pub fn from_bytes(source: &str, bytes: &[u8]) -> Result<Self, RecordError> {
        if bytes.len() < mcap::MAGIC.len() || !bytes.starts_with(mcap::MAGIC) {
            return Err(RecordError::NotMcap { path: source.to_string() });
        }
        let has_end_magic = bytes.len() >= 2 * mcap::MAGIC.len() && bytes.ends_with(mcap::MAGIC);
        let reader =
            mcap::read::ChunkFlattener::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())
                .map_err(|source_err| RecordError::Corrupt {
                path: source.to_string(),
                detail: source_err.to_string(),
            })?;
        let mut schemas: HashMap<u16, (String, String, String)> = HashMap::new();
        let mut by_id: HashMap<u16, usize> = HashMap::new();
        let mut channels: Vec<ChannelInfo> = Vec::new();
        let mut messages: Vec<Vec<RawMessage>> = Vec::new();
        let mut meta = None;
        let mut task = None;
        let mut end = None;
        let mut data_end = false;
        let mut cut = false;
        for record in reader {
            let record = match record {
                Ok(r) => r,
                Err(_) if !has_end_magic => {
                    // Cut mid-record by a process death: what came before the cut is whole.
                    cut = true;
                    break;
                }
                Err(e) => {
                    return Err(RecordError::Corrupt { path: source.to_string(), detail: e.to_string() })
                }
            };
            use mcap::records::Record;
            match record {
                Record::Schema { header, data } => {
                    let text = String::from_utf8_lossy(&data).into_owned();
                    schemas.insert(header.id, (header.name, header.encoding, text));
                }
                Record::Channel(c) => {
                    if by_id.contains_key(&c.id) {
                        continue;
                    }
                    let (schema_name, schema_encoding, schema) =
                        schemas.get(&c.schema_id).cloned().ok_or_else(|| RecordError::Corrupt {
                            path: source.to_string(),
                            detail: format!(
                                "channel {} ({}) names unknown schema {}",
                                c.id, c.topic, c.schema_id
                            ),
                        })?;
                    by_id.insert(c.id, channels.len());
                    channels.push(ChannelInfo {
                        topic: c.topic,
                        schema_name,
                        schema_encoding,
                        message_encoding: c.message_encoding,
                        schema,
                        messages: 0,
                    });
                    messages.push(Vec::new());
                }
                Record::Message { header, data } => {
                    let i = *by_id.get(&header.channel_id).ok_or_else(|| RecordError::Corrupt {
                        path: source.to_string(),
                        detail: format!(
                            "message {} on unknown channel {}",
                            header.sequence, header.channel_id
                        ),
                    })?;
                    channels[i].messages += 1;
                    messages[i].push(RawMessage {
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        sequence: header.sequence,
                        data: data.into_owned(),
                    });
                }
                Record::Metadata(m) if m.name == META_TASK => {
                    meta = Some(RecordingMeta::from_map(&m.metadata).map_err(|detail| {
                        RecordError::Corrupt {
                            path: source.to_string(),
                            detail: format!("{META_TASK} metadata: {detail}"),
                        }
                    })?);
                    task = Some(m.metadata);
                }
                Record::Metadata(m) if m.name == META_END => end = Some(m.metadata),
                Record::DataEnd(_) => data_end = true,
                _ => {}
            }
        }
        Ok(Recording {
            source: source.to_string(),
            meta,
            task,
            end,
            truncated: cut || !data_end || !has_end_magic,
            channels,
            messages,
        })
    }

    /// The `swab_task` record's keys as written.
    pub fn meta_map(&self) -> Option<&BTreeMap<String, String>> {
        self.task.as_ref()
    }

    pub fn channels(&self) -> &[ChannelInfo] {
        &self.channels
    }

    /// The channel on `topic`, if the recording has it.
    pub fn channel(&self, topic: &str) -> Option<&ChannelInfo> {
        self.channels.iter().find(|c| c.topic == topic)
    }

    /// Raw messages on `topic` in file order (empty when the topic is absent).
    pub fn raw(&self, topic: &str) -> &[RawMessage] {
        self.channels.iter().position(|c| c.topic == topic).map(|i| &self.messages[i][..]).unwrap_or(&[])
    }

    /// Decodes the JSON messages on `topic` as `T`; a message that does not decode is an error naming the
    /// topic and the message's index.
    pub fn decode<T: DeserializeOwned>(&self, topic: &str) -> Result<Vec<T>, RecordError> {
        self.raw(topic)
            .iter()
            .enumerate()
            .map(|(index, m)| {
                serde_json::from_slice(&m.data).map_err(|e| RecordError::BadMessage {
                    path: self.source.clone(),
                    topic: topic.to_string(),
                    index,
                    detail: e.to_string(),
                })
            })
            .collect()
    }

    /// Every channel decoded.
    pub fn series(&self) -> Result<SwabSeries, RecordError> {
        Ok(SwabSeries {
            force: self.decode(TOPIC_FORCE)?,
            roll: self.decode(TOPIC_ROLL)?,
            phase: self.decode(TOPIC_PHASE)?,
            region: self.decode(TOPIC_REGION)?,
            centroid: self.decode(TOPIC_CENTROID)?,
            fuzzy: self.decode(TOPIC_FUZZY)?,
            tf: self.decode(TOPIC_TF)?,
            pad_frames: self.pad_frames()?,
            safety: self.decode(TOPIC_SAFETY)?,
            log: self.decode(TOPIC_LOG)?,
        })
    }

    /// The pad frames: each `/pad/frame` message with the `/pad/grid` of the same log time (written one
    /// after the other, so a cut file may end between the two: the unpaired last one is left out).
    pub fn pad_frames(&self) -> Result<Vec<PadFrame>, RecordError> {
        let frames: Vec<PadFrameMsg> = self.decode(TOPIC_PAD_FRAME)?;
        let grids: Vec<GridMsg> = self.decode(TOPIC_PAD_GRID)?;
        let bad = |index: usize, detail: String| RecordError::BadMessage {
            path: self.source.clone(),
            topic: TOPIC_PAD_GRID.to_string(),
            index,
            detail,
        };
        if frames.len().abs_diff(grids.len()) > usize::from(self.truncated) {
            return Err(bad(
                frames.len().min(grids.len()),
                format!("{} pad frames but {} grids", frames.len(), grids.len()),
            ));
        }
        frames
            .into_iter()
            .zip(grids)
            .enumerate()
            .map(|(i, (f, g))| {
                if f.timestamp != g.timestamp {
                    return Err(bad(i, format!("grid at {:?}, its frame at {:?}", g.timestamp, f.timestamp)));
                }
                let forces = g.cells_n().map_err(|e| bad(i, e.to_string()))?;
                Ok(PadFrame { t_s: f.t_s, seq: f.seq, phase: f.phase, forces })
            })
            .collect()
    }

    /// Events the tap dropped, from the end record (None when truncated).
    pub fn dropped(&self) -> Option<u64> {
        self.end.as_ref()?.get("dropped")?.parse().ok()
    }
}
