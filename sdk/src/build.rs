//! Build-script helper: installs a plugin crate's manifest beside its library.
//!
//! A plugin crate keeps a `plugin.toml` next to its `Cargo.toml` and calls
//! [`install_manifest`] from `build.rs`. The manifest is copied to
//! `target/<profile>/lib<crate>.plugin.toml`, beside `lib<crate>.so`, which is where hosts look.

use std::path::PathBuf;

/// The manifest file name that sits beside the library `lib_file` (`libfoo.so` → `libfoo.plugin.toml`).
pub fn manifest_name(lib_file: &str) -> String {
    let stem = lib_file.split('.').next().unwrap_or(lib_file);
    format!("{stem}.plugin.toml")
}

/// Copies `$CARGO_MANIFEST_DIR/plugin.toml` beside the crate's cdylib. Call from `build.rs`.
///
/// # Panics
/// When run outside a build script or when `plugin.toml` is missing: a build-time error that names
/// the file.
pub fn install_manifest() {
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("run from a build script"));
    let src = dir.join("plugin.toml");
    println!("cargo::rerun-if-changed={}", src.display());
    let text = std::fs::read_to_string(&src).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; every plugin crate needs a plugin.toml manifest",
            src.display()
        )
    });
    // OUT_DIR is target/<profile>/build/<pkg>-<hash>/out: three levels below the library folder.
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("run from a build script"));
    let lib_dir = out
        .ancestors()
        .nth(3)
        .expect("OUT_DIR has the cargo layout");
    let crate_name = std::env::var("CARGO_PKG_NAME")
        .expect("run from a build script")
        .replace('-', "_");
    let dst = lib_dir.join(manifest_name(&format!("lib{crate_name}.so")));
    if std::fs::read_to_string(&dst).ok().as_deref() != Some(text.as_str()) {
        std::fs::write(&dst, text)
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", dst.display()));
    }
}
