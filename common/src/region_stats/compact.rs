//! The compact wire form of [`SwabLearning`]: little-endian f64 sums, the symmetric Gram stored once,
//! versioned, sized exactly by its header and decoded once. The layout is specified in
//! `docs/protocols.md` ("Learning statistics"); this module is its only reader and writer.
//!
//! [`CompactLearning::decode`] checks everything that can be checked without the model set (magic,
//! format, dimensions within [`MAX_REGRESSION_DIM`], at most [`MAX_REGIONS`] distinct regions, the exact
//! length, every value finite, sums of squares non-negative) and names the field it refuses;
//! [`CompactLearning::check`] then ties the sums to the model set they claim (lifting digest, dimensions,
//! region indices). [`SwabLearning::merge_compact`] adds them in place, without an intermediate accumulator.
//!
//! Format 2 leaves out the output sums `S = sum z y^T` when they are a block of `G` (state outputs and a
//! lifting that carries the state as its identity block: `y = z[off..off + ny]`, so `S = G[0..M, off..off +
//! ny]`), which the accumulator computes from the very same regressor columns: at the fleet's lifting that
//! is 210 of 2,209 values per region. Format 1 (S always carried) is still read: stores keep it.

use super::{region_config, LearningError, RegionStats, SwabLearning};
use crate::koopman::{EdmdAccumulator, OutputKind};
use crate::models::CellModelSet;
use sha2::{Digest, Sha256};

/// Version of the compact form (independent of the JSON form's [`super::LEARNING_FORMAT`]).
pub const COMPACT_FORMAT: u16 = 2;
/// The oldest compact format [`CompactLearning::decode`] still reads.
pub const OLDEST_COMPACT_FORMAT: u16 = 1;
/// The first four bytes of the compact form.
pub const MAGIC: [u8; 4] = *b"SWRS";
/// Regions one message may carry at most (a model set has 12).
pub const MAX_REGIONS: usize = 64;
/// Largest regression dimension `p = M + m + affine` accepted (the fleet's lifting has p = 37).
pub const MAX_REGRESSION_DIM: usize = 128;
/// Bytes of the fixed header (magic, format, region count, lifting digest, base version, dimensions, where
/// the output sums are).
pub const HEADER_BYTES: usize = 4 + 2 + 2 + 32 + 8 + 2 + 2 + 2 + 2 + 2 + 2;
/// Largest encoding [`CompactLearning::decode`] reads (every region of the largest dimensions would not
/// fit; what fits is then bounded by the exact length the header implies).
pub const MAX_BYTES: usize = 1 << 20;

/// The dimensions the sums were taken with: `p = big_m + input_dim + affine`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CompactDims {
    pub p: usize,
    pub big_m: usize,
    pub input_dim: usize,
    pub output_dim: usize,
    pub affine: bool,
}

impl CompactDims {
    fn of(acc: &EdmdAccumulator) -> Self {
        CompactDims {
            p: acc.regression_dim(),
            big_m: acc.cross().ncols(),
            input_dim: acc.config().input_dim,
            output_dim: acc.output_dim(),
            affine: acc.config().affine,
        }
    }

    /// f64 values of one region after its index and count: `F'^2` sum, `G` lower, `H`, and `S` unless it
    /// is read from `G`.
    fn values_per_region(&self, output_from_gram: bool) -> usize {
        let s = if output_from_gram { 0 } else { self.big_m * self.output_dim };
        1 + self.p * (self.p + 1) / 2 + self.p * self.big_m + s
    }

    /// Bytes of one region: index (u16), padding (u16), reserved (u32), count (u64), then the values.
    fn bytes_per_region(&self, output_from_gram: bool) -> usize {
        2 + 2 + 4 + 8 + 8 * self.values_per_region(output_from_gram)
    }
}

/// One region's sums as they arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactRegion {
    pub region: usize,
    pub count: u64,
    pub next_force_sq_sum: f64,
    /// `G`'s lower triangle, row by row.
    pub gram_lower: Vec<f64>,
    /// `H`, row-major `p x M`.
    pub cross: Vec<f64>,
    /// `S`, row-major `M x ny` (read from `G` when the message leaves it out).
    pub output_cross: Vec<f64>,
}

/// A decoded compact message: checked structurally, not yet against a model set.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactLearning {
    pub lifting_sha256: [u8; 32],
    pub base_version: u64,
    pub dims: CompactDims,
    /// Where `S` was left out because it is `G[0..M, off..off + ny]`: that `off` (the lifting's identity
    /// block); `None` when the message carries `S`.
    pub output_from_gram: Option<usize>,
    pub regions: Vec<CompactRegion>,
}

/// `G[i][j]` from its lower triangle stored row by row.
fn gram_at(lower: &[f64], i: usize, j: usize) -> f64 {
    let (r, c) = if i >= j { (i, j) } else { (j, i) };
    lower[r * (r + 1) / 2 + c]
}

/// The digest that ties statistics to their lifting: sha256 of the lifting spec's JSON.
pub fn lifting_digest(set: &CellModelSet) -> [u8; 32] {
    let text = serde_json::to_string(&set.lifting).unwrap_or_default();
    Sha256::digest(text.as_bytes()).into()
}

fn wire(field: impl Into<String>, why: impl Into<String>) -> LearningError {
    LearningError::Wire { field: field.into(), why: why.into() }
}

/// A little-endian reader that names what it could not read.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, field: &str) -> Result<&'a [u8], LearningError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(wire(field, format!("truncated at byte {} of {}", self.at, self.bytes.len())));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u16(&mut self, field: &str) -> Result<u16, LearningError> {
        Ok(u16::from_le_bytes(self.take(2, field)?.try_into().unwrap_or_default()))
    }
    fn u64(&mut self, field: &str) -> Result<u64, LearningError> {
        Ok(u64::from_le_bytes(self.take(8, field)?.try_into().unwrap_or_default()))
    }
    /// `n` finite f64; the error names the first value that is not, as `field[i]`.
    fn finite(&mut self, n: usize, field: &str) -> Result<Vec<f64>, LearningError> {
        let raw = self.take(8 * n, field)?;
        let mut out = Vec::with_capacity(n);
        for (i, c) in raw.chunks_exact(8).enumerate() {
            let v = f64::from_le_bytes(c.try_into().unwrap_or_default());
            if !v.is_finite() {
                return Err(wire(format!("{field}[{i}]"), format!("{v} is not finite")));
            }
            out.push(v);
        }
        Ok(out)
    }
}

impl CompactLearning {
    /// Decodes and checks the structure (module doc); refuses anything longer than [`MAX_BYTES`] unread.
    pub fn decode(bytes: &[u8]) -> Result<Self, LearningError> {
        if bytes.len() > MAX_BYTES {
            return Err(wire("statistics", format!("{} bytes, the limit is {MAX_BYTES}", bytes.len())));
        }
        let mut r = Reader { bytes, at: 0 };
        if r.take(4, "magic")? != MAGIC {
            return Err(wire("magic", "not compact learning statistics (expected \"SWRS\")"));
        }
        let format = r.u16("format")?;
        if !(OLDEST_COMPACT_FORMAT..=COMPACT_FORMAT).contains(&format) {
            return Err(wire(
                "format",
                format!(
                    "compact format {format} is not supported (expected {OLDEST_COMPACT_FORMAT} to {COMPACT_FORMAT})"
                ),
            ));
        }
        let regions = usize::from(r.u16("region_count")?);
        if regions > MAX_REGIONS {
            return Err(wire("region_count", format!("{regions} regions, at most {MAX_REGIONS}")));
        }
        let lifting_sha256: [u8; 32] = r.take(32, "lifting_sha256")?.try_into().unwrap_or_default();
        let base_version = r.u64("base_version")?;
        let p = usize::from(r.u16("p")?);
        let big_m = usize::from(r.u16("big_m")?);
        let input_dim = usize::from(r.u16("input_dim")?);
        let output_dim = usize::from(r.u16("output_dim")?);
        let affine = match r.u16("affine")? {
            0 => false,
            1 => true,
            a => return Err(wire("affine", format!("{a} is neither 0 nor 1"))),
        };
        // Format 1 reserved these two bytes (0); format 2: 0 when S is carried, else 1 + its offset in G.
        let output_at = r.u16("output_from_gram")?;
        let output_from_gram = (format >= 2 && output_at > 0).then(|| usize::from(output_at) - 1);
        let dims = CompactDims { p, big_m, input_dim, output_dim, affine };
        if p == 0 || p > MAX_REGRESSION_DIM || output_dim > MAX_REGRESSION_DIM {
            return Err(wire(
                "p",
                format!("regression dimension {p} (output {output_dim}) outside 1..={MAX_REGRESSION_DIM}"),
            ));
        }
        if big_m + input_dim + usize::from(affine) != p {
            return Err(wire(
                "p",
                format!("{p} is not M {big_m} + inputs {input_dim} + affine {}", u8::from(affine)),
            ));
        }
        if let Some(off) = output_from_gram.filter(|off| off + output_dim > big_m) {
            return Err(wire(
                "output_from_gram",
                format!("outputs at {off}..{} lie outside the {big_m} lifted states", off + output_dim),
            ));
        }
        let expected = HEADER_BYTES + regions * dims.bytes_per_region(output_from_gram.is_some());
        if bytes.len() != expected {
            return Err(wire(
                "statistics",
                format!("{} bytes, but {regions} regions of p = {p} take exactly {expected}", bytes.len()),
            ));
        }
        let mut out = Vec::with_capacity(regions);
        for k in 0..regions {
            let f = |name: &str| format!("regions[{k}].{name}");
            let region = usize::from(r.u16(&f("region"))?);
            let _pad = r.take(6, &f("reserved"))?;
            if out.last().is_some_and(|prev: &CompactRegion| prev.region >= region) {
                return Err(wire(
                    f("region"),
                    format!("{region} repeats or is out of order (regions ascend)"),
                ));
            }
            let count = r.u64(&f("count"))?;
            if count == 0 || count > 1 << 53 {
                return Err(wire(f("count"), format!("{count} transitions (1 to 2^53)")));
            }
            let next_force_sq_sum = r.finite(1, &f("next_force_sq_sum"))?[0];
            if next_force_sq_sum < 0.0 {
                return Err(wire(
                    f("next_force_sq_sum"),
                    format!("{next_force_sq_sum} < 0 (a sum of squares)"),
                ));
            }
            let gram_lower = r.finite(p * (p + 1) / 2, &f("gram_lower"))?;
            // The diagonal of G = sum w w^T is a sum of squares.
            if let Some(i) = (0..p).find(|i| gram_lower[i * (i + 1) / 2 + i] < 0.0) {
                return Err(wire(
                    f("gram_lower"),
                    format!("diagonal entry {i} is negative (a sum of squares)"),
                ));
            }
            let cross = r.finite(p * big_m, &f("cross"))?;
            let output_cross = match output_from_gram {
                Some(off) => (0..big_m)
                    .flat_map(|i| (0..output_dim).map(move |j| (i, off + j)))
                    .map(|(i, j)| gram_at(&gram_lower, i, j))
                    .collect(),
                None => r.finite(big_m * output_dim, &f("output_cross"))?,
            };
            out.push(CompactRegion { region, count, next_force_sq_sum, gram_lower, cross, output_cross });
        }
        Ok(CompactLearning { lifting_sha256, base_version, dims, output_from_gram, regions: out })
    }

    /// Checks the sums against the model set they claim: the same lifting (by digest), dimensions and
    /// known regions.
    pub fn check(&self, set: &CellModelSet, lifting_sha256: &[u8; 32]) -> Result<(), LearningError> {
        if &self.lifting_sha256 != lifting_sha256 {
            return Err(wire(
                "lifting_sha256",
                format!(
                    "{} is not the lifting of {} v{} ({}): the statistics were taken with another lifting",
                    hex::encode(self.lifting_sha256),
                    set.tool_type,
                    set.version,
                    hex::encode(lifting_sha256)
                ),
            ));
        }
        let config = region_config(set);
        let lifting = crate::koopman::observables::Lifting::new(config.lifting.clone())
            .map_err(|e| LearningError::Koopman(e, 0))?;
        let big_m = lifting.dim();
        let want = CompactDims {
            p: big_m + config.input_dim + usize::from(config.affine),
            big_m,
            input_dim: config.input_dim,
            output_dim: set.lifting.state_dim,
            affine: config.affine,
        };
        if self.dims != want {
            return Err(wire("p", format!("dimensions {:?}, the model set's are {want:?}", self.dims)));
        }
        if self.output_from_gram.is_some() && self.output_from_gram != lifting.identity_offset() {
            return Err(wire(
                "output_from_gram",
                format!(
                    "the output sums were left out as G's columns from {:?}, but the model set's lifting has \
                     its identity block at {:?}",
                    self.output_from_gram,
                    lifting.identity_offset()
                ),
            ));
        }
        if let Some(r) = self.regions.iter().find(|r| r.region >= set.regions.len()) {
            return Err(LearningError::UnknownRegion { region: r.region, regions: set.regions.len() });
        }
        Ok(())
    }

    /// Transitions in all regions.
    pub fn samples(&self) -> u64 {
        self.regions.iter().map(|r| r.count).sum()
    }
}

impl SwabLearning {
    /// The compact form (module doc), for statistics taken under a set whose lifting digest is
    /// `lifting_sha256`. Regions are written in ascending order; empty ones are left out.
    pub fn to_compact(&self, lifting_sha256: &[u8; 32]) -> Result<Vec<u8>, LearningError> {
        let mut regions: Vec<&RegionStats> =
            self.regions.iter().filter(|r| r.accumulator.count() > 0).collect();
        regions.sort_by_key(|r| r.region);
        let dims = regions.first().map(|r| CompactDims::of(&r.accumulator)).unwrap_or(CompactDims {
            p: 1,
            big_m: 1,
            input_dim: 0,
            output_dim: 0,
            affine: false,
        });
        // S is G's block exactly when the accumulator takes the outputs from the identity columns.
        let output_from_gram = regions.first().and_then(|r| {
            let acc = &r.accumulator;
            let off = acc.lifting().identity_offset()?;
            (acc.config().output == OutputKind::State && off + dims.output_dim <= dims.big_m).then_some(off)
        });
        if regions.len() > MAX_REGIONS {
            return Err(wire("region_count", format!("{} regions, at most {MAX_REGIONS}", regions.len())));
        }
        let bytes = HEADER_BYTES + regions.len() * dims.bytes_per_region(output_from_gram.is_some());
        let mut out = Vec::with_capacity(bytes);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&COMPACT_FORMAT.to_le_bytes());
        out.extend_from_slice(&(regions.len() as u16).to_le_bytes());
        out.extend_from_slice(lifting_sha256);
        out.extend_from_slice(&self.base_version.to_le_bytes());
        let output_at = output_from_gram.map_or(0, |off| off + 1);
        for d in [dims.p, dims.big_m, dims.input_dim, dims.output_dim, usize::from(dims.affine), output_at] {
            let d = u16::try_from(d).map_err(|_| wire("p", format!("dimension {d} exceeds u16")))?;
            out.extend_from_slice(&d.to_le_bytes());
        }
        for r in regions {
            let acc = &r.accumulator;
            if CompactDims::of(acc) != dims {
                return Err(LearningError::ConfigMismatch { region: r.region });
            }
            let region =
                u16::try_from(r.region).map_err(|_| wire("region", format!("{} exceeds u16", r.region)))?;
            out.extend_from_slice(&region.to_le_bytes());
            out.extend_from_slice(&[0; 6]);
            out.extend_from_slice(&acc.count().to_le_bytes());
            out.extend_from_slice(&r.next_force_sq_sum.to_le_bytes());
            let (g, h, s) = (acc.gram(), acc.cross(), acc.output_cross());
            let mut put = |v: f64| out.extend_from_slice(&v.to_le_bytes());
            for i in 0..dims.p {
                for j in 0..=i {
                    put(g[(i, j)]);
                }
            }
            for i in 0..h.nrows() {
                for j in 0..h.ncols() {
                    put(h[(i, j)]);
                }
            }
            if output_from_gram.is_none() {
                for i in 0..s.nrows() {
                    for j in 0..s.ncols() {
                        put(s[(i, j)]);
                    }
                }
            }
        }
        Ok(out)
    }

    /// Adds checked compact sums ([`CompactLearning::check`] against `set`) in place: a region seen before
    /// is added to, a new one starts from these sums.
    pub fn merge_compact(&mut self, set: &CellModelSet, c: &CompactLearning) -> Result<(), LearningError> {
        for r in &c.regions {
            let slot = match self.regions.iter().position(|s| s.region == r.region) {
                Some(i) => i,
                None => {
                    let acc = EdmdAccumulator::new(region_config(set))
                        .map_err(|e| LearningError::Koopman(e, r.region))?;
                    self.regions.push(RegionStats {
                        region: r.region,
                        accumulator: acc,
                        next_force_sq_sum: 0.0,
                    });
                    self.regions.len() - 1
                }
            };
            let s = &mut self.regions[slot];
            s.accumulator
                .add_sums(r.count, &r.gram_lower, &r.cross, &r.output_cross)
                .map_err(|e| LearningError::Koopman(e, r.region))?;
            s.next_force_sq_sum += r.next_force_sq_sum;
        }
        Ok(())
    }

    /// Statistics of `set` from checked compact sums.
    pub fn from_compact(set: &CellModelSet, c: &CompactLearning) -> Result<Self, LearningError> {
        let mut out = SwabLearning::new(set);
        out.base_version = c.base_version;
        out.merge_compact(set, c)?;
        Ok(out)
    }
}

/// Lowercase hex of a lifting digest: the same text as `bundle::sha256_hex` of the lifting's JSON.
pub fn digest_hex(d: &[u8; 32]) -> String {
    hex::encode(d)
}
