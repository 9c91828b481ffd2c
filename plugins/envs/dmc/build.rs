//! Copies libmujoco.so.3.17.0 into OUT_DIR so that cargo puts it on the library path of
//! `cargo run`/`cargo test`/doctests (cargo only forwards link-search folders inside target/).
//! The library itself comes from `scripts/setup-mujoco.sh`; MUJOCO_DYNAMIC_LINK_DIR is set in
//! `.cargo/config.toml`. Why all three pieces are needed: MuJoCo notes §1.3 (docs/mujoco-notes.md).
use std::path::PathBuf;

fn main() {
    // plugin.toml beside the built library, so hosts list the plugin without loading it.
    reverie_sdk::build::install_manifest();
    // Also look beside the plugin itself, where a `reverie bundle` puts libmujoco (the workspace's
    // rpath, in .cargo/config.toml, points into third_party/ of the source tree).
    println!("cargo::rustc-cdylib-link-arg=-Wl,-rpath,$ORIGIN");
    const LIB: &str = "libmujoco.so.3.17.0";
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_else(|_| {
        panic!("MUJOCO_DYNAMIC_LINK_DIR is unset: it comes from .cargo/config.toml at the workspace root")
    });
    let src = PathBuf::from(&dir).join(LIB);
    println!("cargo::rerun-if-changed={}", src.display());
    if !src.is_file() {
        panic!(
            "{} not found: run scripts/setup-mujoco.sh (or scripts/setup.sh) first",
            src.display()
        );
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR")).join("mujoco-lib");
    std::fs::create_dir_all(&out).expect("create OUT_DIR/mujoco-lib");
    let dst = out.join(LIB);
    let stale = match (std::fs::metadata(&src), std::fs::metadata(&dst)) {
        (Ok(s), Ok(d)) => s.len() != d.len(),
        _ => true,
    };
    if stale {
        std::fs::copy(&src, &dst).expect("copy libmujoco into OUT_DIR");
    }
    println!("cargo::rustc-link-search=native={}", out.display());
}
