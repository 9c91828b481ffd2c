//! `sdk/include/reverie_agent.h` must be exactly what cbindgen makes of `src/lib.rs`.
//! Regenerate with `REVERIE_BLESS=1 cargo test -p reverie-capi --test header`.

use std::path::Path;

#[test]
fn committed_header_is_current() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(root.join("cbindgen.toml"))
        .expect("runtime/capi/cbindgen.toml parses");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/lib.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("header is UTF-8");
    let path = root.join("../../sdk/include/reverie_agent.h");
    if std::env::var_os("REVERIE_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write sdk/include/reverie_agent.h");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "sdk/include/reverie_agent.h is stale: run `REVERIE_BLESS=1 cargo test -p reverie-capi --test header` and commit it"
    );
}
