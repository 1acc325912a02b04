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
    write_checksums(&tmp)?;
    remove(&dest)?;
    std::fs::rename(&tmp, &dest).map_err(|e| file_err(&dest, e))?;
    let all = checkpoints(ckpts, prefix)?;
    for old in &all[..all.len().saturating_sub(keep.max(1))] {
        remove(old)?;
    }
    Ok(())
}

/// The checksum manifest of every checkpoint [`write_checkpoint`] writes: each file's size and CRC-32, computed
/// from the bytes on disk once the checkpoint is complete, so that damage afterwards (a flipped block, a cut file)
/// is told apart from a diverged run's weights and a resume can fall back to an older kept checkpoint.
pub const CHECKSUMS: &str = "checksums.json";

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Checksums {
    format: u32,
    files: Vec<FileSum>,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSum {
    /// Relative to the checkpoint directory, `/`-separated.
    path: String,
    bytes: u64,
    crc32: String,
}

/// CRC-32 (IEEE 802.3, the zlib/PNG polynomial), table-driven.
pub fn crc32(bytes: &[u8]) -> u32 {
    static TABLE: OnceLock<[u32; 256]> = OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    !bytes.iter().fold(!0u32, |c, &b| {
        table[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8)
    })
}

/// Every file under `dir` (recursively, the manifest aside) as (relative `/`-separated name, path), sorted.
fn files_under(dir: &Path) -> Result<Vec<(String, PathBuf)>, CoreError> {
    let mut out = Vec::new();
    let mut stack = vec![(String::new(), dir.to_path_buf())];
    while let Some((rel, d)) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(|e| file_err(&d, e))? {
            let e = e.map_err(|e| file_err(&d, e))?;
            let name = e.file_name().to_string_lossy().into_owned();
            let r = if rel.is_empty() {
                name
            } else {
                format!("{rel}/{name}")
            };
            let path = e.path();
            if path.is_dir() {
                stack.push((r, path));
            } else if r != CHECKSUMS {
                out.push((r, path));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Writes `dir`'s checksum manifest ([`CHECKSUMS`]) over the files it holds now.
pub fn write_checksums(dir: &Path) -> Result<(), CoreError> {
    let mut files = Vec::new();
    for (rel, path) in files_under(dir)? {
        let bytes = std::fs::read(&path).map_err(|e| file_err(&path, e))?;
        files.push(FileSum {
            path: rel,
            bytes: bytes.len() as u64,
            crc32: format!("{:08x}", crc32(&bytes)),
        });
    }
    let m = dir.join(CHECKSUMS);
    let text = serde_json::to_string_pretty(&Checksums { format: 1, files }).expect("serialises");
    write_atomic(&m, format!("{text}\n").as_bytes()).map_err(|e| file_err(&m, e))
}

/// What [`verify_checksums`] found.
#[derive(Debug, PartialEq)]
pub enum Integrity {
    /// Every listed file is there with its size and CRC-32.
    Intact,
    /// No manifest: a checkpoint written before checksums existed, taken as it is.
    Unlisted,
    /// The first damaged file and how.
    Damaged { file: PathBuf, reason: String },
}

/// Checks checkpoint `dir` against its manifest.
pub fn verify_checksums(dir: &Path) -> Integrity {
    let m = dir.join(CHECKSUMS);
    let text = match std::fs::read_to_string(&m) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Integrity::Unlisted,
        Err(e) => {
            return Integrity::Damaged {
                file: m,
                reason: format!("cannot read the checksum manifest: {e}"),
            };
        }
    };
    let sums: Checksums = match serde_json::from_str(&text) {
        Ok(s) => s,
        Err(e) => {
            return Integrity::Damaged {
                file: m,
                reason: format!("the checksum manifest is corrupt ({e})"),
            };
        }
    };
    for f in &sums.files {
        let path = f.path.split('/').fold(dir.to_path_buf(), |p, c| p.join(c));
        let damaged = |reason: String| Integrity::Damaged {
            file: path.clone(),
            reason,
        };
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => return damaged(format!("cannot read it ({e})")),
        };
        if bytes.len() as u64 != f.bytes {
            return damaged(format!(
                "holds {} bytes where the checkpoint wrote {} (cut off or overwritten)",
                bytes.len(),
                f.bytes
            ));
        }
        let crc = format!("{:08x}", crc32(&bytes));
        if crc != f.crc32 {
            return damaged(format!(
                "its CRC-32 is {crc} where the checkpoint wrote {} (the file was damaged on disk after it was \
                 written)",
                f.crc32
            ));
        }
    }
    Integrity::Intact
}

/// The newest checkpoint `prefix*` in `ckpts` whose files match their checksums, and a warning naming each newer
/// one passed over as damaged. `Ok((None, _))` when there is none at all; an error when every kept one is damaged.
pub fn newest_intact(
    ckpts: &Path,
    prefix: &str,
) -> Result<(Option<PathBuf>, Vec<String>), CoreError> {
    let mut warnings = Vec::new();
    let all = checkpoints(ckpts, prefix)?;
    for c in all.iter().rev() {
        match verify_checksums(c) {
            Integrity::Intact | Integrity::Unlisted => {
                if !warnings.is_empty() {
                    warnings.push(format!(
                        "resuming from the older kept checkpoint {} instead",
                        c.display()
                    ));
                }
                return Ok((Some(c.clone()), warnings));
            }
            Integrity::Damaged { file, reason } => warnings.push(format!(
                "checkpoint {} is damaged: {}: {reason}",
                c.display(),
                file.display()
            )),
        }
    }
    if all.is_empty() {
        return Ok((None, warnings));
    }
    Err(file_err(
        ckpts,
        format!(
            "every kept checkpoint is damaged, so the run cannot resume ({}); start it again in a new --out",
            warnings.join("; ")
        ),
    ))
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

    #[test]
    fn crc32_is_the_ieee_checksum() {
        // The standard check value of CRC-32/IEEE.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    /// Issue 41 item 7: damage is told from a good checkpoint, named, and the older kept one is chosen.
    #[test]
    fn a_damaged_checkpoint_is_named_and_the_older_one_chosen() {
        let d = tmp("sums");
        let write = |name: &str, body: &[u8]| {
            write_checkpoint::<CoreError>(&d, name, "step-", 2, |t| {
                std::fs::create_dir_all(t.join("buffer")).unwrap();
                std::fs::write(t.join("model.safetensors"), body).unwrap();
                std::fs::write(t.join("buffer/episodes.bin"), b"episodes").unwrap();
                Ok(())
            })
            .unwrap()
        };
        write("step-0001", &[7u8; 4096]);
        write("step-0002", &[9u8; 4096]);
        let (old, new) = (d.join("step-0001"), d.join("step-0002"));
        assert_eq!(verify_checksums(&new), Integrity::Intact);
        assert_eq!(
            newest_intact(&d, "step-").unwrap(),
            (Some(new.clone()), vec![])
        );
        // A flipped block in the newest weights.
        let mut bytes = std::fs::read(new.join("model.safetensors")).unwrap();
        bytes[1024..1088].fill(0xFF);
        std::fs::write(new.join("model.safetensors"), &bytes).unwrap();
        match verify_checksums(&new) {
            Integrity::Damaged { file, reason } => {
                assert_eq!(file, new.join("model.safetensors"));
                assert!(reason.contains("CRC-32"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
        let (chosen, warnings) = newest_intact(&d, "step-").unwrap();
        assert_eq!(chosen, Some(old.clone()));
        assert!(warnings[0].contains("model.safetensors") && warnings[0].contains("damaged"));
        assert!(warnings[1].contains("older kept checkpoint"));
        // A cut file in a subdirectory of the older one: no intact checkpoint is left.
        std::fs::write(old.join("buffer/episodes.bin"), b"epi").unwrap();
        let err = newest_intact(&d, "step-").unwrap_err().to_string();
        assert!(
            err.contains("every kept checkpoint is damaged") && err.contains("episodes.bin"),
            "{err}"
        );
        // A checkpoint written before checksums existed is taken as it is.
        std::fs::remove_file(old.join(CHECKSUMS)).unwrap();
        assert_eq!(verify_checksums(&old), Integrity::Unlisted);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
