//! Child `bsp` processes for experiments: at most `parallel` at a time, each writing its own log, with one
//! progress bar over all of them.
use anyhow::{Result, bail};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

pub struct Job {
    pub label: String,
    /// The run directory (passed to `progress`).
    pub dir: PathBuf,
    pub log: PathBuf,
    /// Arguments to this executable.
    pub args: Vec<String>,
    /// Progress units the job is worth when finished.
    pub total: u64,
}

/// The arguments that continue the unfinished `bsp <kind>` run in `dir` (`kind`: train or finetune): a resume
/// when it has a checkpoint, else `fresh` (which starts it again in place: the command itself refuses a directory
/// holding another configuration). A directory that bsp did not make is refused, never deleted.
pub fn continue_args(dir: &Path, kind: &str, fresh: Vec<String>) -> Result<Vec<String>> {
    if bsp_core::rundir::is_empty_dir(dir)? {
        return Ok(fresh);
    }
    match bsp_core::rundir::marker(dir)? {
        None => bail!(
            "{} exists but is not a bsp run directory (no {}); bsp will not write into or delete it: move it \
             away",
            dir.display(),
            bsp_core::rundir::MARKER
        ),
        Some(m) if m.kind != kind => bail!(
            "{} holds a `bsp {}` run, not a `bsp {kind}` one: move it away",
            dir.display(),
            m.kind
        ),
        Some(_) => {}
    }
    if bsp_agents::run::latest_checkpoint(dir)?.is_some() {
        Ok(vec![
            kind.to_string(),
            "--resume".into(),
            dir.display().to_string(),
            "--log".into(),
        ])
    } else {
        Ok(fresh)
    }
}

/// Runs `jobs`, `parallel` at a time; `progress(dir)` reads how far a running job is. Fails on the first job that
/// fails, naming its log.
pub fn run_jobs(
    prefix: &str,
    unit: &str,
    jobs: Vec<Job>,
    parallel: usize,
    progress: impl Fn(&Path) -> u64,
) -> Result<()> {
    let exe = std::env::current_exe()?;
    let total: u64 = jobs.iter().map(|j| j.total).sum();
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{prefix}} {{bar:30}} {{pos}}/{{len}} {unit} (eta {{eta}}) {{msg}}"
        ))
        .expect("valid template"),
    );
    bar.set_prefix(prefix.to_string());
    let mut running: Vec<(Job, Child)> = Vec::new();
    let mut done = 0u64;
    let mut queue = jobs.into_iter();
    loop {
        while running.len() < parallel.max(1) {
            let Some(job) = queue.next() else { break };
            std::fs::create_dir_all(job.dir.parent().unwrap_or(Path::new(".")))?;
            // Appended to: a resumed seed's log keeps what its earlier sittings wrote.
            let log = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&job.log)?;
            let child = Command::new(&exe)
                .args(&job.args)
                .stdout(log.try_clone()?)
                .stderr(log)
                .stdin(Stdio::null())
                .spawn()?;
            if bar.is_hidden() {
                println!("{}: started (log {})", job.label, job.log.display());
            }
            running.push((job, child));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_secs(2));
        if bsp_core::rundir::stop_requested() {
            // Passed on to every running seed (a terminal's Ctrl-C reaches them already; a SIGTERM sent to this
            // process alone does not): each writes a checkpoint and stops, and the same command resumes them.
            for (_, child) in &running {
                let _ = Command::new("kill")
                    .args(["-TERM", &child.id().to_string()])
                    .status();
            }
            for (_, mut child) in running {
                let _ = child.wait();
            }
            bar.finish_and_clear();
            bail!(
                "stopped by a signal; the running seeds checkpointed: run the same command again to resume them"
            );
        }
        let mut still = Vec::new();
        for (job, mut child) in running {
            match child.try_wait()? {
                Some(status) if !status.success() => {
                    bail!("{} failed ({status}); see {}", job.label, job.log.display())
                }
                Some(_) => {
                    done += job.total;
                    // Shown even where the bar is not (output not a terminal).
                    if bar.is_hidden() {
                        println!("{}: finished", job.label);
                    } else {
                        bar.println(format!("{}: finished", job.label));
                    }
                }
                None => still.push((job, child)),
            }
        }
        running = still;
        let live: u64 = running
            .iter()
            .map(|(j, _)| progress(&j.dir).min(j.total))
            .sum();
        bar.set_position((done + live).min(total));
        bar.set_message(format!("{} running", running.len()));
    }
    bar.finish_and_clear();
    Ok(())
}
