//! The agent's recordings queryable: serves `<recordings_dir>/<task>.mcap` on
//! `swab/<plant>/<cell>/recordings/<task>` in bounded chunks (keys and messages in [`swab_common::proto`]).
//!
//! A query asks for the file's [`RecordingInfo`] (size and sha256) or for one chunk of at most
//! [`RECORDING_CHUNK_MAX`] bytes, which comes back as the raw payload with a [`RecordingChunk`] attachment,
//! so a 90 MB recording never travels as one message. Refusals ([`RecordingRefusal`]) are error replies.
//! File reads and hashing run on the blocking pool, never on the async workers that carry the fleet link.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::UNIX_EPOCH;

use swab_common::proto::{
    self, RecordingChunk, RecordingInfo, RecordingPart, RecordingQuery, RecordingRefusal,
    RecordingRefusalReason, PROTO_VERSION, RECORDING_CHUNK_MAX,
};
use zenoh::bytes::Encoding;

use crate::record::recording_path;

/// The cell whose recordings are served, and where they are.
#[derive(Debug, Clone)]
pub struct RecordingsServer {
    pub plant: String,
    pub cell: String,
    pub dir: PathBuf,
}

/// What one query is answered with.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    Info(RecordingInfo),
    Chunk(RecordingChunk, Vec<u8>),
    Refused(RecordingRefusal),
}

impl RecordingsServer {
    fn refuse(&self, task_id: &str, reason: RecordingRefusalReason) -> Answer {
        Answer::Refused(RecordingRefusal {
            proto: PROTO_VERSION,
            plant: self.plant.clone(),
            cell: self.cell.clone(),
            task_id: task_id.to_string(),
            reason,
        })
    }

    /// Answers a query on `key` (as asked, maybe with wildcards: the task is its last chunk) with
    /// `payload`; `in_flight` is the task being swabbed now, whose recording is still being written.
    /// Blocking (file I/O): call it off the async workers.
    pub fn answer(&self, key: &str, payload: &[u8], in_flight: Option<&str>) -> Answer {
        let task_id = key.rsplit('/').next().unwrap_or_default();
        if let Err(e) = proto::validate_id("task_id", task_id) {
            return self.refuse("", RecordingRefusalReason::BadRequest { detail: e.to_string() });
        }
        let query = match proto::decode::<RecordingQuery>(payload) {
            Ok(q) => q,
            Err(e) => {
                return self.refuse(task_id, RecordingRefusalReason::BadRequest { detail: e.to_string() })
            }
        };
        if in_flight == Some(task_id) {
            return self.refuse(task_id, RecordingRefusalReason::InProgress);
        }
        let path = match recording_path(&self.dir, task_id) {
            Ok(p) => p,
            Err(e) => {
                return self.refuse(task_id, RecordingRefusalReason::BadRequest { detail: e.to_string() })
            }
        };
        let unreadable = |e: std::io::Error| {
            self.refuse(
                task_id,
                RecordingRefusalReason::Unreadable { detail: format!("{}: {e}", path.display()) },
            )
        };
        let meta = match std::fs::metadata(&path) {
            Ok(m) if m.is_file() => m,
            Ok(_) => return self.refuse(task_id, RecordingRefusalReason::NotFound),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return self.refuse(task_id, RecordingRefusalReason::NotFound)
            }
            Err(e) => return unreadable(e),
        };
        let size = meta.len();
        match query.part {
            RecordingPart::Info => match swab_host::hash::sha256_file(&path) {
                Ok(sha256) => Answer::Info(RecordingInfo {
                    proto: PROTO_VERSION,
                    plant: self.plant.clone(),
                    cell: self.cell.clone(),
                    task_id: task_id.to_string(),
                    size,
                    sha256,
                    chunk_max: RECORDING_CHUNK_MAX,
                    modified_unix_ms: meta
                        .modified()
                        .ok()
                        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                        .map_or(0, |d| d.as_millis() as u64),
                }),
                Err(e) => unreadable(e),
            },
            RecordingPart::Chunk { offset, len } => {
                if offset >= size {
                    return self.refuse(task_id, RecordingRefusalReason::OutOfRange { offset, size });
                }
                // `len` is at most RECORDING_CHUNK_MAX (checked by decode), so this fits in memory.
                let len = (len as u64).min(size - offset) as usize;
                match read_at(&path, offset, len) {
                    Ok(bytes) => Answer::Chunk(
                        RecordingChunk {
                            proto: PROTO_VERSION,
                            task_id: task_id.to_string(),
                            offset,
                            len: bytes.len() as u32,
                            size,
                        },
                        bytes,
                    ),
                    Err(e) => unreadable(e),
                }
            }
        }
    }
}

fn read_at(path: &Path, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
    let mut f = std::fs::File::open(path)?;
    f.seek(SeekFrom::Start(offset))?;
    let mut bytes = Vec::with_capacity(len);
    f.take(len as u64).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Serves the queryable until it closes (the task is aborted when the fleet link stops); each query is
/// answered on the blocking pool. `in_flight` names the task being swabbed now.
pub(crate) fn spawn(
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    server: RecordingsServer,
    in_flight: Arc<dyn Fn() -> Option<String> + Send + Sync>,
) -> tokio::task::JoinHandle<()> {
    let server = Arc::new(server);
    tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let (server, in_flight) = (server.clone(), in_flight.clone());
            tokio::spawn(async move {
                let key = query.key_expr().as_str().to_string();
                let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let answering = server.clone();
                let answered = tokio::task::spawn_blocking(move || {
                    let busy = in_flight();
                    answering.answer(&key, &payload, busy.as_deref())
                })
                .await;
                let sent = match answered {
                    Ok(Answer::Info(info)) => {
                        let key = proto::recording_key(&server.plant, &server.cell, &info.task_id);
                        query.reply(key, proto::encode(&info)).encoding(Encoding::APPLICATION_JSON).await
                    }
                    Ok(Answer::Chunk(header, bytes)) => {
                        let key = proto::recording_key(&server.plant, &server.cell, &header.task_id);
                        query
                            .reply(key, bytes)
                            .encoding(Encoding::APPLICATION_OCTET_STREAM)
                            .attachment(proto::encode(&header))
                            .await
                    }
                    Ok(Answer::Refused(r)) => {
                        query.reply_err(proto::encode(&r)).encoding(Encoding::APPLICATION_JSON).await
                    }
                    Err(e) => {
                        tracing::warn!("recordings query on {} failed: {e}", query.key_expr());
                        return;
                    }
                };
                if let Err(e) = sent {
                    tracing::debug!("recordings reply failed: {e}");
                }
            });
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn server(dir: &Path) -> RecordingsServer {
        RecordingsServer { plant: "p1".into(), cell: "c1".into(), dir: dir.to_path_buf() }
    }

    fn query(part: RecordingPart) -> Vec<u8> {
        proto::encode(&RecordingQuery { proto: PROTO_VERSION, part })
    }

    fn reason(a: Answer) -> RecordingRefusalReason {
        match a {
            Answer::Refused(r) => r.reason,
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn info_and_chunks_reassemble_the_file_and_refusals_say_why() {
        let d = tempfile::tempdir().unwrap();
        let s = server(d.path());
        // 2.5 chunks of a patterned file, so a chunk at the wrong offset would not compare equal.
        let n = (RECORDING_CHUNK_MAX as usize) * 5 / 2;
        let bytes: Vec<u8> = (0..n).map(|i| (i % 251) as u8).collect();
        std::fs::write(d.path().join("r1-0000.mcap"), &bytes).unwrap();
        let key = proto::recording_key("p1", "c1", "r1-0000");
        let info = match s.answer(&key, &query(RecordingPart::Info), None) {
            Answer::Info(i) => i,
            other => panic!("{other:?}"),
        };
        assert_eq!((info.size, info.chunk_max), (n as u64, RECORDING_CHUNK_MAX));
        assert_eq!(info.sha256, swab_common::bundle::sha256_hex(&bytes));
        let mut got = Vec::new();
        let mut offset = 0u64;
        let mut replies = 0;
        while offset < info.size {
            let part = RecordingPart::Chunk { offset, len: RECORDING_CHUNK_MAX };
            match s.answer("swab/*/*/recordings/r1-0000", &query(part), None) {
                Answer::Chunk(h, b) => {
                    assert_eq!((h.offset, h.len as usize, h.size), (offset, b.len(), info.size));
                    assert!(b.len() <= RECORDING_CHUNK_MAX as usize);
                    offset += b.len() as u64;
                    got.extend_from_slice(&b);
                    replies += 1;
                }
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(replies, 3, "2.5 MiB in 1 MiB chunks");
        assert!(got == bytes, "the chunks reassemble the file byte for byte");

        let past = RecordingPart::Chunk { offset: n as u64, len: 10 };
        assert_eq!(
            reason(s.answer(&key, &query(past), None)),
            RecordingRefusalReason::OutOfRange { offset: n as u64, size: n as u64 }
        );
        let other = proto::recording_key("p1", "c1", "r1-0009");
        assert_eq!(
            reason(s.answer(&other, &query(RecordingPart::Info), None)),
            RecordingRefusalReason::NotFound
        );
        assert_eq!(
            reason(s.answer(&key, &query(RecordingPart::Info), Some("r1-0000"))),
            RecordingRefusalReason::InProgress
        );
        assert!(matches!(
            reason(s.answer("swab/p1/c1/recordings/*", &query(RecordingPart::Info), None)),
            RecordingRefusalReason::BadRequest { .. }
        ));
        assert!(matches!(
            reason(s.answer(&key, b"{\"proto\":1}", None)),
            RecordingRefusalReason::BadRequest { .. }
        ));
        let huge = RecordingPart::Chunk { offset: 0, len: RECORDING_CHUNK_MAX + 1 };
        assert!(matches!(
            reason(s.answer(&key, &query(huge), None)),
            RecordingRefusalReason::BadRequest { .. }
        ));
    }
}
