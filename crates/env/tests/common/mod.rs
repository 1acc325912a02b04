//! What the reference-data tests share.
use std::path::PathBuf;

/// The reference data's directory: the environment variable `var`, else `default` (the build's); it must hold
/// `stamp.txt`, else the test stops naming the `what` data that is missing and `how` to make it.
pub fn reference_dir(var: &str, default: &str, what: &str, how: &str) -> PathBuf {
    let dir = std::env::var_os(var)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(default));
    assert!(
        dir.join("stamp.txt").is_file(),
        "no {what} reference data in {}: run `bash scripts/test.sh` (it makes the venv and the data), or `{how}`",
        dir.display()
    );
    dir
}

/// The largest absolute difference of two equally long vectors (`what` names them if they are not).
pub fn max_diff(a: &[f64], b: &[f64], what: &str) -> f64 {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
