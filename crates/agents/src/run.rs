//! A training run on disk: `bsp-run.json` (the marker that bsp made it), `config.toml` (the resolved
//! configuration), `metrics.jsonl` (one line per update), `eval.csv` (one row per evaluation),
//! `checkpoints/step-NNNNNNNNNN/` (the full state every `checkpoint_every` seconds and on SIGINT/SIGTERM, the last
//! [`RunOptions::keep`] kept), `checkpoints/final/` (weights as safetensors, the observation normaliser, the
//! configuration) and `final_eval.json`.
//!
//! A step checkpoint holds the weights, the optimiser moments, the normaliser, [`PpoState`] (counters, every random
//! stream, the reward scaler, the DPT histories and both vector envs' MuJoCo states) and the loggers' byte offsets;
//! [`train`] with `resume` truncates the logs to those offsets and continues bit for bit as the uninterrupted run.
use crate::RunConfig;
use crate::checkpoint::{read_json, write_json};
use crate::error::AgentError;
use crate::eval::EvalResult;
use crate::ppo::{Ppo, PpoState, UpdateStats};
use crate::pretrained::Pretrained;
use crate::sac::{Sac, SacRunConfig, SacStats};
use crate::tdmpc2::{TdMpc2, TdRunConfig, TdStats};
use bsp_core::write_atomic;
use burn::tensor::Device;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What an agent's iteration logged, as the run loop and the command line read it.
pub trait RunStats {
    /// Environment control steps so far.
    fn step(&self) -> usize;
    /// Mean return of the episodes that ended during the iteration.
    fn episodic_return(&self) -> Option<f64>;
    fn sps(&self) -> f64;
    /// One line for `--log`.
    fn line(&self) -> String;
}

/// [`RunStats`] for an iteration's stats type with `step`, `episodic_return` and `sps` fields; `line` writes its
/// `--log` line from the stats and the return as printed (`-` when no episode ended).
macro_rules! run_stats {
    ($t:ty, $line:expr) => {
        impl RunStats for $t {
            fn step(&self) -> usize {
                self.step
            }
            fn episodic_return(&self) -> Option<f64> {
                self.episodic_return
            }
            fn sps(&self) -> f64 {
                self.sps
            }
            fn line(&self) -> String {
                let line: fn(&$t, String) -> String = $line;
                let ret = self
                    .episodic_return
                    .map_or("-".into(), |r| format!("{r:.1}"));
                line(self, ret)
            }
        }
    };
}

run_stats!(UpdateStats, |s, ret| format!(
    "update {} step {} return {ret} sps {:.0} kl {:.4} clip {:.3} ev {:.3} log_std {:.3} sat {:.3}",
    s.update,
    s.step,
    s.sps,
    s.approx_kl,
    s.clip_fraction,
    s.explained_variance,
    s.log_std_mean,
    s.action_saturation
));
run_stats!(SacStats, |s, ret| format!(
    "iteration {} step {} return {ret} sps {:.0} critic {:.4} actor {:.3} alpha {:.4} q {:.2} entropy {:.3} \
     saturation {:.3}",
    s.update,
    s.step,
    s.sps,
    s.info.critic_loss,
    s.info.actor_loss,
    s.info.alpha,
    s.info.q_mean,
    s.info.entropy,
    s.info.action_saturation
));
run_stats!(TdStats, |s, ret| format!(
    "iteration {} step {} return {ret} sps {:.1} consistency {:.4} reward {:.4} value {:.4} pi {:.3} \
     scale {:.2} plan {:.1}s update {:.1}s",
    s.update,
    s.step,
    s.sps,
    s.info.consistency_loss,
    s.info.reward_loss,
    s.info.value_loss,
    s.info.pi_loss,
    s.pi_scale,
    s.plan_seconds,
    s.update_seconds
));

/// What the run loop needs of an agent: iterations, evaluations, its state in and out of a checkpoint directory.
pub trait Agent {
    type Stats: RunStats + serde::Serialize;
    fn steps(&self) -> usize;
    fn updates(&self) -> usize;
    fn total_steps(&self) -> usize;
    /// Control steps between evaluations (0: only at the end).
    fn eval_every(&self) -> usize;
    fn eval_episodes(&self) -> usize;
    fn iterate(&mut self) -> Result<Self::Stats, AgentError>;
    /// The divergence guard after an iteration (a non-finite loss is caught inside it).
    fn check_finite(&self, stats: &Self::Stats) -> Result<(), AgentError>;
    fn evaluate(&mut self) -> Result<EvalResult, AgentError>;
    /// `checkpoints/final/`: weights, normaliser, configuration.
    fn save_final(&self, dir: &Path) -> Result<(), AgentError>;
    /// A step checkpoint's agent files.
    fn save_state(&self, dir: &Path) -> Result<(), AgentError>;
    fn load_state(&mut self, dir: &Path) -> Result<(), AgentError>;
    /// What to change when training diverged.
    fn divergence_hint(&self) -> &'static str;
}

/// The mean of `f` over `xs`, summed in order (0 for none): an iteration's mean of its updates' measures.
pub(crate) fn mean_by<T>(xs: &[T], f: impl Fn(&T) -> f64) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().map(f).sum::<f64>() / xs.len() as f64
    }
}

/// [`Agent`]'s counters, read from the agent's `steps`, the named update counter and its configuration.
macro_rules! agent_counters {
    ($updates:ident) => {
        fn steps(&self) -> usize {
            self.steps
        }
        fn updates(&self) -> usize {
            self.$updates
        }
        fn total_steps(&self) -> usize {
            self.cfg.total_steps
        }
        fn eval_every(&self) -> usize {
            self.cfg.eval.every
        }
        fn eval_episodes(&self) -> usize {
            self.cfg.eval.episodes
        }
    };
}

impl Agent for Ppo {
    type Stats = UpdateStats;
    agent_counters!(updates);
    fn iterate(&mut self) -> Result<UpdateStats, AgentError> {
        Ppo::iterate(self)
    }
    fn check_finite(&self, stats: &UpdateStats) -> Result<(), AgentError> {
        check_finite_update(self, stats)
    }
    fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        Ppo::evaluate(self)
    }
    fn save_final(&self, dir: &Path) -> Result<(), AgentError> {
        save_checkpoint(self, dir)
    }
    fn save_state(&self, tmp: &Path) -> Result<(), AgentError> {
        save_checkpoint(self, tmp)?;
        bsp_nn::optim::save_moments(
            &tmp.join("optim.safetensors"),
            &self.optimizer().export(&self.model),
        )?;
        write_json(&tmp.join(STATE), &self.state()?)
    }
    fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
        load_step(self, dir)
    }
    fn divergence_hint(&self) -> &'static str {
        "Lower ppo.lr"
    }
}

/// [`Agent`] for an off-policy agent: its own methods of the same names, its gradient steps as the updates.
macro_rules! off_policy_agent {
    ($agent:ty, $stats:ty, $hint:literal) => {
        impl Agent for $agent {
            type Stats = $stats;
            agent_counters!(gradient_steps);
            fn iterate(&mut self) -> Result<$stats, AgentError> {
                <$agent>::iterate(self)
            }
            fn check_finite(&self, _: &$stats) -> Result<(), AgentError> {
                <$agent>::check_finite(self)
            }
            fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
                <$agent>::evaluate(self)
            }
            fn save_final(&self, dir: &Path) -> Result<(), AgentError> {
                self.save_weights(dir)
            }
            fn save_state(&self, dir: &Path) -> Result<(), AgentError> {
                <$agent>::save_state(self, dir)
            }
            fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
                <$agent>::load_state(self, dir)
            }
            fn divergence_hint(&self) -> &'static str {
                $hint
            }
        }
    };
}

off_policy_agent!(Sac, SacStats, "Lower sac.critic_lr / sac.actor_lr");
off_policy_agent!(TdMpc2, TdStats, "Lower tdmpc2.lr");

/// What the caller is told as the run goes.
pub enum Event<'a> {
    /// The run starts (step 0) or resumes at this step; `note` says what was done to the directory, if anything.
    Start {
        step: usize,
        note: Option<String>,
    },
    Update(&'a dyn RunStats),
    Eval(&'a EvalResult),
    /// A checkpoint was written at this step.
    Checkpoint {
        step: usize,
    },
}

/// How [`train`] treats its directory and when it checkpoints.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The command that owns the directory (`train`, `finetune`): its marker kind.
    pub kind: &'static str,
    /// Continue the run in the directory from its newest checkpoint (a run with none starts again in place).
    pub resume: bool,
    /// Wall seconds between step checkpoints (0: after every update). A stop signal checkpoints at once.
    pub checkpoint_every: f64,
    /// Step checkpoints kept (the newest ones).
    pub keep: usize,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            kind: "train",
            resume: false,
            checkpoint_every: 300.0,
            keep: 2,
        }
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> AgentError {
    AgentError::file(path, e)
}

/// Saves the agent's weights, normaliser and configuration into `dir`, each file atomically.
pub fn save_checkpoint(ppo: &Ppo, dir: &Path) -> Result<(), AgentError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    bsp_nn::checkpoint::save_module(&ppo.model, &dir.join("model.safetensors"))
        .map_err(bsp_nn::NnError::from)?;
    ppo.normalizer.save(&dir.join("normalizer.json"))?;
    let c = dir.join("config.toml");
    write_atomic(&c, ppo.cfg.to_toml().as_bytes()).map_err(|e| io(&c, e))
}

/// The newest complete step checkpoint in `out/checkpoints` (complete ones are renamed into place last).
pub fn latest_checkpoint(out: &Path) -> Result<Option<PathBuf>, AgentError> {
    Ok(bsp_core::rundir::checkpoints(&out.join("checkpoints"), STEP)?.pop())
}

/// The name prefix of step checkpoints.
const STEP: &str = "step-";

/// The loggers' positions and the evaluation schedule at a checkpoint.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Progress {
    metrics_bytes: u64,
    eval_bytes: u64,
    next_eval: usize,
    last: EvalResult,
}

const STATE: &str = "ppo_state.json";
const PROGRESS: &str = "progress.json";

/// Writes the full state into `out/checkpoints/step-<steps>` (built beside it, renamed into place) and keeps the
/// newest `keep`.
fn save_step<A: Agent>(
    agent: &A,
    out: &Path,
    progress: &Progress,
    keep: usize,
) -> Result<(), AgentError> {
    let name = format!("{STEP}{:010}", agent.steps());
    bsp_core::rundir::write_checkpoint(&out.join("checkpoints"), &name, STEP, keep, |tmp| {
        agent.save_state(tmp)?;
        write_json(&tmp.join(PROGRESS), progress)
    })
}

/// Puts the state of checkpoint `dir` into `ppo` (built from the run's configuration).
fn load_step(ppo: &mut Ppo, dir: &Path) -> Result<(), AgentError> {
    let ds = ppo.envs_spec().obs_dim;
    let da = ppo.envs_spec().act_dim;
    let fresh = Ppo::init_model(&ppo.cfg, ds, da, &ppo.device())?;
    let model = bsp_nn::checkpoint::load_module(fresh, &dir.join("model.safetensors"))
        .map_err(bsp_nn::NnError::from)?;
    let moments = bsp_nn::optim::load_moments(&dir.join("optim.safetensors"))?;
    let normalizer = bsp_core::ObsNormalizer::load(&dir.join("normalizer.json"), ds)?;
    let state: PpoState = read_json(&dir.join(STATE))?;
    let (steps, updates) = (state.steps, state.updates);
    ppo.restore(model, moments, normalizer, steps, updates)?;
    ppo.set_state(state)
}

/// Cuts `path` back to `len` bytes (the lines past a checkpoint are from updates that will run again).
fn truncate(path: &Path, len: u64) -> Result<(), AgentError> {
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| io(path, e))?;
    let have = f.metadata().map_err(|e| io(path, e))?.len();
    if have < len {
        return Err(io(
            path,
            format!(
                "holds {have} bytes, but the checkpoint was taken at {len}: the log was cut; cannot resume"
            ),
        ));
    }
    f.set_len(len).map_err(|e| io(path, e))
}

/// The divergence guard after an update: its gradient norm, every parameter and the observations it leaves must
/// be finite (a non-finite loss is caught inside the update). Returns the stats, or which tensor went bad.
fn check_finite_update(ppo: &Ppo, stats: &UpdateStats) -> Result<(), AgentError> {
    if !stats.grad_norm.is_finite() {
        return Err(AgentError::NonFinite(format!(
            "gradient: update {} had a non-finite gradient norm ({})",
            stats.update, stats.grad_norm
        )));
    }
    let at = Path::new("model");
    let bytes = bsp_nn::checkpoint::module_bytes(&ppo.model, at).map_err(bsp_nn::NnError::from)?;
    if let Err(e) = bsp_nn::checkpoint::check_finite(&bytes, at) {
        return Err(AgentError::NonFinite(format!(
            "parameter: after update {}, {}",
            stats.update, e.reason
        )));
    }
    if let Some(i) = ppo.current_obs().iter().position(|v| !v.is_finite()) {
        let ds = ppo.envs_spec().obs_dim;
        return Err(AgentError::NonFinite(format!(
            "observation: after update {}, env {} observation component {} is non-finite",
            stats.update,
            i / ds,
            i % ds
        )));
    }
    Ok(())
}

/// Writes `out/diverged.json` (what went non-finite and where, the step, the last finite update's statistics and
/// the checkpoint to go back to) and returns the error that ends the run.
fn diverged<A: Agent>(out: &Path, ppo: &A, msg: &str, last: Option<&A::Stats>) -> AgentError {
    let checkpoint = latest_checkpoint(out).ok().flatten();
    let report = serde_json::json!({
        "what": msg,
        "step": ppo.steps(),
        "update": ppo.updates(),
        "last_finite_update": last,
        "last_checkpoint": checkpoint.as_ref().map(|c| c.display().to_string()),
    });
    let path = out.join("diverged.json");
    let written = write_atomic(
        &path,
        serde_json::to_string_pretty(&report)
            .expect("serialises")
            .as_bytes(),
    );
    let resume = match &checkpoint {
        Some(c) => format!("the last good checkpoint is {}", c.display()),
        None => "no checkpoint was written before it".into(),
    };
    AgentError::NonFinite(format!(
        "training diverged at step {}: {msg}; diagnostics in {}{}; {resume}. {}, or check the observations \
         and rewards",
        ppo.steps(),
        path.display(),
        if written.is_err() {
            " (could not be written)"
        } else {
            ""
        },
        ppo.divergence_hint(),
    ))
}

/// Trains `cfg` into `out` (see the module docs); `pretrained` is stage 2's backbone (see [`Ppo::new`]).
///
/// A new run needs `out` missing, empty or a bsp `opts.kind` directory that failed before its first checkpoint
/// with this same configuration (it is then started again in place). With `opts.resume` it continues from the
/// newest checkpoint; `cfg` must be the run's recorded configuration. SIGINT/SIGTERM (see
/// [`bsp_core::rundir::request_stop`]) write a checkpoint and end the run with [`AgentError::Stopped`].
pub fn train(
    cfg: RunConfig,
    out: &Path,
    pretrained: Option<Pretrained>,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    train_from(cfg, out, pretrained, None, opts, on_event)
}

/// [`train`] with the observation normaliser starting at `normalizer` (`finetune.normalizer` naming a pretraining
/// run; stage 2 reads it).
pub fn train_from(
    cfg: RunConfig,
    out: &Path,
    pretrained: Option<Pretrained>,
    normalizer: Option<bsp_core::ObsNormalizer>,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    let toml = cfg.to_toml();
    run(
        out,
        toml,
        opts,
        || {
            let mut ppo = Ppo::new(cfg, Device::flex().autodiff(), pretrained)?;
            if let Some(n) = normalizer {
                ppo.normalizer = start_normalizer(n, ppo.envs_spec().obs_dim)?;
            }
            Ok(ppo)
        },
        on_event,
    )
}

/// A normaliser to start from, checked against the observation size.
fn start_normalizer(
    n: bsp_core::ObsNormalizer,
    obs_dim: usize,
) -> Result<bsp_core::ObsNormalizer, AgentError> {
    if n.stats.dim() != obs_dim {
        return Err(AgentError::Config(format!(
            "finetune.normalizer: that run's normaliser has {} dimensions, this task's observations {obs_dim}",
            n.stats.dim()
        )));
    }
    Ok(n)
}

/// [`train`] for a SAC run (`bsp_agents::sac`): the same directory, logs, checkpoints and resume.
pub fn train_sac(
    cfg: SacRunConfig,
    out: &Path,
    pretrained: Option<Pretrained>,
    normalizer: Option<bsp_core::ObsNormalizer>,
    prefill: Option<bsp_data::Dataset>,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    let toml = cfg.to_toml();
    let build = || {
        let mut sac = Sac::new(cfg, pretrained)?;
        if let Some(n) = normalizer {
            sac.normalizer = start_normalizer(n, sac.obs_dim())?;
        }
        // On a resume the checkpoint's replay buffer and normaliser replace what this puts there.
        if let Some(d) = &prefill {
            sac.prefill(d)?;
        }
        Ok(sac)
    };
    run(out, toml, opts, build, on_event)
}

/// [`train`] for a TD-MPC2 run (`bsp_agents::tdmpc2`): the same directory, logs, checkpoints and resume.
pub fn train_tdmpc2(
    cfg: TdRunConfig,
    out: &Path,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    let toml = cfg.to_toml();
    run(out, toml, opts, || TdMpc2::new(cfg), on_event)
}

/// The run loop of every agent: `toml` is the resolved configuration, `build` makes the agent from it (called
/// once the directory is claimed and checked).
fn run<A: Agent>(
    out: &Path,
    toml: String,
    opts: &RunOptions,
    build: impl FnOnce() -> Result<A, AgentError>,
    mut on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    let lock = bsp_core::rundir::claim(out, opts.kind)?;
    let cpath = out.join("config.toml");
    let recorded = std::fs::read_to_string(&cpath).ok();
    let fpath = out.join("final_eval.json");
    let resume_msg = format!("bsp {} --resume {}", opts.kind, out.display());
    if fpath.exists() {
        return Err(AgentError::RunDir(format!(
            "{} holds a finished run (final_eval.json); choose another --out",
            out.display()
        )));
    }
    let mut latest = latest_checkpoint(out)?;
    let mut note = None;
    if opts.resume {
        match &recorded {
            None => {
                return Err(AgentError::RunDir(format!(
                    "{}: no config.toml, so nothing to resume; start the run with --out instead",
                    out.display()
                )));
            }
            Some(r) if *r != toml => {
                return Err(AgentError::RunDir(format!(
                    "{}: the configuration to resume is not the run's recorded config.toml",
                    out.display()
                )));
            }
            Some(_) => {}
        }
        if latest.is_none() {
            note = Some(
                "no checkpoint yet (the run ended before its first one): starting it again in place".to_string(),
            );
        }
        // A damaged newest checkpoint (its checksums fail) gives way to the older kept one, with a warning.
        let (intact, warnings) = bsp_core::rundir::newest_intact(&out.join("checkpoints"), STEP)?;
        if !warnings.is_empty() {
            note = Some(format!("warning: {}", warnings.join("; ")));
        }
        latest = intact;
    } else if bsp_core::rundir::holds_files(out)? {
        if let Some(l) = &latest {
            return Err(AgentError::RunDir(format!(
                "{} holds an unfinished run with a checkpoint ({}); continue it with `{resume_msg}`, or choose \
                 another --out",
                out.display(),
                l.file_name().unwrap_or_default().to_string_lossy()
            )));
        }
        if recorded.as_deref() != Some(toml.as_str()) {
            return Err(AgentError::RunDir(format!(
                "{} holds an unfinished run of another configuration (no checkpoint to resume); choose another \
                 --out, or remove the directory",
                out.display()
            )));
        }
        note = Some(
            "the directory holds this configuration's run that ended before its first checkpoint: starting it \
             again in place"
                .to_string(),
        );
    }
    let start_from = if opts.resume { latest } else { None };
    if start_from.is_none() {
        bsp_core::rundir::clear(&lock, opts.kind)?;
        write_atomic(&cpath, toml.as_bytes()).map_err(|e| io(&cpath, e))?;
    }
    let mut ppo = build()?;
    let mpath = out.join("metrics.jsonl");
    let epath = out.join("eval.csv");
    let every = ppo.eval_every();
    let (mut next_eval, mut last) = match &start_from {
        Some(dir) => {
            ppo.load_state(dir)?;
            let p: Progress = read_json(&dir.join(PROGRESS))?;
            truncate(&mpath, p.metrics_bytes)?;
            truncate(&epath, p.eval_bytes)?;
            (p.next_eval, p.last)
        }
        None => {
            let k = ppo.eval_episodes();
            let header: Vec<String> = (0..k).map(|i| format!("return_{i}")).collect();
            std::fs::write(&epath, format!("step,mean,{}\n", header.join(",")))
                .map_err(|e| io(&epath, e))?;
            std::fs::write(&mpath, "").map_err(|e| io(&mpath, e))?;
            // Placeholder until the first evaluation below.
            (
                0,
                EvalResult {
                    step: 0,
                    returns: Vec::new(),
                    mean: f64::NAN,
                },
            )
        }
    };
    let append = |p: &Path| {
        std::fs::OpenOptions::new()
            .append(true)
            .open(p)
            .map_err(|e| io(p, e))
    };
    let mut metrics = append(&mpath)?;
    let mut evals = append(&epath)?;
    let mut write_eval = |e: &EvalResult| -> Result<(), AgentError> {
        let cols: Vec<String> = e.returns.iter().map(|r| format!("{r:.6}")).collect();
        writeln!(evals, "{},{:.6},{}", e.step, e.mean, cols.join(","))
            .and_then(|_| evals.flush())
            .map_err(|x| io(&epath, x))
    };
    on_event(Event::Start {
        step: ppo.steps(),
        note,
    });
    if start_from.is_none() {
        let first = ppo.evaluate()?;
        write_eval(&first)?;
        on_event(Event::Eval(&first));
        next_eval = every;
        last = first;
    }
    let mut last_checkpoint = std::time::Instant::now();
    let mut last_stats: Option<A::Stats> = None;
    while ppo.steps() < ppo.total_steps() {
        let stats = match ppo.iterate().and_then(|s| ppo.check_finite(&s).map(|()| s)) {
            Ok(s) => s,
            Err(AgentError::NonFinite(msg)) => {
                return Err(diverged(out, &ppo, &msg, last_stats.as_ref()));
            }
            Err(e) => return Err(e),
        };
        let line = serde_json::to_string(&stats).expect("stats serialise");
        writeln!(metrics, "{line}")
            .and_then(|_| metrics.flush())
            .map_err(|e| io(&mpath, e))?;
        on_event(Event::Update(&stats));
        last_stats = Some(stats);
        let end = ppo.steps() >= ppo.total_steps();
        if (every > 0 && ppo.steps() >= next_eval) || end {
            while every > 0 && next_eval <= ppo.steps() {
                next_eval += every;
            }
            last = ppo.evaluate()?;
            write_eval(&last)?;
            on_event(Event::Eval(&last));
        }
        let stop = bsp_core::rundir::stop_requested();
        if !end && (stop || last_checkpoint.elapsed().as_secs_f64() >= opts.checkpoint_every) {
            let progress = Progress {
                metrics_bytes: std::fs::metadata(&mpath).map_err(|e| io(&mpath, e))?.len(),
                eval_bytes: std::fs::metadata(&epath).map_err(|e| io(&epath, e))?.len(),
                next_eval,
                last: last.clone(),
            };
            save_step(&ppo, out, &progress, opts.keep)?;
            export_tensorboard(out)?;
            on_event(Event::Checkpoint { step: ppo.steps() });
            last_checkpoint = std::time::Instant::now();
            if stop {
                return Err(AgentError::Stopped(format!(
                    "stopped by a signal at step {}; checkpoint written; continue with `{resume_msg}`",
                    ppo.steps()
                )));
            }
        }
    }
    ppo.save_final(&out.join("checkpoints").join("final"))?;
    write_atomic(
        &fpath,
        serde_json::to_string_pretty(&last)
            .expect("eval serialises")
            .as_bytes(),
    )
    .map_err(|e| io(&fpath, e))?;
    export_tensorboard(out)?;
    Ok(last)
}

/// `tb/events.out.tfevents.bsp` from the run's metrics and evaluations ([`bsp_core::tfevents`]).
fn export_tensorboard(out: &Path) -> Result<(), AgentError> {
    bsp_core::tfevents::export_run(out)
        .map(|_| ())
        .map_err(|e| io(&out.join(bsp_core::tfevents::EVENTS_FILE), e))
}
