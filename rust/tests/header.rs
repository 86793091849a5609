//! The checked-in C header is exactly what cbindgen generates from the
//! source: a stale header fails CI. Regenerate with
//! `PBRDF_REGENERATE_HEADER=1 cargo test --release --test header` (or the
//! cbindgen command line: `cbindgen --config cbindgen.toml --crate pbrdf
//! --output include/pbrdf.h`).

use std::path::Path;

#[test]
fn header_is_current() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let config = cbindgen::Config::from_file(root.join("cbindgen.toml")).unwrap();
    let mut generated = Vec::new();
    cbindgen::Builder::new().with_crate(root.join("rust")).with_config(config).generate().expect("cbindgen failed").write(&mut generated);
    if std::env::var_os("PBRDF_REGENERATE_HEADER").is_some() {
        std::fs::write(root.join("include/pbrdf.h"), &generated).unwrap();
    }
    let checked_in = std::fs::read(root.join("include/pbrdf.h")).unwrap();
    assert!(
        generated == checked_in,
        "include/pbrdf.h is stale: regenerate it with PBRDF_REGENERATE_HEADER=1 cargo test --release --test header"
    );
}
