//! This crate has no Rust code: its build script compiles the C example plugins
//! (`examples/c/*.c`) against `sdk/include/reverie.h` into `target/<profile>/`, each with its
//! manifest, so that `cargo build` makes them visible to `reverie plugins list`.
