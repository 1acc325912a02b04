//! Where the repository's own files are, for the commands that read them: the reference scripts, the published
//! anchors, the presets and the venvs that `scripts/setup.py` and `scripts/sb3/setup_venv.sh` make.
use std::path::{Path, PathBuf};

/// The repository root (two levels above this crate).
pub fn repo_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// The SB3 venv's Python (`scripts/sb3/setup_venv.sh` makes it), or `given` where a command names one, or
/// `$BSP_SB3_PYTHON` where it is set (a venv elsewhere).
pub fn sb3_python(given: Option<&Path>) -> PathBuf {
    given
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("BSP_SB3_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| repo_root().join(".cache/sb3-venv/bin/python"))
}
