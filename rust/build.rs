//! The shared library's soname, so that the Mitsuba plugin (which links it)
//! and Python (which loads it by path) share one copy of the core in a
//! process: one table cache, one thread pool.
fn main() {
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libpbrdf.so");
    }
}
