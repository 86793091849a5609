//! A pBRDF table: grids over (φd, θd, θh, λ) and a 4×4 Mueller matrix per
//! node, with the multilinear lookup of the paper's Rusinkiewicz
//! parameterization (`docs/ARCHITECTURE.md`, "Lookup").
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use crate::error::{Error, ErrorKind, Result};
use crate::grid::{Axis, Cell, TableAxis};
use crate::row_cache::RowCache;
use crate::rusinkiewicz::HalfDiff;
use crate::storage::{first_out_of_range, Elem, Entries, Fault, Layout, Storage};
use crate::tensor_file::{Dtype, Identity, TensorFile};
use half::f16;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A table as held in memory, in one `Layout`, with its grids. Shared by
/// every BSDF that needs the same file in the same layout (`shared`).
pub struct Table {
    /// The file the table came from (`<memory>` for tables made in memory).
    pub path: PathBuf,
    /// The φd grid.
    pub phi_d: Axis,
    /// The θd grid.
    pub theta_d: Axis,
    /// The θh grid.
    pub theta_h: Axis,
    /// Band centres in nm (those kept by the layout).
    pub bands: Axis,
    data: Storage,
    layout: Layout,
    /// Strides (in elements) of φd, θd, θh and band.
    strides: [usize; 4],
    /// The file's identity when it was loaded (None: made in memory).
    pub(crate) identity: Option<Identity>,
    /// The first failure a lookup ran into (an infinite entry, or a file
    /// changed on disk, found when its row is first read); once set, every
    /// query through the C ABI reports it.
    error: OnceLock<Error>,
    /// Seconds the conversion into this layout took (None: as stored).
    pub converted_in: Option<f64>,
    /// Things the user should know about the file (shown in Mitsuba's log).
    pub warnings: Vec<String>,
}

/// The 8 spatial corners of a (φd, θd, θh) cell of one table: element
/// offsets and weights.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Corners {
    offsets: [usize; 8],
    weights: [f32; 8],
    /// False when a row of the cell could not be read: lookups give zero.
    readable: bool,
    /// The table they were made for (its address): only its rows were made readable.
    owner: usize,
}

impl Table {
    /// Opens a table as stored. Little-endian f32 entries are read through
    /// a row cache (only the header and grids are read now; each row is
    /// read and checked for infinite values on first use); other float
    /// types are converted to f32 and checked now.
    pub fn open(path: &Path) -> Result<Table> {
        let tf = TensorFile::open(path)?;
        let m = tf.field("M").ok_or_else(|| Error::table(path, "no field 'M' (the Mueller matrices); is this a pBRDF table?"))?;
        if m.shape.len() != 6 || m.shape[4] != 4 || m.shape[5] != 4 || m.shape[..4].contains(&0) {
            return Err(Error::table(path, format!("field 'M' has shape {:?}; expected (Nφd, Nθd, Nθh, Nλ, 4, 4)", m.shape)));
        }
        if !matches!(m.dtype, Dtype::F16 | Dtype::F32 | Dtype::F64) {
            return Err(Error::table(path, format!("field 'M' has dtype {:?}; expected a float type", m.dtype)));
        }
        let mut implicit = Vec::new();
        let mut axes = Vec::with_capacity(4);
        for (k, which) in TableAxis::ALL.into_iter().enumerate() {
            let n = m.shape[k] as usize;
            let name = which.field();
            let axis = match tf.field(name).filter(|f| f.len > 0) {
                Some(f) if f.len != n => {
                    return Err(Error::table(
                        path,
                        format!("grid field '{name}' has {} values (shape {:?}) but 'M' has {n} along that axis", f.len, f.shape),
                    ))
                }
                Some(f) => Axis::new(tf.convert_f64(f)?),
                None => {
                    implicit.push(format!("{name} ({}, {n} nodes)", which.implicit_description()));
                    which.implicit(n)
                }
            };
            axes.push(axis.map_err(|e| Error::table(path, format!("grid field '{name}': {e}")))?);
        }
        let warnings = if implicit.is_empty() {
            vec![]
        } else {
            vec![format!("no grid field for {}: using the implicit KAIST grid", implicit.join(", "))]
        };
        let axes: [Axis; 4] = axes.try_into().map_err(|_| Error::table(path, "expected 4 grids"))?;
        let row_len = axes[2].len() * axes[3].len() * 16;
        let data = if m.dtype == Dtype::F32 {
            Storage::Cached(RowCache::new(tf.source(), m.offset, m.len, row_len)?)
        } else {
            Storage::Single(tf.convert_f32(m)?)
        };
        let layout = Layout::full(axes[3].len());
        let mut table = Table::from_parts(path, axes, data, layout, warnings);
        table.identity = Some(tf.source().identity());
        if let Some(Entries::Single(v)) = table.data.entries() {
            first_out_of_range(v, 0).map_err(|f| table.describe(f))?;
        }
        Ok(table)
    }

    /// A table from values in memory (tests and tools).
    pub fn from_vec(phi_d: Axis, theta_d: Axis, theta_h: Axis, bands: Axis, values: Vec<f32>) -> Result<Table> {
        let n = phi_d.len() * theta_d.len() * theta_h.len() * bands.len() * 16;
        if values.len() != n {
            return Err(Error::argument(format!("table needs {n} values, got {}", values.len())));
        }
        let layout = Layout::full(bands.len());
        Ok(Table::from_parts(Path::new("<memory>"), [phi_d, theta_d, theta_h, bands], Storage::Single(values), layout, vec![]))
    }

    fn from_parts(path: &Path, axes: [Axis; 4], data: Storage, layout: Layout, warnings: Vec<String>) -> Table {
        let [phi_d, theta_d, theta_h, bands] = axes;
        let s_band = layout.entries;
        let s_th = s_band * bands.len();
        let s_td = s_th * theta_h.len();
        let s_phi = s_td * theta_d.len();
        Table {
            path: path.to_path_buf(),
            phi_d,
            theta_d,
            theta_h,
            bands,
            data,
            layout,
            strides: [s_phi, s_td, s_th, s_band],
            identity: None,
            error: OnceLock::new(),
            converted_in: None,
            warnings,
        }
    }

    /// This table (in its full layout) converted to `layout`, in parallel.
    /// Fails on an infinite entry, one that half precision cannot hold, or
    /// a file changed on disk, naming the file (and the entry's index).
    pub fn convert(&self, layout: Layout) -> Result<Table> {
        let (b0, b1) = layout.bands;
        if layout.entries != 1 && layout.entries != 16 || b0 >= b1 || b1 > self.bands.len() || self.layout != Layout::full(self.bands.len())
        {
            return Err(Error::argument(format!("invalid layout {layout:?} for a table with {} bands", self.bands.len())));
        }
        let start = std::time::Instant::now();
        let data = self.data.convert(self.strides[1], self.bands.len(), layout).map_err(|f| self.describe(f))?;
        let bands = Axis::new(self.bands.values()[b0..b1].to_vec()).expect("a sub-range of a valid grid");
        let axes = [self.phi_d.clone(), self.theta_d.clone(), self.theta_h.clone(), bands];
        let mut t = Table::from_parts(&self.path, axes, data, layout, self.warnings.clone());
        t.identity = self.identity;
        t.converted_in = Some(start.elapsed().as_secs_f64());
        Ok(t)
    }

    /// Grid sizes of φd, θd, θh and the kept bands.
    pub fn shape(&self) -> [usize; 4] {
        [self.phi_d.len(), self.theta_d.len(), self.theta_h.len(), self.bands.len()]
    }

    /// What of the file this table holds.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// Matrix entries per node kept in memory (16 or 1).
    pub fn entries(&self) -> usize {
        self.layout.entries
    }

    /// Element `i` of the entries in storage order (tests and tools).
    pub fn value(&self, i: usize) -> Result<f32> {
        self.data.get(i).map_err(|f| self.record(f))
    }

    /// Number of entries held (nodes × kept bands × kept entries).
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the table holds no entries (never, for a valid table).
    pub fn is_empty(&self) -> bool {
        self.data.len() == 0
    }

    /// Whether entries are read from the file as lookups reach them (the
    /// file as stored, single precision), rather than converted at load.
    pub fn is_read_on_demand(&self) -> bool {
        self.data.cache().is_some()
    }

    /// Bytes the converted entries occupy (0 when read on demand).
    pub fn owned_bytes(&self) -> usize {
        self.data.owned_bytes()
    }

    /// (φd, θd) rows read on demand so far.
    pub fn rows_read(&self) -> usize {
        self.data.rows_read()
    }

    /// M00 at a node, averaged over the kept bands (NaN if any band is NaN).
    pub fn node_m00(&self, phi_d: usize, theta_d: usize, theta_h: usize) -> Result<f32> {
        let [sp, sd, sh, sb] = self.strides;
        let base = phi_d * sp + theta_d * sd + theta_h * sh;
        let n = self.bands.len();
        let mut sum = 0.0;
        for b in 0..n {
            sum += self.value(base + b * sb)?;
        }
        Ok(sum / n as f32)
    }

    /// Per node (in (φd, θd, θh) order), `f` of its matrices, one per kept
    /// band (entries not kept are 0), with the validity rules applied
    /// (`validate`). One parallel pass over the table; a table read on
    /// demand is read around its cache, which stays as it is.
    pub fn reduce_nodes<T: Copy + Default + Send>(&self, f: impl Fn(&[[f32; 16]]) -> T + Sync) -> Result<Vec<T>> {
        if let Some(e) = self.error() {
            return Err(e.clone());
        }
        let e = self.layout.entries;
        self.data
            .reduce_nodes(self.strides[1], self.strides[2], |node| {
                let matrix = |v: &[f32]| {
                    let mut m = [0f32; 16];
                    m[..e].copy_from_slice(v);
                    validate(m)
                };
                // Up to 16 bands on the stack (the KAIST tables have 5).
                let mut mats = [[0f32; 16]; 16];
                let n = node.len() / e;
                if n <= mats.len() {
                    for (m, v) in mats.iter_mut().zip(node.chunks_exact(e)) {
                        *m = matrix(v);
                    }
                    f(&mats[..n])
                } else {
                    f(&node.chunks_exact(e).map(matrix).collect::<Vec<_>>())
                }
            })
            .map_err(|f| self.describe(f))
    }

    /// Records `e` as the table's error, unless one is recorded already.
    pub(crate) fn fail(&self, e: Error) -> Error {
        self.error.get_or_init(|| e).clone()
    }

    /// The entries as one array in memory, checked, for a copy elsewhere
    /// (e.g. a JIT backend's lookup): `Ok(None)` when they are in memory
    /// already (`entries`); otherwise read from the file now, in parallel.
    pub fn read_all(&self) -> Result<Option<Vec<f32>>> {
        if let Some(e) = self.error() {
            return Err(e.clone());
        }
        match self.data.cache() {
            None => Ok(None),
            Some(c) => c.read_all().map(Some).map_err(|f| self.describe(f)),
        }
    }

    /// The entries in storage order, when they are held in memory.
    pub fn entries_in_memory(&self) -> Option<Entries<'_>> {
        self.data.entries()
    }

    /// Strides (in elements) of φd, θd, θh and band.
    pub fn strides(&self) -> [usize; 4] {
        self.strides
    }

    /// The failure a lookup ran into, if any.
    pub fn error(&self) -> Option<&Error> {
        self.error.get()
    }

    fn unravel(&self, i: usize) -> Vec<usize> {
        let [sp, std_, sth, sb] = self.strides;
        let mut idx = vec![i / sp, i % sp / std_, i % std_ / sth, i % sth / sb];
        if self.layout.entries == 16 {
            idx.extend([i % 16 / 4, i % 4]);
        }
        idx
    }

    fn out_of_range_entry(&self, i: usize, x: f32) -> Error {
        let what = if x.is_infinite() { "an infinite value".to_string() } else { format!("{x:e}") };
        Error::table(
            &self.path,
            format!(
                "field 'M' holds {what} at index {:?}: entries must be finite and within ±{:e} (NaN marks a hole)",
                self.unravel(i),
                crate::storage::MAX_ENTRY
            ),
        )
    }

    /// The error a storage fault means.
    fn describe(&self, f: Fault) -> Error {
        match f {
            Fault::OutOfRange(i, x) => self.out_of_range_entry(i, x),
            Fault::Unrepresentable(i, x) => Error::table(
                &self.path,
                format!(
                    "precision 'half' cannot hold the value {x} of field 'M' at index {:?} (largest: 65504); use precision 'single'",
                    self.unravel(i)
                ),
            ),
            Fault::Read(e) => e,
            Fault::Failed => self.error().cloned().unwrap_or_else(|| Error::new(ErrorKind::Io, Some(&self.path), "read failed")),
        }
    }

    /// A lookup's fault, recorded as the table's error (the first one wins).
    fn record(&self, f: Fault) -> Error {
        let e = self.describe(f);
        self.error.get_or_init(|| e).clone()
    }

    /// The spatial cell of a Rusinkiewicz triple (shared by all bands). The
    /// rows it reaches are read on first use; a row that cannot be read
    /// (infinite entry, file changed on disk) records the error and gives a
    /// cell whose lookups are zero.
    #[inline]
    pub(crate) fn corners(&self, a: &HalfDiff) -> Corners {
        let axes = [(&self.phi_d, a.phi_d), (&self.theta_d, a.theta_d), (&self.theta_h, a.theta_h)];
        let cells: [(Cell, usize); 3] = std::array::from_fn(|k| {
            let (axis, x) = axes[k];
            // A single-node axis has stride 0 to its (virtual) upper node.
            let step = if axis.len() > 1 { self.strides[k] } else { 0 };
            (axis.locate(x), step)
        });
        let mut offsets = [0usize; 8];
        let mut weights = [0f32; 8];
        for (c, (o, w)) in offsets.iter_mut().zip(weights.iter_mut()).enumerate() {
            let mut off = 0;
            let mut wt = 1.0f32;
            for (k, (cell, step)) in cells.iter().enumerate() {
                let upper = (c >> (2 - k)) & 1 == 1;
                off += cell.index * self.strides[k] + if upper { *step } else { 0 };
                wt *= if upper { cell.t as f32 } else { 1.0 - cell.t as f32 };
            }
            *o = off;
            *w = wt;
        }
        // Corners 0, 2, 4, 6 have the lower θh node: they cover the cell's rows.
        let mut readable = true;
        for c in [0, 2, 4, 6] {
            if let Err(f) = self.data.ensure(offsets[c]) {
                // The first fault is kept; later ones (Failed) add nothing.
                self.error.get_or_init(|| self.describe(f));
                readable = false;
            }
        }
        Corners { offsets, weights, readable, owner: self as *const Table as usize }
    }

    /// The matrix of one band (an index into the kept bands) interpolated at
    /// the spatial corners, raw (a NaN anywhere in the cell propagates, as in
    /// the reference). Entries not kept are 0. Panics if `c` was made by
    /// another table or `band` is not a kept band.
    #[inline]
    pub(crate) fn band_raw(&self, c: &Corners, band: usize) -> [f32; 16] {
        assert!(c.owner == self as *const Table as usize, "corners of another table");
        assert!(band < self.bands.len(), "band {band} of {}", self.bands.len());
        if !c.readable {
            return [0.0; 16];
        }
        let base = band * self.strides[3];
        debug_assert!(c.offsets.iter().all(|&o| o + base + self.layout.entries <= self.data.len()));
        // SAFETY: `corners` of this table keep every offset + entries within
        // one band's slice (cell indices ≤ N − 1 per axis) and made the rows
        // readable; `band` was checked above.
        unsafe {
            match (&self.data, self.layout.entries) {
                (Storage::Half(v), 16) => gather::<f16, 16>(v.as_ptr(), c, base),
                (Storage::Half(v), _) => gather::<f16, 1>(v.as_ptr(), c, base),
                (Storage::Single(v), 16) => gather::<f32, 16>(v.as_ptr(), c, base),
                (Storage::Single(v), _) => gather::<f32, 1>(v.as_ptr(), c, base),
                (Storage::Cached(r), _) => gather::<f32, 16>(r.ptr(), c, base),
            }
        }
    }

    /// The matrix at Rusinkiewicz angles `a` and wavelength `lambda` (nm),
    /// with the table's validity rules applied (`validate`).
    pub fn lookup_at(&self, a: &HalfDiff, lambda: f64) -> [f32; 16] {
        self.lookup(&self.corners(a), lambda)
    }

    /// `lookup_at` in a cell already located (shared by several wavelengths).
    pub(crate) fn lookup(&self, c: &Corners, lambda: f64) -> [f32; 16] {
        let cell = self.bands.locate(lambda);
        let lo = self.band_raw(c, cell.index);
        let m = if self.bands.len() == 1 {
            lo
        } else {
            let hi = self.band_raw(c, cell.index + 1);
            let t = cell.t as f32;
            std::array::from_fn(|e| (1.0 - t) * lo[e] + t * hi[e])
        };
        validate(m)
    }

    /// The kept bands (half-open range of this table's band indices) that a
    /// lookup at `lambda` reads.
    pub fn bands_for(&self, lambda: f64) -> (usize, usize) {
        let n = self.bands.len();
        if n == 1 {
            return (0, 1);
        }
        let c = self.bands.locate(lambda);
        match c.t {
            t if t <= 0.0 => (c.index, c.index + 1),
            t if t >= 1.0 => (c.index + 1, c.index + 2),
            _ => (c.index, c.index + 2),
        }
    }
}

/// SAFETY: `data` holds at least `offsets[k] + base + E` elements for every
/// k, and the elements read are not being written.
#[inline(always)]
unsafe fn gather<T: Elem, const E: usize>(data: *const T, c: &Corners, base: usize) -> [f32; 16] {
    let mut m = [0f32; 16];
    for k in 0..8 {
        let src = data.add(c.offsets[k] + base);
        let w = c.weights[k];
        for (e, v) in m.iter_mut().take(E).enumerate() {
            *v += w * (*src.add(e)).f32();
        }
    }
    m
}

/// NaN marks an invalid measurement: a NaN intensity zeroes the matrix, any
/// other NaN entry counts as 0, and the intensity is clamped to be ≥ 0.
#[inline]
pub fn validate(mut m: [f32; 16]) -> [f32; 16] {
    if m[0].is_nan() {
        return [0.0; 16];
    }
    for v in &mut m {
        if v.is_nan() {
            *v = 0.0;
        }
    }
    m[0] = m[0].max(0.0);
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rusinkiewicz::HalfDiff;
    use crate::tensor_file::write;

    pub fn spectralon() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf")
    }

    /// A cell located in one table cannot be read in another (a smaller
    /// one, where its offsets would lie past the end), nor a band not kept.
    #[test]
    fn corners_are_checked_against_their_table_and_band() {
        let big = Table::open(&spectralon()).unwrap();
        let axis = |n: usize| Axis::new((0..n).map(|i| i as f64).collect()).unwrap();
        let small = Table::from_vec(axis(2), axis(2), axis(2), axis(1), vec![1.0; 8 * 16]).unwrap();
        let a = HalfDiff { phi_d: 3.0, theta_d: 1.5, theta_h: 1.5 };
        let c = big.corners(&a);
        assert!(std::panic::catch_unwind(|| small.band_raw(&c, 0)).is_err());
        assert!(std::panic::catch_unwind(|| big.band_raw(&c, 5)).is_err());
        assert!(big.band_raw(&c, 4).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn spectralon_loads_on_demand_with_implicit_grids() {
        let t = Table::open(&spectralon()).unwrap();
        assert_eq!(t.shape(), [22, 9, 9, 5]);
        assert!(t.is_read_on_demand() && t.rows_read() == 0);
        assert_eq!(t.warnings.len(), 1, "{:?}", t.warnings);
        assert!(t.warnings[0].contains("implicit KAIST grid"));
        assert_eq!(t.theta_h.spacing(), crate::grid::Spacing::Square);
    }

    #[test]
    fn lookup_at_a_node_returns_the_node() {
        let t = Table::open(&spectralon()).unwrap();
        let (p, d, h, b) = (7, 3, 4, 2);
        let a = HalfDiff { phi_d: t.phi_d.values()[p], theta_d: t.theta_d.values()[d], theta_h: t.theta_h.values()[h] };
        let m = t.lookup(&t.corners(&a), t.bands.values()[b]);
        let base = ((p * 9 + d) * 9 + h) * 5 * 16 + b * 16;
        let node = validate(std::array::from_fn(|e| t.value(base + e).unwrap()));
        for e in 0..16 {
            assert!((m[e] - node[e]).abs() <= 1e-6 * node[e].abs().max(1.0), "entry {e}: {} vs {}", m[e], node[e]);
        }
    }

    #[test]
    fn lookup_between_nodes_is_multilinear() {
        // A table linear in every coordinate is reproduced exactly.
        let phi = TableAxis::PhiD.implicit(5).unwrap();
        let td = TableAxis::ThetaD.implicit(4).unwrap();
        let th = TableAxis::ThetaH.implicit(6).unwrap();
        let bands = Axis::new(vec![450.0, 550.0, 650.0]).unwrap();
        let f = |p: f64, d: f64, h: f64, l: f64, e: usize| (p + 2.0 * d - h + 0.01 * l) * (e as f64 + 1.0);
        let mut v = Vec::new();
        for &p in phi.values() {
            for &d in td.values() {
                for &h in th.values() {
                    for &l in bands.values() {
                        for e in 0..16 {
                            v.push(f(p, d, h, l, e) as f32 + 10.0);
                        }
                    }
                }
            }
        }
        let t = Table::from_vec(phi, td, th.clone(), bands, v).unwrap();
        // θh is linear only within a cell, so test inside one cell of θh.
        let h0 = th.values()[2] * 0.3 + th.values()[3] * 0.7;
        let a = HalfDiff { phi_d: 0.3, theta_d: 0.4, theta_h: h0 };
        let m = t.lookup(&t.corners(&a), 512.0);
        for e in 0..16 {
            let expect = f(0.3, 0.4, h0, 512.0, e) + 10.0;
            assert!((m[e] as f64 - expect).abs() < 1e-3, "entry {e}: {} vs {expect}", m[e]);
        }
        // Outside the grid the value is clamped to the boundary.
        let out = t.lookup(&t.corners(&HalfDiff { phi_d: 9.0, theta_d: -1.0, theta_h: h0 }), 900.0);
        let edge = t.lookup(&t.corners(&HalfDiff { phi_d: std::f64::consts::PI, theta_d: 0.0, theta_h: h0 }), 650.0);
        for e in 0..16 {
            assert!((out[e] - edge[e]).abs() < 1e-4 * edge[e].abs(), "entry {e}");
        }
    }

    #[test]
    fn validity_rules() {
        let mut m = [1.0f32; 16];
        m[3] = f32::NAN;
        let v = validate(m);
        assert_eq!(v[3], 0.0);
        m[0] = f32::NAN;
        assert_eq!(validate(m), [0.0; 16]);
        m[0] = -0.5;
        m[3] = 0.2;
        assert_eq!(validate(m)[0], 0.0);
    }

    fn small_table(dir: &Path, grid_th: &[f32], m: &[f32]) -> PathBuf {
        let p = dir.join("t.pbsdf");
        let b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let wv: Vec<u8> = [450u16, 650].iter().flat_map(|x| x.to_le_bytes()).collect();
        write(
            &p,
            &[
                ("phi_d", Dtype::F32, &[1, 2], &b(&[-3.0, 3.0])),
                ("theta_d", Dtype::F32, &[1, 2], &b(&[0.0, 1.5])),
                ("theta_h", Dtype::F32, &[1, grid_th.len() as u64], &b(grid_th)),
                ("wvls", Dtype::U16, &[2], &wv),
                ("M", Dtype::F32, &[2, 2, 2, 2, 4, 4], &b(m)),
            ],
        )
        .unwrap();
        p
    }

    #[test]
    fn rejects_invalid_tables_naming_the_file() {
        use crate::storage::{Layout, Precision};
        let dir = tempfile::tempdir().unwrap();
        let ones = vec![1.0f32; 256];
        let p = small_table(dir.path(), &[1.0, 0.5], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("t.pbsdf") && e.contains("theta_h") && e.contains("increasing"), "{e}");

        let p = small_table(dir.path(), &[0.0, 0.5, 1.0], &ones);
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("has 3 values"), "{e}");

        // An infinite entry is found by the first lookup reaching its
        // (φd, θd) row of the mapping, or at once by a conversion.
        let p = dir.path().join("inf.pbsdf");
        let mut m = vec![1.0f32; 3 * 3 * 2 * 16];
        m[((2 * 3 + 2) * 2 + 1) * 16 + 5] = f32::INFINITY;
        let bytes: Vec<u8> = m.iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("M", Dtype::F32, &[3, 3, 2, 1, 4, 4], &bytes)]).unwrap();
        let t = Table::open(&p).unwrap();
        assert!(t.is_read_on_demand() && t.error().is_none() && t.rows_read() == 0);
        let near = t.corners(&HalfDiff { phi_d: -3.0, theta_d: 0.1, theta_h: 0.5 });
        assert_eq!(t.lookup(&near, 500.0)[0], 1.0);
        assert!(t.error().is_none() && t.rows_read() == 4);
        let c = t.corners(&HalfDiff { phi_d: 3.0, theta_d: 1.5, theta_h: 0.5 });
        assert_eq!(t.lookup(&c, 500.0), [0.0; 16]);
        let e = t.error().unwrap().to_string();
        assert!(e.contains("inf.pbsdf") && e.contains("infinite") && e.contains("[2, 2, 1, 0, 1, 1]"), "{e}");
        assert_eq!(t.rows_read(), 7);
        let e = t.convert(Layout { entries: 16, bands: (0, 1), precision: Precision::Half }).err().unwrap().to_string();
        assert!(e.contains("infinite") && e.contains("[2, 2, 1, 0, 1, 1]"), "{e}");
        // M00 alone is finite.
        assert!(t.convert(Layout { entries: 1, bands: (0, 1), precision: Precision::Single }).is_ok());

        // A finite entry too large for the lookup's products is refused like an infinite one.
        for (x, shown) in [(2e38f32, "2e38"), (-1.5e31, "-1.5e31")] {
            m[((2 * 3 + 2) * 2 + 1) * 16 + 5] = x;
            let bytes: Vec<u8> = m.iter().flat_map(|x| x.to_le_bytes()).collect();
            write(&p, &[("M", Dtype::F32, &[3, 3, 2, 1, 4, 4], &bytes)]).unwrap();
            let t = Table::open(&p).unwrap();
            assert_eq!(t.lookup_at(&HalfDiff { phi_d: 3.0, theta_d: 1.5, theta_h: 0.5 }, 500.0), [0.0; 16]);
            let e = t.error().unwrap().to_string();
            assert!(e.contains("inf.pbsdf") && e.contains(shown) && e.contains("1e30") && e.contains("[2, 2, 1, 0, 1, 1]"), "{e}");
        }
        m[((2 * 3 + 2) * 2 + 1) * 16 + 5] = 1e30;
        let bytes: Vec<u8> = m.iter().flat_map(|x| x.to_le_bytes()).collect();
        write(&p, &[("M", Dtype::F32, &[3, 3, 2, 1, 4, 4], &bytes)]).unwrap();
        assert!(Table::open(&p).unwrap().read_all().is_ok());

        let p = small_table(dir.path(), &[0.0, 1.0], &ones);
        assert!(Table::open(&p).unwrap().warnings.is_empty());

        // A file truncated to half its size (the reference loads it and returns NaN).
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = Table::open(&p).err().unwrap().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}

#[cfg(test)]
mod layout_tests {
    use super::tests::spectralon;
    use super::*;
    use crate::rusinkiewicz::HalfDiff;
    use crate::storage::Precision;
    use proptest::prelude::*;

    fn raw() -> Table {
        Table::open(&spectralon()).unwrap()
    }

    proptest! {
        /// M00-only and band subsets reproduce the full table's lookups
        /// exactly; half precision within its rounding (2⁻¹¹ relative).
        #[test]
        fn converted_layouts_look_up_like_the_full_table(ph in -3.2f64..3.2, td in 0.0f64..1.6, th in 0.0f64..1.6, l in 440.0f64..660.0) {
            let t = raw();
            let a = HalfDiff { phi_d: ph, theta_d: td, theta_h: th };
            let full = t.lookup(&t.corners(&a), l);
            let m00 = t.convert(Layout { entries: 1, bands: (0, 5), precision: Precision::Single }).unwrap();
            prop_assert_eq!(m00.lookup(&m00.corners(&a), l)[0], full[0]);
            let (b0, b1) = t.bands_for(l);
            let sub = t.convert(Layout { entries: 16, bands: (b0, b1), precision: Precision::Single }).unwrap();
            let s = sub.lookup(&sub.corners(&a), l);
            for e in 0..16 { prop_assert!((s[e] - full[e]).abs() <= 1e-6 * full[0].max(1e-3), "entry {}: {} vs {}", e, s[e], full[e]); }
            let half = t.convert(Layout { entries: 16, bands: (0, 5), precision: Precision::Half }).unwrap();
            let h = half.lookup(&half.corners(&a), l);
            // Each node rounds by 2⁻¹¹ of itself; measured entries may exceed M00 (grazing θd).
            let scale = full.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
            for e in 0..16 { prop_assert!((h[e] - full[e]).abs() <= 2f32.powi(-11) * 2.0 * scale, "entry {}: {} vs {}", e, h[e], full[e]); }
        }
    }

    #[test]
    fn layouts_report_their_memory() {
        let t = raw();
        assert_eq!(t.owned_bytes(), 0);
        let n = 22 * 9 * 9 * 5;
        let m00 = t.convert(Layout { entries: 1, bands: (0, 5), precision: Precision::Half }).unwrap();
        assert_eq!((m00.owned_bytes(), m00.len(), m00.entries()), (2 * n, n, 1));
        assert_eq!(t.bands_for(300.0), (0, 1));
        assert_eq!(t.bands_for(900.0), (4, 5));
        assert_eq!(t.bands_for(520.0), (1, 3));
        let one = t.convert(Layout { entries: 16, bands: (4, 5), precision: Precision::Single }).unwrap();
        assert_eq!((one.shape(), one.owned_bytes()), ([22, 9, 9, 1], 4 * 16 * n / 5));
    }

    #[test]
    fn half_rejects_what_it_cannot_hold() {
        let axis = || Axis::new(vec![0.0, 1.0]).unwrap();
        let mut v = vec![1.0f32; 256];
        v[5] = 1e5;
        let t = Table::from_vec(axis(), axis(), axis(), axis(), v).unwrap();
        let e = t.convert(Layout { entries: 16, bands: (0, 2), precision: Precision::Half }).err().unwrap().to_string();
        assert!(e.contains("100000") && e.contains("[0, 0, 0, 0, 1, 1]") && e.contains("single"), "{e}");
        // The intensity alone fits.
        assert!(t.convert(Layout { entries: 1, bands: (0, 2), precision: Precision::Half }).is_ok());
    }
}
