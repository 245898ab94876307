//! The serial framing shared by the FSR and the pad (documented in `docs/protocols.md`):
//!
//! ```text
//! A5 5A | kind u8 | seq u32 LE | len u16 LE | payload[len] | crc u16 LE
//! ```
//! The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) over
//! `kind..payload`. The decoder resynchronises on the sync bytes and classifies every rejected frame as
//! corrupt (bad CRC or header) or truncated (cut short by the next frame's sync, or by the line going
//! quiet), so nothing damaged is ever passed on.

/// The two sync bytes opening every frame.
pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Bytes before the payload: sync, kind, seq, len.
pub const HEADER_LEN: usize = 9;
/// CRC trailer length.
pub const CRC_LEN: usize = 2;
/// Frame kind: one FSR sample (payload: `u16` LE ADC count).
pub const KIND_FSR: u8 = 0x01;
/// Frame kind: one 16x16 pad scan (payload: 256 cells, 12-bit packed, row-major).
pub const KIND_PAD: u8 = 0x02;
/// FSR payload length.
pub const FSR_PAYLOAD: usize = 2;
/// Pad payload length: 256 cells x 12 bit = 384 bytes.
pub const PAD_PAYLOAD: usize = 384;

/// The payload length each known kind must carry (`None`: unknown kind).
pub fn payload_len(kind: u8) -> Option<usize> {
    match kind {
        KIND_FSR => Some(FSR_PAYLOAD),
        KIND_PAD => Some(PAD_PAYLOAD),
        _ => None,
    }
}

/// CRC-16/CCITT-FALSE: the RevEng catalogue's CRC-16/IBM-3740 (poly 0x1021, init 0xFFFF, no reflection,
/// no final xor; check("123456789") = 0x29B1), table-driven by the `crc` crate.
const CRC16: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);

/// The frame CRC of `data` (CRC-16/CCITT-FALSE, [`CRC16`]).
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    CRC16.checksum(data)
}

/// Writes one frame into `out` (cleared first; capacity reused).
pub fn encode_frame(out: &mut Vec<u8>, kind: u8, seq: u32, payload: &[u8]) {
    out.clear();
    out.extend_from_slice(&SYNC);
    out.push(kind);
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    out.extend_from_slice(payload);
    let crc = crc16_ccitt_false(&out[2..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// Packs 256 12-bit cells row-major, two cells per three bytes: `a[7:0]`, `a[11:8] | b[3:0] << 4`,
/// `b[11:4]`. Values above 4095 are masked to 12 bits (the ADC cannot produce them).
pub fn pack12(cells: &[[u16; 16]; 16], out: &mut [u8; PAD_PAYLOAD]) {
    for i in 0..128 {
        let a = cells[(2 * i) / 16][(2 * i) % 16] & 0x0FFF;
        let b = cells[(2 * i + 1) / 16][(2 * i + 1) % 16] & 0x0FFF;
        out[3 * i] = (a & 0xFF) as u8;
        out[3 * i + 1] = ((a >> 8) as u8) | (((b & 0x0F) as u8) << 4);
        out[3 * i + 2] = (b >> 4) as u8;
    }
}

/// Inverse of [`pack12`].
pub fn unpack12(payload: &[u8], cells: &mut [[u16; 16]; 16]) {
    for i in 0..128 {
        let (x, y, z) = (payload[3 * i] as u16, payload[3 * i + 1] as u16, payload[3 * i + 2] as u16);
        cells[(2 * i) / 16][(2 * i) % 16] = x | ((y & 0x0F) << 8);
        cells[(2 * i + 1) / 16][(2 * i + 1) % 16] = (y >> 4) | (z << 4);
    }
}

/// What the decoder found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoded {
    /// A frame whose header and CRC check out; the payload is in [`FrameDecoder::payload`].
    Frame { kind: u8, seq: u32 },
    /// Bad CRC or an impossible header: skipped.
    Corrupt,
    /// A frame cut short: skipped.
    Truncated,
}

/// Streaming decoder with resynchronisation. Its buffer is allocated once.
pub struct FrameDecoder {
    buf: Vec<u8>,
    start: usize,
    end: usize,
    payload: std::ops::Range<usize>,
    /// Bytes discarded while hunting for a sync pattern.
    pub skipped_bytes: u64,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::with_capacity(8192)
    }
}

fn find_sync(buf: &[u8]) -> Option<usize> {
    buf.windows(2).position(|w| w == SYNC)
}

/// The first position at or after `from` where a sync begins with a plausible header (known kind and its
/// length), or with too few bytes yet to tell. Payload bytes can mimic the sync pattern; requiring a
/// plausible header keeps such false syncs from being taken for the next frame.
/// Only syncs starting before `limit - 1` (both bytes before `limit`) count. `undecided` says whether a
/// sync whose header has not fully arrived counts (yes once the current frame is known bad; no while
/// still waiting for it, or a sync-like pair near the end of a partial payload would cut a good frame).
fn find_frame_start(f: &[u8], from: usize, limit: usize, undecided: bool) -> Option<usize> {
    let limit = limit.min(f.len());
    let mut p = from;
    while p + 1 < limit {
        let q = p + find_sync(&f[p..limit])?;
        if q + HEADER_LEN > f.len() {
            if undecided {
                return Some(q);
            }
            p = q + 1;
            continue;
        }
        let len = u16::from_le_bytes([f[q + 7], f[q + 8]]) as usize;
        if payload_len(f[q + 2]) == Some(len) {
            return Some(q);
        }
        p = q + 1;
    }
    None
}

impl FrameDecoder {
    /// A decoder buffering up to `capacity` bytes (at least two largest frames).
    pub fn with_capacity(capacity: usize) -> Self {
        let cap = capacity.max(2 * (HEADER_LEN + PAD_PAYLOAD + CRC_LEN));
        Self { buf: vec![0; cap], start: 0, end: 0, payload: 0..0, skipped_bytes: 0 }
    }

    /// Space to read into; call [`commit`](Self::commit) with the number of bytes written.
    pub fn spare(&mut self) -> &mut [u8] {
        if self.start > 0 && (self.end == self.start || self.buf.len() - self.end < 512) {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        if self.end == self.buf.len() {
            // Full of undecodable bytes (cannot happen with valid lengths): drop the oldest half.
            let half = self.buf.len() / 2;
            self.skipped_bytes += half as u64;
            self.buf.copy_within(half..self.end, 0);
            self.end -= half;
        }
        &mut self.buf[self.end..]
    }

    /// Accounts for `n` bytes written into [`spare`](Self::spare).
    pub fn commit(&mut self, n: usize) {
        self.end = (self.end + n).min(self.buf.len());
    }

    /// Copies `bytes` in (tests and simulators).
    pub fn push(&mut self, mut bytes: &[u8]) {
        while !bytes.is_empty() {
            let spare = self.spare();
            let n = spare.len().min(bytes.len());
            spare[..n].copy_from_slice(&bytes[..n]);
            self.commit(n);
            bytes = &bytes[n..];
        }
    }

    /// Payload of the last [`Decoded::Frame`].
    pub fn payload(&self) -> &[u8] {
        &self.buf[self.payload.clone()]
    }

    /// True when a partial frame is buffered.
    pub fn has_partial(&self) -> bool {
        self.end > self.start
    }

    /// The line went quiet: a buffered partial frame will never complete.
    pub fn flush_partial(&mut self) -> Option<Decoded> {
        if self.end == self.start {
            return None;
        }
        let starts_with_sync = self.end - self.start >= 2 && self.buf[self.start..self.start + 2] == SYNC;
        let lone_first_sync = self.end - self.start == 1 && self.buf[self.start] == SYNC[0];
        let n = self.end - self.start;
        self.start = self.end;
        if starts_with_sync || lone_first_sync {
            Some(Decoded::Truncated)
        } else {
            self.skipped_bytes += n as u64;
            None
        }
    }

    /// The next event, `None` when more bytes are needed.
    pub fn next_event(&mut self) -> Option<Decoded> {
        // Hunt for sync.
        let avail = &self.buf[self.start..self.end];
        match find_sync(avail) {
            Some(0) => {}
            Some(p) => {
                self.skipped_bytes += p as u64;
                self.start += p;
            }
            None => {
                // Keep a trailing first sync byte: its partner may be in the next read.
                let keep = usize::from(avail.last() == Some(&SYNC[0]));
                self.skipped_bytes += (avail.len() - keep) as u64;
                self.start = self.end - keep;
                return None;
            }
        }
        let f = &self.buf[self.start..self.end];
        if f.len() < HEADER_LEN {
            return None;
        }
        let kind = f[2];
        let seq = u32::from_le_bytes([f[3], f[4], f[5], f[6]]);
        let len = u16::from_le_bytes([f[7], f[8]]) as usize;
        if payload_len(kind) != Some(len) {
            // An impossible header: either a frame cut inside its header (the next sync follows) or noise.
            return Some(self.reject(HEADER_LEN));
        }
        let total = HEADER_LEN + len + CRC_LEN;
        if f.len() < total {
            // A sync inside the awaited bytes means this frame was cut short.
            if find_frame_start(f, 2, f.len(), false).is_some() {
                return Some(self.reject(f.len()));
            }
            return None;
        }
        let crc = u16::from_le_bytes([f[total - 2], f[total - 1]]);
        if crc16_ccitt_false(&f[2..total - 2]) != crc {
            return Some(self.reject(total));
        }
        self.payload = self.start + HEADER_LEN..self.start + HEADER_LEN + len;
        self.start += total;
        Some(Decoded::Frame { kind, seq })
    }

    /// Rejects the frame at `start` whose claimed extent is `extent` bytes: truncated when another sync
    /// begins inside it (resume there), corrupt otherwise (resume after it).
    fn reject(&mut self, extent: usize) -> Decoded {
        let f = &self.buf[self.start..self.end];
        let extent = extent.min(f.len());
        // A sync straddling the claimed end (starting at its last byte) also means "cut short".
        let upto = (extent + 1).min(f.len());
        if let Some(p) = find_frame_start(f, 2, upto, true) {
            self.start += p;
            Decoded::Truncated
        } else if upto > extent {
            self.start += extent;
            Decoded::Corrupt
        } else {
            // The last byte may be the first half of a sync whose partner has not arrived.
            self.start += extent.saturating_sub(1).max(1);
            Decoded::Corrupt
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fsr(seq: u32, adc: u16) -> Vec<u8> {
        let mut v = Vec::new();
        encode_frame(&mut v, KIND_FSR, seq, &adc.to_le_bytes());
        v
    }

    fn drain(d: &mut FrameDecoder) -> Vec<Decoded> {
        std::iter::from_fn(|| d.next_event()).collect()
    }

    #[test]
    fn crc_matches_the_catalogue_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn pack12_round_trips_every_cell() {
        let mut cells = [[0u16; 16]; 16];
        for (r, row) in cells.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = ((r * 16 + c) * 16 + r) as u16 % 4096;
            }
        }
        cells[3][7] = 4095;
        let mut p = [0u8; PAD_PAYLOAD];
        pack12(&cells, &mut p);
        let mut back = [[0u16; 16]; 16];
        unpack12(&p, &mut back);
        assert_eq!(back, cells);
    }

    #[test]
    fn frames_split_across_reads_decode() {
        let mut d = FrameDecoder::default();
        let bytes = [fsr(1, 100), fsr(2, 200)].concat();
        for chunk in bytes.chunks(3) {
            d.push(chunk);
        }
        let ev = drain(&mut d);
        assert_eq!(
            ev,
            vec![Decoded::Frame { kind: KIND_FSR, seq: 1 }, Decoded::Frame { kind: KIND_FSR, seq: 2 }]
        );
    }

    #[test]
    fn corrupt_frame_is_counted_and_the_next_one_survives() {
        let mut d = FrameDecoder::default();
        let mut bad = fsr(1, 100);
        bad[9] ^= 0x01; // flip a payload bit
        d.push(&[&[0x00, 0x13][..], &bad, &fsr(2, 200)].concat());
        assert_eq!(drain(&mut d), vec![Decoded::Corrupt, Decoded::Frame { kind: KIND_FSR, seq: 2 }]);
        assert_eq!(u16::from_le_bytes([d.payload()[0], d.payload()[1]]), 200);
        assert_eq!(d.skipped_bytes, 2, "the two noise bytes before the first sync");
    }

    #[test]
    fn truncated_frame_is_counted_and_the_next_one_survives() {
        for cut in [3, 8, 10, 12] {
            let mut d = FrameDecoder::default();
            let first = fsr(1, 100);
            d.push(&[&first[..cut], &fsr(2, 200)[..]].concat());
            let ev = drain(&mut d);
            assert_eq!(
                ev,
                vec![Decoded::Truncated, Decoded::Frame { kind: KIND_FSR, seq: 2 }],
                "cut at {cut}"
            );
        }
    }

    #[test]
    fn partial_frame_on_a_quiet_line_is_flushed_as_truncated() {
        let mut d = FrameDecoder::default();
        d.push(&fsr(1, 100)[..6]);
        assert_eq!(d.next_event(), None);
        assert_eq!(d.flush_partial(), Some(Decoded::Truncated));
        assert!(!d.has_partial());
    }

    #[test]
    fn a_sync_pattern_inside_a_truncated_payload_is_not_taken_for_a_frame() {
        let mut d = FrameDecoder::default();
        let mut cells = [[0u16; 16]; 16];
        // Cells 0 and 1 pack to bytes A5 5A ..: a false sync at payload offset 0.
        cells[0][0] = 0xAA5;
        cells[0][1] = 0x005;
        let mut packed = [0u8; PAD_PAYLOAD];
        pack12(&cells, &mut packed);
        assert_eq!(&packed[..2], &SYNC);
        let mut a = Vec::new();
        encode_frame(&mut a, KIND_PAD, 1, &packed);
        let mut b = Vec::new();
        encode_frame(&mut b, KIND_PAD, 2, &packed);
        d.push(&[&a[..100], &b[..]].concat());
        assert_eq!(drain(&mut d), vec![Decoded::Truncated, Decoded::Frame { kind: KIND_PAD, seq: 2 }]);
    }

    /// Seeded random damage over many streams: no damaged frame is ever passed on, and every intact frame
    /// is recovered whatever damage precedes it and however the bytes are chunked.
    #[test]
    fn random_damage_never_passes_and_never_costs_an_intact_frame() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5AB5);
        for trial in 0..200 {
            let mut stream = Vec::new();
            let mut intact = std::collections::BTreeMap::new();
            for seq in 0..40u32 {
                let kind = if rng.random_bool(0.3) { KIND_PAD } else { KIND_FSR };
                let payload: Vec<u8> = (0..payload_len(kind).unwrap()).map(|_| rng.random()).collect();
                let mut f = Vec::new();
                encode_frame(&mut f, kind, seq, &payload);
                let roll: f64 = rng.random();
                if roll < 0.1 {
                    let i = rng.random_range(0..f.len());
                    f[i] ^= rng.random_range(1..=255u8);
                } else if roll < 0.2 {
                    let n = rng.random_range(0..f.len());
                    f.truncate(n);
                } else if roll < 0.25 {
                    let noise: Vec<u8> = (0..rng.random_range(1..20)).map(|_| rng.random()).collect();
                    stream.extend_from_slice(&noise);
                    intact.insert(seq, (kind, payload));
                } else {
                    intact.insert(seq, (kind, payload));
                }
                stream.extend_from_slice(&f);
            }
            let mut d = FrameDecoder::default();
            let mut got = std::collections::BTreeMap::new();
            let mut pos = 0;
            while pos < stream.len() {
                let n = rng.random_range(1..=64).min(stream.len() - pos);
                d.push(&stream[pos..pos + n]);
                pos += n;
                while let Some(ev) = d.next_event() {
                    if let Decoded::Frame { kind, seq } = ev {
                        assert!(
                            got.insert(seq, (kind, d.payload().to_vec())).is_none(),
                            "trial {trial}: seq {seq} twice"
                        );
                    }
                }
            }
            d.flush_partial();
            // Compare sequence lists first: a readable message when a frame is missing or extra.
            let g: Vec<u32> = got.keys().copied().collect();
            let i: Vec<u32> = intact.keys().copied().collect();
            assert_eq!(g, i, "trial {trial}");
            assert!(got == intact, "trial {trial}: a payload differs");
        }
    }

    #[test]
    fn unknown_kind_is_corrupt() {
        let mut d = FrameDecoder::default();
        let mut v = Vec::new();
        encode_frame(&mut v, 0x7F, 1, &[1, 2]);
        d.push(&[v, fsr(2, 5)].concat());
        assert_eq!(drain(&mut d), vec![Decoded::Corrupt, Decoded::Frame { kind: KIND_FSR, seq: 2 }]);
    }
}
