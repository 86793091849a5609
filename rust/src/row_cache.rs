//! A read-through cache of a table's rows: the memory a full table needs is
//! reserved at load (anonymous, committed by the OS only where written), and
//! each (φd, θd) row — all θh, bands and entries of it — is read from the
//! file with one positioned read the first time a lookup reaches it.
//!
//! This keeps what a memory mapping gives (load reads only the header and
//! grids; resident memory grows with what renders touch) without its
//! failure modes: a row is only ever served if it was read while the file
//! was still the one loaded (`Source::read_at` checks its identity after
//! each read), so a file truncated or rewritten under a running render gives
//! a clear error from the first query that needs a row not yet read, never
//! SIGBUS and never a mix of old and new contents.

use crate::error::Error;
use crate::storage::{first_out_of_range, Fault};
use crate::tensor_file::Source;
use memmap2::MmapMut;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};

const EMPTY: u8 = 0;
const FILLING: u8 = 1;
const READY: u8 = 2;
const FAILED: u8 = 3;

pub(crate) struct RowCache {
    source: Arc<Source>,
    /// Byte offset of element 0 in the file (little-endian f32 elements).
    offset: u64,
    len: usize,
    row_len: usize,
    /// `len` native f32, written row by row; only READY rows are read.
    _mem: MmapMut,
    base: *mut f32,
    rows: Box<[AtomicU8]>,
    /// Where threads wait for a row another thread is reading: a row is read
    /// once, so waits are rare and one pair serves the whole cache.
    filled: (Mutex<()>, Condvar),
}

// SAFETY: `base` points into `_mem`, owned by the cache. A row's memory is
// written only by the one thread that moved its state from EMPTY to FILLING,
// and read only after an Acquire load saw READY (stored with Release after
// the write): no data race.
unsafe impl Send for RowCache {}
unsafe impl Sync for RowCache {}

/// Marks a row FAILED if its fill unwinds, so that no thread waits forever.
struct FillGuard<'a>(&'a RowCache, usize);
impl Drop for FillGuard<'_> {
    fn drop(&mut self) {
        if self.0.rows[self.1].load(Ordering::Relaxed) == FILLING {
            self.0.done(self.1, FAILED);
        }
    }
}

impl RowCache {
    /// A cache of `len` f32 at byte `offset` of `source`, in rows of `row_len`.
    pub(crate) fn new(source: Arc<Source>, offset: u64, len: usize, row_len: usize) -> crate::error::Result<RowCache> {
        let row_len = row_len.max(1);
        let bytes = len.checked_mul(4).ok_or_else(|| Error::table(source.path(), "table too large"))?;
        let mut mem = MmapMut::map_anon(bytes.max(1)).map_err(|e| Error::io(source.path(), &e))?;
        let base = mem.as_mut_ptr() as *mut f32;
        let rows = (0..len.div_ceil(row_len)).map(|_| AtomicU8::new(EMPTY)).collect();
        Ok(RowCache { source, offset, len, row_len, _mem: mem, base, rows, filled: (Mutex::new(()), Condvar::new()) })
    }

    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// The elements; only those of rows `ensure_row` accepted may be read.
    #[inline(always)]
    pub(crate) fn ptr(&self) -> *const f32 {
        self.base
    }

    /// Makes the row holding element `i` readable, reading it on first use.
    #[inline]
    pub(crate) fn ensure_row(&self, i: usize) -> Result<(), Fault> {
        let r = i / self.row_len;
        if self.rows[r].load(Ordering::Acquire) == READY {
            return Ok(());
        }
        self.fill(r)
    }

    #[cold]
    fn fill(&self, r: usize) -> Result<(), Fault> {
        let state = &self.rows[r];
        loop {
            match state.compare_exchange(EMPTY, FILLING, Ordering::Acquire, Ordering::Acquire) {
                Ok(_) => break,
                Err(READY) => return Ok(()),
                Err(FAILED) => return Err(Fault::Failed),
                Err(_) => {
                    // Another thread is reading it: sleep until it is done (`done` wakes us).
                    let mut lock = self.filled.0.lock().unwrap_or_else(PoisonError::into_inner);
                    while state.load(Ordering::Acquire) == FILLING {
                        lock = self.filled.1.wait(lock).unwrap_or_else(PoisonError::into_inner);
                    }
                }
            }
        }
        let guard = FillGuard(self, r);
        let (start, n) = self.extent(r);
        // SAFETY: this thread owns row `r` (FILLING): no one else writes or
        // reads these elements until READY is stored below.
        let row = unsafe { std::slice::from_raw_parts_mut(self.base.add(start), n) };
        let result = self.read_checked(r, row);
        self.done(r, if result.is_ok() { READY } else { FAILED });
        drop(guard);
        result
    }

    /// Ends row `r`'s fill with `state` and wakes the threads waiting for it.
    /// The lock taken after the store orders it before any waiter's check:
    /// a waiter that saw FILLING is asleep before the lock is free, so the
    /// wake is never missed.
    fn done(&self, r: usize, state: u8) {
        self.rows[r].store(state, Ordering::Release);
        drop(self.filled.0.lock().unwrap_or_else(PoisonError::into_inner));
        self.filled.1.notify_all();
    }

    fn extent(&self, r: usize) -> (usize, usize) {
        let start = r * self.row_len;
        (start, self.row_len.min(self.len - start))
    }

    /// Reads the rows from `r` on into `dst` (whole rows, native f32); the
    /// cache itself is not filled.
    pub(crate) fn read_rows(&self, r: usize, dst: &mut [f32]) -> Result<(), Fault> {
        let start = r * self.row_len;
        // SAFETY: any bytes are valid f32; the slice covers `dst` exactly.
        let bytes = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut u8, dst.len() * 4) };
        self.source.read_at(self.offset + 4 * start as u64, bytes).map_err(Fault::Read)?;
        for v in dst.iter_mut() {
            *v = f32::from_le_bytes(v.to_ne_bytes());
        }
        Ok(())
    }

    /// `read_rows`, then a check for infinite values.
    fn read_checked(&self, r: usize, dst: &mut [f32]) -> Result<(), Fault> {
        self.read_rows(r, dst)?;
        first_out_of_range(dst, r * self.row_len)
    }

    /// The whole table as one owned array (read in parallel, checked), for
    /// a copy elsewhere; the cache itself is not filled.
    pub(crate) fn read_all(&self) -> Result<Vec<f32>, Fault> {
        use rayon::prelude::*;
        let mut out = vec![0f32; self.len];
        // Chunks of rows large enough to amortise a read (≥ 1 MiB).
        let rows_per_chunk = (262_144 / self.row_len).max(1);
        let failed = out
            .par_chunks_mut(rows_per_chunk * self.row_len)
            .enumerate()
            .map(|(c, chunk)| self.read_checked(c * rows_per_chunk, chunk))
            .find_first(Result::is_err);
        match failed {
            Some(Err(f)) => Err(f),
            _ => Ok(out),
        }
    }

    /// Rows read so far.
    pub(crate) fn rows_filled(&self) -> usize {
        self.rows.iter().filter(|r| r.load(Ordering::Relaxed) != EMPTY).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_that_ask_for_a_row_being_read_wait_for_it_and_see_it_whole() {
        let path = std::path::Path::new(crate::ffi::test_util::SPECTRALON);
        let tf = crate::tensor_file::TensorFile::open(path).unwrap();
        let m = tf.field("M").unwrap();
        let row_len = 1 << 12;
        let cache = RowCache::new(tf.source(), m.offset, m.len, row_len).unwrap();
        let whole = cache.read_all().unwrap();
        let rows = cache.rows.len();
        assert!(rows >= 16, "{rows} rows");
        // Eight threads, each asking for every row in the same order: most rows are asked for while
        // another thread reads them; every thread sees every row as the file holds it.
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    for r in 0..rows {
                        cache.ensure_row(r * row_len).unwrap();
                        let (start, n) = cache.extent(r);
                        // SAFETY: the row is READY: written once, never again.
                        let got = unsafe { std::slice::from_raw_parts(cache.ptr().add(start), n) };
                        assert_eq!(got, &whole[start..start + n]);
                    }
                });
            }
        });
        assert_eq!(cache.rows_filled(), rows);
    }
}
