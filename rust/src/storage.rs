//! How a table's matrix entries are held in memory: read straight from the
//! file mapping (zero-copy; pages are touched only when a lookup reaches
//! them), or converted once into what a scene needs — intensity only, the
//! bands around a fixed wavelength, half precision.
//!
//! A mapped table is checked for infinite entries lazily, one (φd, θd) row
//! at a time on first use, so that opening a 1 GB table does not read it.

use half::f16;
use memmap2::Mmap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    Single,
    Half,
}

/// What a BSDF needs from a table: the part that is kept in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Layout {
    /// Matrix entries kept per node: 16 (polarized) or 1 (M00 only).
    pub entries: usize,
    /// The file's bands kept, as a half-open index range.
    pub bands: (usize, usize),
    pub precision: Precision,
}

impl Layout {
    /// Everything, as stored in the file.
    pub fn full(n_bands: usize) -> Layout {
        Layout { entries: 16, bands: (0, n_bands), precision: Precision::Single }
    }
}

const UNCHECKED: u8 = 0;
const FINITE: u8 = 1;
const INFINITE: u8 = 2;

pub(crate) enum Storage {
    /// Little-endian f32 inside the file mapping; `rows[r]` records whether
    /// row `r` (`row_len` elements) was checked for infinite values.
    Mapped { map: Arc<Mmap>, offset: usize, len: usize, row_len: usize, rows: Box<[AtomicU8]> },
    Single(Vec<f32>),
    Half(Vec<f16>),
}

/// An element type of the in-memory forms.
pub(crate) trait Elem: Copy {
    fn f32(self) -> f32;
}
impl Elem for f32 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self
    }
}
impl Elem for f16 {
    #[inline(always)]
    fn f32(self) -> f32 {
        self.to_f32()
    }
}

impl Storage {
    pub(crate) fn mapped(map: Arc<Mmap>, offset: usize, len: usize, row_len: usize) -> Storage {
        let rows = (0..len.div_ceil(row_len.max(1))).map(|_| AtomicU8::new(UNCHECKED)).collect();
        Storage::Mapped { map, offset, len, row_len, rows }
    }

    /// The f32 elements (`Mapped` and `Single`).
    #[inline]
    pub(crate) fn f32_slice(&self) -> Option<&[f32]> {
        match self {
            // SAFETY: `offset`/`len` were validated against the mapping and
            // the alignment checked when the view was made (TensorFile::to_f32).
            Storage::Mapped { map, offset, len, .. } => {
                Some(unsafe { std::slice::from_raw_parts(map.as_ptr().add(*offset) as *const f32, *len) })
            }
            Storage::Single(v) => Some(v),
            Storage::Half(_) => None,
        }
    }

    pub(crate) fn len(&self) -> usize {
        match self {
            Storage::Mapped { len, .. } => *len,
            Storage::Single(v) => v.len(),
            Storage::Half(v) => v.len(),
        }
    }

    /// Element `i` as f32 (tests and conversions; lookups use the slices).
    pub(crate) fn get(&self, i: usize) -> f32 {
        match self {
            Storage::Half(v) => v[i].to_f32(),
            s => s.f32_slice().unwrap()[i],
        }
    }

    /// Bytes held in memory for the entries (0 for the mapping: the page
    /// cache holds what was touched).
    pub(crate) fn owned_bytes(&self) -> usize {
        match self {
            Storage::Mapped { .. } => 0,
            Storage::Single(v) => 4 * v.len(),
            Storage::Half(v) => 2 * v.len(),
        }
    }

    /// Lets the OS drop the mapping's pages from this process's memory (after
    /// the table was copied elsewhere); later reads fault them back in from
    /// the file. No effect on converted tables.
    pub(crate) fn release_pages(&self) {
        if let Storage::Mapped { map, .. } = self {
            // SAFETY: a read-only private file mapping: MADV_DONTNEED only
            // drops clean pages, whose content the file still holds.
            let _ = unsafe { map.unchecked_advise(memmap2::UncheckedAdvice::DontNeed) };
        }
    }

    pub(crate) fn is_mapped(&self) -> bool {
        matches!(self, Storage::Mapped { .. })
    }

    /// Checks the row holding element `i` on its first use. Returns the
    /// index of an infinite element of that row, if any.
    #[inline]
    pub(crate) fn check_row(&self, i: usize) -> Result<(), usize> {
        let Storage::Mapped { row_len, rows, .. } = self else { return Ok(()) };
        let r = i / row_len;
        match rows[r].load(Ordering::Acquire) {
            FINITE => Ok(()),
            INFINITE => Err(self.first_infinite(r).unwrap_or(r * row_len)),
            _ => self.scan_row(r),
        }
    }

    #[cold]
    fn scan_row(&self, r: usize) -> Result<(), usize> {
        let Storage::Mapped { rows, .. } = self else { return Ok(()) };
        // Racing scans of the same row agree; the state only ever moves away from UNCHECKED.
        match self.first_infinite(r) {
            None => {
                rows[r].store(FINITE, Ordering::Release);
                Ok(())
            }
            Some(i) => {
                rows[r].store(INFINITE, Ordering::Release);
                Err(i)
            }
        }
    }

    fn first_infinite(&self, r: usize) -> Option<usize> {
        let Storage::Mapped { row_len, .. } = self else { return None };
        let data = self.f32_slice().unwrap();
        let start = r * row_len;
        let row = &data[start..(start + row_len).min(data.len())];
        row.iter().position(|v| v.is_infinite()).map(|k| start + k)
    }

    /// Rows checked so far (tests: only what lookups reached is read).
    pub(crate) fn rows_checked(&self) -> usize {
        match self {
            Storage::Mapped { rows, .. } => rows.iter().filter(|r| r.load(Ordering::Relaxed) != UNCHECKED).count(),
            _ => 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_elements_round_to_nearest() {
        let v = [0.1f32, 1.0, 1234.5, 6.0e-5];
        for x in v {
            let h = f16::from_f32(x);
            assert!((h.f32() - x).abs() <= x.abs() * 2f32.powi(-11) + 6e-8, "{x} -> {}", h.f32());
        }
    }
}
