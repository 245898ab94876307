//! Coverage of the site: contact footprints rasterised onto a grid (1 mm by default).
//!
//! A grid cell is covered by a footprint when the cell's centre lies inside it. Each footprint adds
//! one hit and a dose (pressure x dt, in the caller's units) to every cell it covers. Footprints are
//! written into difference arrays in O(rows) (rotated rectangles: one span per grid row) or O(1)
//! (axis-aligned rectangles and pad cells: four corners of a 2-D difference array); [`CoverageGrid::finish`]
//! integrates them once. This is what makes a 95 s swab at 500 Hz (47,500 footprints) cheap.
//! Hits are integers, so "covered" is exact and never a rounding residue of the dose.

use super::{ContactError, PadFrame, PAD_CELLS, PAD_PITCH};

/// The rasterisation grid over a `width x height` site (m), origin at the site corner.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    pub width: f64,
    pub height: f64,
    /// Cell side (m). Default 1 mm.
    pub cell: f64,
}

impl Default for GridSpec {
    fn default() -> Self {
        Self { width: 0.1, height: 0.1, cell: 0.001 }
    }
}

/// A rectangular footprint of the sponge at a pose on the site.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectFootprint {
    /// Centre in the site frame (m).
    pub x: f64,
    pub y: f64,
    /// Heading of the footprint's length axis from site +x (rad).
    pub yaw: f64,
    /// Extent along the heading (m).
    pub length: f64,
    /// Extent across the heading (m).
    pub width: f64,
}

/// What a swab achieved on the site.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CoverageReport {
    pub covered_cells: usize,
    pub total_cells: usize,
    /// covered_cells / total_cells, in [0, 1].
    pub covered_fraction: f64,
    /// Mean dose over all site cells.
    pub dose_mean: f64,
    /// Coefficient of variation (population SD / mean) of the dose over all site cells, uncovered
    /// cells counting as zero; `None` when no dose was applied.
    pub dose_cv: Option<f64>,
    /// The same over the covered cells only.
    pub dose_cv_covered: Option<f64>,
}

/// Coverage accumulator; all buffers are allocated in [`CoverageGrid::new`].
#[derive(Debug, Clone)]
pub struct CoverageGrid {
    spec: GridSpec,
    inv_cell: f64,
    nx: usize,
    ny: usize,
    /// Per-row 1-D difference arrays, ny x (nx + 1).
    row_hits: Vec<i64>,
    row_dose: Vec<f64>,
    /// 2-D difference arrays, (ny + 1) x (nx + 1).
    box_hits: Vec<i64>,
    box_dose: Vec<f64>,
    /// Integrated maps, ny x nx, row-major (row = y index).
    hits: Vec<u64>,
    dose: Vec<f64>,
    col_hits: Vec<i64>,
    col_dose: Vec<f64>,
    /// Pad frames accumulate per pad cell (hits, dose) for the current pad origin and are spread
    /// onto the grid only when the origin changes or at `finish`: O(1) per active cell per frame.
    pad_origin: Option<[f64; 2]>,
    pad_hits: [i64; PAD_CELLS * PAD_CELLS],
    pad_dose: [f64; PAD_CELLS * PAD_CELLS],
}

/// Slack on cell-centre tests so that an edge placed exactly on a cell boundary is not decided by
/// the last bit of a float (a micrometre-scale epsilon in cell units).
const EDGE_SLACK: f64 = 1e-9;

impl CoverageGrid {
    /// A grid of ceil(width / cell) x ceil(height / cell) cells.
    pub fn new(spec: GridSpec) -> Result<Self, ContactError> {
        for (field, v) in [("width", spec.width), ("height", spec.height), ("cell", spec.cell)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ContactError::InvalidParameter {
                    name: field,
                    value: v,
                    reason: "grid sizes must be finite and > 0",
                });
            }
        }
        let nx = (spec.width / spec.cell - EDGE_SLACK).ceil() as usize;
        let ny = (spec.height / spec.cell - EDGE_SLACK).ceil() as usize;
        if nx.saturating_mul(ny) > 100_000_000 {
            return Err(ContactError::InvalidParameter {
                name: "cell",
                value: spec.cell,
                reason: "grid would exceed 1e8 cells",
            });
        }
        Ok(Self {
            spec,
            inv_cell: 1.0 / spec.cell,
            nx,
            ny,
            row_hits: vec![0; ny * (nx + 1)],
            row_dose: vec![0.0; ny * (nx + 1)],
            box_hits: vec![0; (ny + 1) * (nx + 1)],
            box_dose: vec![0.0; (ny + 1) * (nx + 1)],
            hits: vec![0; nx * ny],
            dose: vec![0.0; nx * ny],
            col_hits: vec![0; nx + 1],
            col_dose: vec![0.0; nx + 1],
            pad_origin: None,
            pad_hits: [0; PAD_CELLS * PAD_CELLS],
            pad_dose: [0.0; PAD_CELLS * PAD_CELLS],
        })
    }

    pub fn spec(&self) -> &GridSpec {
        &self.spec
    }
    /// Cells along x.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Cells along y.
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// Forgets every footprint.
    pub fn clear(&mut self) {
        self.row_hits.fill(0);
        self.row_dose.fill(0.0);
        self.box_hits.fill(0);
        self.box_dose.fill(0.0);
        self.hits.fill(0);
        self.dose.fill(0.0);
        self.pad_origin = None;
        self.pad_hits.fill(0);
        self.pad_dose.fill(0.0);
    }

    /// Spreads the pad-cell accumulator onto the grid's difference arrays.
    fn flush_pad(&mut self) {
        let Some([ox, oy]) = self.pad_origin.take() else {
            return;
        };
        for k in 0..PAD_CELLS * PAD_CELLS {
            let hits = std::mem::take(&mut self.pad_hits[k]);
            let dose = std::mem::take(&mut self.pad_dose[k]);
            if hits > 0 {
                let (x0, y0) =
                    (ox + (k % PAD_CELLS) as f64 * PAD_PITCH, oy + (k / PAD_CELLS) as f64 * PAD_PITCH);
                self.add_box(x0, x0 + PAD_PITCH, y0, y0 + PAD_PITCH, hits, dose);
            }
        }
    }

    /// Index range of cells whose centres (k + 1/2) * cell lie in [lo, hi], clipped to 0..n.
    fn cell_range(&self, lo: f64, hi: f64, n: usize) -> Option<(usize, usize)> {
        let first = fast_ceil(lo * self.inv_cell - 0.5 - EDGE_SLACK).max(0.0);
        let last = fast_floor(hi * self.inv_cell - 0.5 + EDGE_SLACK).min(n as f64 - 1.0);
        (first <= last).then_some((first as usize, last as usize))
    }

    /// Adds an axis-aligned box [x0, x1] x [y0, y1] with `hits` and `dose` per covered cell, O(1).
    fn add_box(&mut self, x0: f64, x1: f64, y0: f64, y1: f64, hits: i64, dose: f64) {
        let (Some((i0, i1)), Some((j0, j1))) =
            (self.cell_range(x0, x1, self.nx), self.cell_range(y0, y1, self.ny))
        else {
            return;
        };
        let w = self.nx + 1;
        for (idx, sign) in
            [(j0 * w + i0, 1), (j0 * w + i1 + 1, -1), ((j1 + 1) * w + i0, -1), ((j1 + 1) * w + i1 + 1, 1)]
        {
            self.box_hits[idx] += sign * hits;
            self.box_dose[idx] += sign as f64 * dose;
        }
    }

    /// Adds the sponge's rectangle at a pose, with `dose` (e.g. pressure x dt, >= 0) per covered cell.
    pub fn add_footprint(&mut self, fp: &RectFootprint, dose: f64) -> Result<(), ContactError> {
        for (field, v) in [("x", fp.x), ("y", fp.y), ("yaw", fp.yaw), ("dose", dose)] {
            if !v.is_finite() {
                return Err(ContactError::InvalidFootprint { field, value: v });
            }
        }
        for (field, v) in [("length", fp.length), ("width", fp.width)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ContactError::InvalidFootprint { field, value: v });
            }
        }
        if dose < 0.0 {
            return Err(ContactError::InvalidFootprint { field: "dose", value: dose });
        }
        let (s, c) = fp.yaw.sin_cos();
        let (hl, hw) = (fp.length / 2.0, fp.width / 2.0);
        // Axis-aligned (the plan's strokes): O(1) in the 2-D difference array.
        const AXIS_TOL: f64 = 1e-12;
        if s.abs() < AXIS_TOL || c.abs() < AXIS_TOL {
            let (hx, hy) = if s.abs() < AXIS_TOL { (hl, hw) } else { (hw, hl) };
            self.add_box(fp.x - hx, fp.x + hx, fp.y - hy, fp.y + hy, 1, dose);
            return Ok(());
        }
        // Rotated: one span per grid row. Inside iff |dx c + dy s| <= hl and |-dx s + dy c| <= hw.
        let ext_y = hl * s.abs() + hw * c.abs();
        let Some((j0, j1)) = self.cell_range(fp.y - ext_y, fp.y + ext_y, self.ny) else {
            return Ok(());
        };
        let w = self.nx + 1;
        // Slab 1: c dx in [-hl - dy s, hl - dy s]; slab 2: -s dx in [-hw - dy c, hw - dy c]. Both
        // bounds are linear in dy; which end is the lower one is fixed by the signs of c and -s.
        let (inv_c, inv_ns) = (1.0 / c, -1.0 / s);
        let (lo1, hi1) = sorted(-hl * inv_c, hl * inv_c);
        let (lo2, hi2) = sorted(-hw * inv_ns, hw * inv_ns);
        let (k1, k2) = (-s * inv_c, -c * inv_ns);
        let y_first = (j0 as f64 + 0.5) * self.spec.cell - fp.y;
        for j in j0..=j1 {
            let dy = y_first + (j - j0) as f64 * self.spec.cell;
            let lo = fp.x + (lo1 + dy * k1).max(lo2 + dy * k2);
            let hi = fp.x + (hi1 + dy * k1).min(hi2 + dy * k2);
            if let Some((i0, i1)) = self.cell_range(lo, hi, self.nx) {
                let row = j * w;
                self.row_hits[row + i0] += 1;
                self.row_hits[row + i1 + 1] -= 1;
                self.row_dose[row + i0] += dose;
                self.row_dose[row + i1 + 1] -= dose;
            }
        }
        Ok(())
    }

    /// Adds a pad frame: every pad cell with force >= `threshold` (and > 0) covers the grid cells
    /// under it, with dose force x `dt`. The pad lies axis-aligned under the site with its corner at
    /// `pad_origin` (site frame, m); cell (row, col) spans x in origin + [col, col + 1] * pitch.
    pub fn add_pad_frame(
        &mut self,
        frame: &PadFrame,
        pad_origin: [f64; 2],
        threshold: f64,
        dt: f64,
    ) -> Result<(), ContactError> {
        for (field, v) in [("pad_origin.x", pad_origin[0]), ("pad_origin.y", pad_origin[1])] {
            if !v.is_finite() {
                return Err(ContactError::InvalidFootprint { field, value: v });
            }
        }
        if !threshold.is_finite() || threshold < 0.0 {
            return Err(ContactError::InvalidParameter {
                name: "threshold",
                value: threshold,
                reason: "must be finite and >= 0",
            });
        }
        if !dt.is_finite() || dt <= 0.0 {
            return Err(ContactError::InvalidParameter {
                name: "dt",
                value: dt,
                reason: "must be finite and > 0",
            });
        }
        // Validate the whole frame before writing so a bad frame leaves the grid untouched.
        if !frame.as_flattened().iter().all(|f| f.is_finite()) {
            for (row, line) in frame.iter().enumerate() {
                if let Some((col, &value)) = line.iter().enumerate().find(|(_, f)| !f.is_finite()) {
                    return Err(ContactError::NonFiniteForce { row, col, value });
                }
            }
        }
        if self.pad_origin != Some(pad_origin) {
            self.flush_pad();
            self.pad_origin = Some(pad_origin);
        }
        for ((&f, hits), dose) in
            frame.as_flattened().iter().zip(self.pad_hits.iter_mut()).zip(self.pad_dose.iter_mut())
        {
            if f >= threshold && f > 0.0 {
                *hits += 1;
                *dose += f * dt;
            }
        }
        Ok(())
    }

    /// Integrates the difference arrays into the hit and dose maps and reports. Idempotent;
    /// allocation-free.
    pub fn finish(&mut self) -> CoverageReport {
        self.flush_pad();
        let (nx, ny, w) = (self.nx, self.ny, self.nx + 1);
        self.col_hits.fill(0);
        self.col_dose.fill(0.0);
        let (mut covered, mut sum) = (0usize, 0.0);
        for j in 0..ny {
            let (mut run_h, mut run_d, mut box_h, mut box_d) = (0i64, 0.0, 0i64, 0.0);
            for i in 0..nx {
                self.col_hits[i] += self.box_hits[j * w + i];
                self.col_dose[i] += self.box_dose[j * w + i];
                box_h += self.col_hits[i];
                box_d += self.col_dose[i];
                run_h += self.row_hits[j * w + i];
                run_d += self.row_dose[j * w + i];
                let h = (run_h + box_h).max(0) as u64;
                // Integer hits decide coverage; the dose of an uncovered cell is exactly 0.
                let d = if h == 0 { 0.0 } else { (run_d + box_d).max(0.0) };
                self.hits[j * nx + i] = h;
                self.dose[j * nx + i] = d;
                covered += (h > 0) as usize;
                sum += d;
            }
        }
        let total = nx * ny;
        let mean = sum / total as f64;
        let mean_cov = if covered > 0 { sum / covered as f64 } else { 0.0 };
        let (mut var, mut var_cov) = (0.0, 0.0);
        for (&d, &h) in self.dose.iter().zip(&self.hits) {
            var += (d - mean) * (d - mean);
            if h > 0 {
                var_cov += (d - mean_cov) * (d - mean_cov);
            }
        }
        let cv = |var: f64, n: usize, mean: f64| (mean > 0.0).then(|| (var / n as f64).sqrt() / mean);
        CoverageReport {
            covered_cells: covered,
            total_cells: total,
            covered_fraction: covered as f64 / total as f64,
            dose_mean: mean,
            dose_cv: cv(var, total, mean),
            dose_cv_covered: cv(var_cov, covered.max(1), mean_cov),
        }
    }

    /// Hits per cell (ny x nx, row-major, row = y), as of the last [`CoverageGrid::finish`].
    pub fn hits(&self) -> &[u64] {
        &self.hits
    }

    /// Dose per cell (ny x nx, row-major), as of the last [`CoverageGrid::finish`].
    pub fn doses(&self) -> &[f64] {
        &self.dose
    }
}

// `f64::floor`/`ceil` are libm calls on baseline x86-64 (no SSE4.1 roundsd); this is the hot
// operation of the rasteriser. Exact for |v| < 2^52; beyond that the saturating cast only moves
// a far-off-grid bound further off the grid, which the clipping then discards.
#[inline(always)]
fn fast_floor(v: f64) -> f64 {
    let t = v as i64 as f64;
    if t > v {
        t - 1.0
    } else {
        t
    }
}

#[inline(always)]
fn fast_ceil(v: f64) -> f64 {
    let t = v as i64 as f64;
    if t < v {
        t + 1.0
    } else {
        t
    }
}

fn sorted(a: f64, b: f64) -> (f64, f64) {
    if a <= b {
        (a, b)
    } else {
        (b, a)
    }
}
