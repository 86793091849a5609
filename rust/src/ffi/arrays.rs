//! Caller arrays: lengths checked for overflow, pointers for null and
//! alignment, and outputs for overlap with each other and with the inputs
//! (an output aliasing another array would be undefined behaviour in Rust,
//! and a silently wrong answer in C). Inputs may overlap each other. A call
//! computes every count (`count`) before it takes its first array, so that
//! a count refused as too large never follows a slice made for it.

use super::result::Fail;

/// The most arrays one call takes (a batch sample: 13 inputs, 3 outputs).
const MAX_ARRAYS: usize = 24;

/// The arrays of one call, as they are taken (no allocation: scalar queries
/// take one per call).
pub(crate) struct Arrays<'c> {
    call: &'c str,
    /// Byte ranges taken so far, and whether each is an output.
    spans: [(usize, usize, bool); MAX_ARRAYS],
    taken: usize,
}

impl<'c> Arrays<'c> {
    pub fn new(call: &'c str) -> Self {
        Arrays { call, spans: [(0, 0, false); MAX_ARRAYS], taken: 0 }
    }

    /// `a · b` elements, or an error if that overflows.
    pub fn count(&self, a: usize, b: usize) -> Result<usize, Fail> {
        a.checked_mul(b).ok_or_else(|| Fail::argument(format!("{}: an array of {a} × {b} elements is too large", self.call)))
    }

    fn take<T>(&mut self, p: *const T, n: usize, output: bool) -> Result<(), Fail> {
        if p.is_null() {
            return Err(Fail::null(self.call));
        }
        let bytes = n
            .checked_mul(std::mem::size_of::<T>())
            .filter(|&b| b <= isize::MAX as usize && (p as usize).checked_add(b).is_some())
            .ok_or_else(|| Fail::argument(format!("{}: an array of {n} elements is too large", self.call)))?;
        if (p as usize) % std::mem::align_of::<T>() != 0 {
            return Err(Fail::argument(format!("{}: an array pointer is not aligned for its element type", self.call)));
        }
        let (start, end) = (p as usize, p as usize + bytes);
        if bytes > 0 && self.spans[..self.taken].iter().any(|&(s, e, out)| (out || output) && s < end && start < e) {
            return Err(Fail::argument(format!("{}: an output array overlaps another array argument", self.call)));
        }
        if bytes > 0 {
            self.spans[self.taken] = (start, end, output);
            self.taken += 1;
        }
        Ok(())
    }

    /// `n` elements read from `p`.
    ///
    /// # Safety
    /// `p` must point at `n` readable elements that stay unchanged during the call.
    pub unsafe fn input<'a, T>(&mut self, p: *const T, n: usize) -> Result<&'a [T], Fail> {
        self.take(p, n, false)?;
        Ok(if n == 0 { &[] } else { std::slice::from_raw_parts(p, n) })
    }

    /// `n` elements written to `p`.
    ///
    /// # Safety
    /// `p` must point at `n` writable elements that nothing else uses during the call.
    pub unsafe fn output<'a, T>(&mut self, p: *mut T, n: usize) -> Result<&'a mut [T], Fail> {
        self.take(p, n, true)?;
        Ok(if n == 0 { &mut [] } else { std::slice::from_raw_parts_mut(p, n) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_never_alias_and_sizes_never_overflow() {
        let mut buf = [0f32; 16];
        let p = buf.as_mut_ptr();
        unsafe {
            let mut a = Arrays::new("pbrdf_test");
            assert!(a.input(p as *const f32, 8).is_ok() && a.input(p as *const f32, 4).is_ok(), "inputs may share memory");
            let e = a.output(p.add(7), 2).err().unwrap();
            assert!(e.message.contains("pbrdf_test") && e.message.contains("overlaps"), "{}", e.message);
            assert!(a.output(p.add(8), 4).is_ok());
            assert!(a.output(p.add(11), 1).is_err() && a.input(p.add(10) as *const f32, 1).is_err());
            assert!(a.output(p.add(12), 4).is_ok() && a.output(p.add(12), 0).is_ok());
            assert!(a.count(usize::MAX / 2, 3).is_err() && a.count(64, 3).unwrap() == 192);
            assert!(a.input(p as *const f32, usize::MAX / 2).is_err());
            assert!(a.input(std::ptr::null::<f32>(), 1).is_err());
            assert!(a.input((p as *const u8).add(1) as *const f32, 1).err().unwrap().message.contains("aligned"));
        }
    }
}
