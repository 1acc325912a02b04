//! Shared build script of every crate that links MuJoCo into a binary or test: embeds the directory of the pinned
//! `libmujoco.so.3.17.0` as an rpath, so `cargo run`, `cargo test` and the built `bsp` find it without LD_LIBRARY_PATH.
use std::path::Path;

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_else(|_| {
        panic!("MUJOCO_DYNAMIC_LINK_DIR is not set: build from the repository root (its .cargo/config.toml sets it)")
    });
    let lib = Path::new(&dir).join("libmujoco.so.3.17.0");
    if !lib.exists() {
        panic!(
            "MuJoCo library {} not found: run `python3 scripts/setup.py` first (the README's commands do it)",
            lib.display()
        );
    }
    println!("cargo::rerun-if-changed={}", lib.display());
    println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
}
