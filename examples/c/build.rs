//! Compiles every `examples/c/<name>.c` that has a `<name>.plugin.toml` beside it into
//! `target/<profile>/libexample_<name>.so`, with its manifest, using the system C compiler
//! (`$CC`, default `cc`) against `sdk/include/reverie.h` only.

use std::path::PathBuf;
use std::process::Command;

fn main() {
    let here = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let include = here.join("../../sdk/include");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let lib_dir = out
        .ancestors()
        .nth(3)
        .expect("cargo's OUT_DIR layout")
        .to_path_buf();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    println!(
        "cargo::rerun-if-changed={}",
        include.join("reverie.h").display()
    );
    println!("cargo::rerun-if-env-changed=CC");
    for entry in std::fs::read_dir(&here).unwrap() {
        let src = entry.unwrap().path();
        let Some(stem) = src
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".c"))
        else {
            continue;
        };
        let manifest = here.join(format!("{stem}.plugin.toml"));
        if !manifest.exists() {
            continue;
        }
        println!("cargo::rerun-if-changed={}", src.display());
        println!("cargo::rerun-if-changed={}", manifest.display());
        let lib_name = format!("libexample_{stem}.so");
        let status = Command::new(&cc)
            .args([
                "-shared", "-fPIC", "-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I",
            ])
            .arg(&include)
            .arg(&src)
            .arg("-o")
            .arg(lib_dir.join(&lib_name))
            .arg("-lm")
            .status()
            .unwrap_or_else(|e| panic!("cannot run the C compiler `{cc}` (set CC): {e}"));
        assert!(status.success(), "{cc} failed on {}", src.display());
        std::fs::copy(
            &manifest,
            lib_dir.join(reverie_sdk::build::manifest_name(&lib_name)),
        )
        .unwrap();
    }
}
