//! `include/reverie.h` must be exactly what cbindgen makes of `src/abi.rs`.
//! Regenerate with `REVERIE_BLESS=1 cargo test -p reverie-sdk --test header`.

use std::path::Path;

#[test]
fn committed_header_is_current() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config =
        cbindgen::Config::from_file(root.join("cbindgen.toml")).expect("sdk/cbindgen.toml parses");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/abi.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("header is UTF-8");
    let path = root.join("include/reverie.h");
    if std::env::var_os("REVERIE_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/reverie.h");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "sdk/include/reverie.h is stale: run `REVERIE_BLESS=1 cargo test -p reverie-sdk --test header` and commit it"
    );
}
