//! Child `bsp` processes for experiments: at most `parallel` at a time, each writing its own log, with one
//! progress bar over all of them.
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

pub struct Job {
    pub label: String,
    /// The run directory (passed to `progress`).
    pub dir: PathBuf,
    pub log: PathBuf,
    /// The program to run (None: this `bsp` executable) and its arguments.
    pub program: Option<PathBuf>,
    pub args: Vec<String>,
    /// Progress units the job is worth when finished.
    pub total: u64,
}

/// Fails unless the run in `dir` recorded the configuration `want` (its config.toml, read by `parse`), naming it.
/// An unreadable or unparsable file is an error that says so, not a configuration that differs.
pub fn check_recorded<T: PartialEq, E: std::fmt::Display>(
    dir: &Path,
    want: &T,
    parse: impl Fn(&str) -> Result<T, E>,
) -> Result<()> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}; repair it or move the run directory away",
            path.display()
        )
    })?;
    let got = parse(&text).map_err(|e| {
        anyhow::anyhow!(
            "{} is not a configuration this version reads ({e}); move the run directory away",
            path.display()
        )
    })?;
    if &got != want {
        bail!(
            "{} was run with another configuration than this experiment's (--steps, --pretrain-steps, --set, \
             --sac-set, --pretrain-set and the other options); move it away or pass the same options",
            dir.display()
        );
    }
    Ok(())
}

/// The arguments that (continue to) make the `bsp train` / `bsp finetune` run in `dir` from `fresh` (this
/// experiment's arguments for it, `fresh[0]` the command), or None when a finished run with configuration `want`
/// is there. A run of another configuration is refused; an unfinished one resumes from its checkpoint (or, without
/// one, `fresh` starts it again in place); a directory that bsp did not make is refused, never deleted. `parse`
/// reads a recorded configuration of `want`'s type.
pub fn run_args_of<T: PartialEq, E: std::fmt::Display>(
    dir: &Path,
    want: &T,
    parse: impl Fn(&str) -> Result<T, E>,
    label: &str,
    fresh: Vec<String>,
) -> Result<Option<Vec<String>>> {
    if dir.join("config.toml").exists() {
        check_recorded(dir, want, parse)?;
    }
    if dir.join("final_eval.json").exists() {
        println!("{label}: done earlier, kept ({})", dir.display());
        return Ok(None);
    }
    let kind = fresh[0].clone();
    bsp_core::rundir::check_ours(dir, &kind)?;
    if bsp_agents::run::latest_checkpoint(dir)?.is_some() {
        println!("{label}: unfinished, resuming from its checkpoint");
        Ok(Some(vec![
            kind,
            "--resume".into(),
            dir.display().to_string(),
            "--log".into(),
        ]))
    } else {
        Ok(Some(fresh))
    }
}

/// Starts a seed in a process group of its own, so that a stop sent to the experiment's group (a terminal's
/// Ctrl-C, `kill -- -PGID`) reaches the runner alone, which passes one SIGTERM on: a seed that got two would exit at
/// the second, in the middle of writing its stop checkpoint (bsp's handler exits at once on a repeated signal).
/// The seed is sent SIGTERM when the runner dies (SIGKILL included), so none outlives it.
fn own_group_stopped_with_runner(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    command.process_group(0);
    let runner = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs in the child between fork and exec and calls only prctl(2) and getppid(2), which
    // are async-signal-safe.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // A runner that died before the prctl would never send the signal: start nothing then.
            if libc::getppid() != runner {
                return Err(std::io::Error::other("the experiment runner is gone"));
            }
            Ok(())
        });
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
                .open(&job.log)
                .with_context(|| format!("cannot open {}", job.log.display()))?;
            let program = job.program.as_ref().unwrap_or(&exe);
            let mut command = Command::new(program);
            command
                .args(&job.args)
                .stdout(log.try_clone()?)
                .stderr(log)
                .stdin(Stdio::null());
            own_group_stopped_with_runner(&mut command);
            let child = command
                .spawn()
                .with_context(|| {
                    format!(
                        "{}: cannot start {} (a binary rebuilt or moved while the experiment ran is gone from \
                         there: run the same command again, finished runs are kept)",
                        job.label,
                        program.display()
                    )
                })?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A program that is not there (a binary rebuilt under a running experiment) is an error naming the job and
    /// the program, not a bare "No such file or directory".
    #[test]
    fn a_missing_program_is_named() {
        let tmp = std::env::temp_dir().join(format!("bsp-jobs-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        let job = Job {
            label: "walker-stand ppo-random seed 1".into(),
            dir: tmp.join("run"),
            log: tmp.join("run.log"),
            program: Some(tmp.join("gone/bsp")),
            args: vec![],
            total: 1,
        };
        let err = format!(
            "{:#}",
            run_jobs("test", "steps", vec![job], 1, |_| 0).unwrap_err()
        );
        assert!(
            err.contains("walker-stand ppo-random seed 1: cannot start")
                && err.contains("gone/bsp"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&tmp);
    }
}
