//! Run directories that bsp owns: a marker file says bsp made the directory (and for which command), a lock keeps a
//! second process out while one works in it, and a process-wide stop flag lets SIGINT/SIGTERM end a run at its next
//! checkpoint instead of mid-write.
//!
//! Nothing in bsp deletes or reuses a directory without its marker: a directory of the user's is refused by name.
use crate::error::CoreError;
use crate::fs::write_atomic;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// The marker file of a bsp run directory.
pub const MARKER: &str = "bsp-run.json";
const LOCK: &str = ".lock";

/// What the marker says.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Marker {
    /// The command that owns the directory: `train`, `finetune`, `pretrain`, `dpt-train`, `experiment`, ...
    pub kind: String,
    /// The bsp version that created it.
    pub bsp_version: String,
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> CoreError {
    CoreError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// The marker of `dir`, `None` when it has none (not a bsp run directory, or not one yet).
pub fn marker(dir: &Path) -> Result<Option<Marker>, CoreError> {
    let p = dir.join(MARKER);
    match std::fs::read_to_string(&p) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| {
            file_err(
                &p,
                format!("not a bsp run marker ({e}); this directory was not made by bsp"),
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(file_err(&p, e)),
    }
}

/// Whether `dir` is missing or holds nothing.
pub fn is_empty_dir(dir: &Path) -> Result<bool, CoreError> {
    match std::fs::read_dir(dir) {
        Ok(mut it) => Ok(it.next().is_none()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(file_err(dir, e)),
    }
}

/// An exclusive hold on a run directory for as long as the value lives (an OS file lock, released when the process
/// dies, so a killed run never leaves a stale lock).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    pub dir: PathBuf,
}

impl RunLock {
    /// Locks `dir` (which must exist), failing by name when another process holds it.
    pub fn acquire(dir: &Path) -> Result<Self, CoreError> {
        let p = dir.join(LOCK);
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&p)
            .map_err(|e| file_err(&p, e))?;
        match file.try_lock() {
            Ok(()) => Ok(Self {
                _file: file,
                dir: dir.to_path_buf(),
            }),
            Err(std::fs::TryLockError::WouldBlock) => Err(file_err(
                dir,
                "another bsp process is using this run directory; wait for it to end or choose another one",
            )),
            Err(std::fs::TryLockError::Error(e)) => Err(file_err(&p, e)),
        }
    }
}

/// Whether `dir` may become (or already is) a run directory of `kind`: missing, empty, or marked as `kind`. A
/// directory of the user's (no marker, not empty) or of another command is refused by name. Writes nothing.
pub fn check_ours(dir: &Path, kind: &str) -> Result<(), CoreError> {
    match marker(dir)? {
        Some(m) if m.kind == kind => Ok(()),
        Some(m) => Err(file_err(
            dir,
            format!(
                "holds a `bsp {}` run, not a `bsp {kind}` one; choose another directory",
                m.kind
            ),
        )),
        None if !is_empty_dir(dir)? => Err(file_err(
            dir,
            format!(
                "exists and is not a bsp run directory (no {MARKER}); bsp will not write into or delete it: \
                 choose another directory"
            ),
        )),
        None => Ok(()),
    }
}

/// Whether `dir` holds anything besides bsp's marker and lock.
pub fn holds_files(dir: &Path) -> Result<bool, CoreError> {
    Ok(!own_entries(dir)?.is_empty())
}

/// The entries of `dir` other than the marker and the lock.
fn own_entries(dir: &Path) -> Result<Vec<std::fs::DirEntry>, CoreError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| file_err(dir, e))? {
        let entry = entry.map_err(|e| file_err(dir, e))?;
        let name = entry.file_name();
        if name != MARKER && name != LOCK {
            out.push(entry);
        }
    }
    Ok(out)
}

/// Makes `dir` a run directory of `kind` and locks it: a missing or empty directory gets the marker; one that
/// already has a marker of the same kind is reused; anything else is refused ([`check_ours`]) and left as it is.
pub fn claim(dir: &Path, kind: &str) -> Result<RunLock, CoreError> {
    check_ours(dir, kind)?;
    if marker(dir)?.is_none() {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        let m = Marker {
            kind: kind.into(),
            bsp_version: env!("CARGO_PKG_VERSION").into(),
        };
        let p = dir.join(MARKER);
        write_atomic(
            &p,
            serde_json::to_string_pretty(&m)
                .expect("serialises")
                .as_bytes(),
        )
        .map_err(|e| file_err(&p, e))?;
    }
    RunLock::acquire(dir)
}

/// Empties a run directory of `kind` that `lock` holds, keeping the marker and the lock (for `--force` and for
/// retrying a run that failed before its first checkpoint). Refuses a directory without the marker.
pub fn clear(lock: &RunLock, kind: &str) -> Result<(), CoreError> {
    let dir = &lock.dir;
    match marker(dir)? {
        Some(m) if m.kind == kind => {}
        _ => {
            return Err(file_err(
                dir,
                format!("is not a `bsp {kind}` run directory; not clearing it"),
            ));
        }
    }
    for entry in own_entries(dir)? {
        let p = entry.path();
        let r = if entry.file_type().map_err(|e| file_err(&p, e))?.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        r.map_err(|e| file_err(&p, e))?;
    }
    Ok(())
}

/// The checkpoints `prefix*` in `ckpts`, oldest first (names sort by their zero-padded counters; the partial ones
/// being written are `.partial-*` and not listed).
pub fn checkpoints(ckpts: &Path, prefix: &str) -> Result<Vec<PathBuf>, CoreError> {
    let mut found: Vec<PathBuf> = match std::fs::read_dir(ckpts) {
        Ok(it) => it
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(prefix))
            })
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(file_err(ckpts, e)),
    };
    found.sort();
    Ok(found)
}

/// Writes the checkpoint `ckpts/name` with `write` (into `ckpts/.partial-name`, renamed into place when complete,
/// so a kill mid-write leaves the older ones intact), then keeps only the newest `keep` of those named
/// `prefix*`.
pub fn write_checkpoint<E: From<CoreError>>(
    ckpts: &Path,
    name: &str,
    prefix: &str,
    keep: usize,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = ckpts.join(format!(".partial-{name}"));
    let dest = ckpts.join(name);
    let remove = |d: &Path| -> Result<(), CoreError> {
        if d.exists() {
            std::fs::remove_dir_all(d).map_err(|e| file_err(d, e))?;
        }
        Ok(())
    };
    remove(&tmp)?;
    write(&tmp)?;
    remove(&dest)?;
    std::fs::rename(&tmp, &dest).map_err(|e| file_err(&dest, e))?;
    let all = checkpoints(ckpts, prefix)?;
    for old in &all[..all.len().saturating_sub(keep.max(1))] {
        remove(old)?;
    }
    Ok(())
}

fn stop_flag() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// The process-wide stop flag, for a signal handler to set (`signal_hook::flag::register`).
pub fn stop_handle() -> Arc<AtomicBool> {
    stop_flag().clone()
}

/// Whether a stop was asked for (SIGINT/SIGTERM): long loops checkpoint and return [`CoreError::Stopped`]-like
/// errors at their next boundary.
pub fn stop_requested() -> bool {
    stop_flag().load(Ordering::Relaxed)
}

/// Asks every long loop of the process to stop at its next checkpoint (what the signal handler does; also tests).
pub fn request_stop() {
    stop_flag().store(true, Ordering::Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("bsp-rundir-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_directory_without_the_marker_is_refused_and_left_alone() {
        let d = tmp("user");
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        let err = claim(&d, "train").unwrap_err().to_string();
        assert!(err.contains("not a bsp run directory"), "{err}");
        assert_eq!(
            std::fs::read_to_string(d.join("notes.txt")).unwrap(),
            "mine"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_claimed_directory_is_locked_against_a_second_holder_and_kind() {
        let d = tmp("lock");
        let lock = claim(&d, "train").unwrap();
        let err = RunLock::acquire(&d).unwrap_err().to_string();
        assert!(err.contains("another bsp process"), "{err}");
        let err = claim(&d, "pretrain").unwrap_err().to_string();
        assert!(err.contains("`bsp train` run"), "{err}");
        std::fs::write(d.join("metrics.jsonl"), "x").unwrap();
        clear(&lock, "train").unwrap();
        assert!(d.join(MARKER).exists() && !d.join("metrics.jsonl").exists());
        drop(lock);
        claim(&d, "train").unwrap();
        std::fs::remove_dir_all(&d).unwrap();
    }
}
