//! Result codes, failure messages and the panic boundary shared by every
//! entry point.

use crate::error::{Error, ErrorKind};
use std::cell::RefCell;
use std::ffi::c_char;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// The result of every fallible call. On anything but `Ok`,
/// `pbrdf_last_error` gives the message on the same thread.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PbrdfResult {
    /// Success.
    Ok = 0,
    /// A required pointer argument was null.
    NullArgument = 1,
    /// The file could not be opened or read.
    Io = 2,
    /// The file is not a well-formed TensorFile.
    Format = 3,
    /// The file is not a valid pBRDF table (or a lookup reached an invalid entry).
    InvalidTable = 4,
    /// An option or argument has an invalid value.
    InvalidArgument = 5,
    /// An internal error (a bug): the call had no effect.
    Panic = 6,
    /// The table's file was truncated or rewritten since it was loaded: the
    /// data a query needed can no longer be read as loaded. Load it again.
    FileChanged = 7,
}

const DESCRIPTIONS: [&str; 8] = [
    "ok\0",
    "a required pointer argument was null\0",
    "the file could not be opened or read\0",
    "the file is not a well-formed TensorFile\0",
    "the file is not a valid pBRDF table\0",
    "an option or argument has an invalid value\0",
    "internal error (a bug in pbrdf)\0",
    "the table's file changed on disk since it was loaded\0",
];

/// A failed call: its code and message.
#[derive(Debug)]
pub(crate) struct Fail {
    pub code: PbrdfResult,
    pub message: String,
}

impl Fail {
    pub fn null(call: &str) -> Fail {
        Fail { code: PbrdfResult::NullArgument, message: format!("{call}: a required pointer argument is null") }
    }
    pub fn argument(message: impl Into<String>) -> Fail {
        Fail { code: PbrdfResult::InvalidArgument, message: message.into() }
    }
}

/// The result code of an error kind.
pub(crate) fn code_of(kind: &ErrorKind) -> PbrdfResult {
    match kind {
        ErrorKind::Io => PbrdfResult::Io,
        ErrorKind::Format => PbrdfResult::Format,
        ErrorKind::Table => PbrdfResult::InvalidTable,
        ErrorKind::Argument => PbrdfResult::InvalidArgument,
        ErrorKind::Changed => PbrdfResult::FileChanged,
    }
}

impl From<Error> for Fail {
    fn from(e: Error) -> Fail {
        Fail { code: code_of(&e.kind), message: e.to_string() }
    }
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

fn set_last_error(message: String) {
    LAST_ERROR.with(|m| *m.borrow_mut() = message);
}

/// The panic boundary of every entry point: runs `f`, or returns
/// `on_panic` (recording the panic as the thread's last error) if it panics.
pub(crate) fn boundary<T>(call: &str, on_panic: T, f: impl FnOnce() -> T) -> T {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let what = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned());
        set_last_error(format!("internal error (panic) in {call}: {}", what.unwrap_or_default()));
        on_panic
    })
}

/// A fallible entry point: `Ok`, or the failure's code with its message
/// recorded for `pbrdf_last_error`.
pub(crate) fn guard(call: &str, f: impl FnOnce() -> Result<(), Fail>) -> PbrdfResult {
    match boundary(call, Err(None), || f().map_err(Some)) {
        Ok(()) => PbrdfResult::Ok,
        Err(Some(fail)) => {
            set_last_error(fail.message);
            fail.code
        }
        Err(None) => PbrdfResult::Panic,
    }
}

/// Copies `msg` into a caller buffer, always NUL-terminated and truncated to
/// fit at a character boundary (the copy stays valid UTF-8).
///
/// # Safety
/// `buf` must hold `len` bytes (or be null).
pub(crate) unsafe fn write_message(msg: &str, buf: *mut c_char, len: usize) {
    if buf.is_null() || len == 0 {
        return;
    }
    let bytes = msg.as_bytes();
    let mut n = bytes.len().min(len - 1);
    while !msg.is_char_boundary(n) {
        n -= 1;
    }
    std::ptr::copy_nonoverlapping(bytes.as_ptr(), buf as *mut u8, n);
    *buf.add(n) = 0;
}

/// Drops a handle made by `Box::into_raw` (null is ignored), never unwinding.
pub(crate) unsafe fn free_handle<T>(call: &str, handle: *mut T) {
    if !handle.is_null() {
        boundary(call, (), || drop(Box::from_raw(handle)));
    }
}

/// Copies the message of the calling thread's last failed call (naming the
/// file and the problem) into `message` (`message_len` bytes, always
/// NUL-terminated, truncated to fit; may be null). Returns the message's
/// full length in bytes (0: no call on this thread has failed).
///
/// # Safety
/// `message` must hold `message_len` bytes, or be null.
#[no_mangle]
pub unsafe extern "C" fn pbrdf_last_error(message: *mut c_char, message_len: usize) -> usize {
    boundary("pbrdf_last_error", 0, || {
        LAST_ERROR.with(|m| {
            let m = m.borrow();
            write_message(&m, message, message_len);
            m.len()
        })
    })
}

/// A short static description of a `PbrdfResult` value (passed as u32 so
/// that any value is safe); "unknown result code" for others.
#[no_mangle]
pub extern "C" fn pbrdf_result_description(result: u32) -> *const c_char {
    DESCRIPTIONS.get(result as usize).copied().unwrap_or("unknown result code\0").as_ptr() as *const c_char
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::CStr;

    #[test]
    fn every_code_has_a_description() {
        for r in 0..8u32 {
            let d = unsafe { CStr::from_ptr(pbrdf_result_description(r)) }.to_str().unwrap();
            assert!(!d.is_empty() && !d.contains("unknown"), "{r}: {d}");
        }
        assert_eq!(PbrdfResult::FileChanged as usize, DESCRIPTIONS.len() - 1);
        assert!(unsafe { CStr::from_ptr(pbrdf_result_description(99)) }.to_str().unwrap().contains("unknown"));
    }

    #[test]
    fn a_panic_becomes_a_code_and_a_message() {
        let r = guard("pbrdf_test", || panic!("boom"));
        assert_eq!(r, PbrdfResult::Panic);
        let m = crate::ffi::test_util::last_error();
        assert!(m.contains("pbrdf_test") && m.contains("boom"), "{m}");
        assert_eq!(guard("pbrdf_test", || Err(Fail::argument("bad k"))), PbrdfResult::InvalidArgument);
        assert_eq!(crate::ffi::test_util::last_error(), "bad k");
        // A long message is truncated to the buffer, NUL-terminated, and its full length returned.
        let mut small = [1 as c_char; 4];
        assert_eq!(unsafe { pbrdf_last_error(small.as_mut_ptr(), small.len()) }, 5);
        assert_eq!(unsafe { CStr::from_ptr(small.as_ptr()) }.to_str().unwrap(), "bad");
        // Truncation never splits a character: "θd" is 3 bytes, θ two of them.
        guard("pbrdf_test", || Err(Fail::argument("θd")));
        for (len, expect) in [(2, ""), (3, "θ"), (4, "θd")] {
            let mut buf = [1 as c_char; 4];
            unsafe { pbrdf_last_error(buf.as_mut_ptr(), len) };
            assert_eq!(unsafe { CStr::from_ptr(buf.as_ptr()) }.to_str().unwrap(), expect, "{len}");
        }
    }
}
