//! A peer benchmark process (a Python reference serving `scripts/reference/*.py serve`): it prints one ready line,
//! then answers each `run N` with its own timing of the next `N` steps (so the pipe's latency is not counted), and
//! quits on `quit` or when dropped.
use anyhow::{Context, Result, bail};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

pub(crate) struct Server {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    /// Who it is, for error messages ("the dm_control benchmark process").
    name: &'static str,
}

impl Server {
    /// Starts `cmd` with piped stdin and stdout (stderr shown) and returns it with its first line.
    pub(crate) fn start(mut cmd: Command, name: &'static str) -> Result<(Self, String)> {
        let program = cmd.get_program().to_string_lossy().into_owned();
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("cannot run {program}"))?;
        let stdin = child
            .stdin
            .take()
            .with_context(|| format!("{name}'s stdin"))?;
        let stdout = BufReader::new(
            child
                .stdout
                .take()
                .with_context(|| format!("{name}'s stdout"))?,
        );
        let mut me = Self {
            child,
            stdin,
            stdout,
            name,
        };
        let ready = me.read_line()?;
        Ok((me, ready))
    }

    fn read_line(&mut self) -> Result<String> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("{} exited early (see its error above)", self.name);
        }
        Ok(line.trim().to_string())
    }

    /// The next `n` steps; the peer's own timing of them, in seconds.
    pub(crate) fn run(&mut self, n: usize) -> Result<f64> {
        writeln!(self.stdin, "run {n}")?;
        self.stdin.flush()?;
        let line = self.read_line()?;
        line.parse()
            .with_context(|| format!("{} replied `{line}`", self.name))
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.stdin.flush();
        let _ = self.child.wait();
    }
}
