//! bsp's speed benchmarks (`bsp bench`), each against its Python peer side by side in one run: the environments
//! and the DPT (this file) against dm_control, Playground ([`playground`]) and PyTorch, PPO ([`ppo`]) and SAC
//! ([`sac`]) against SB3, TD-MPC2's update ([`tdmpc2`]), a run's memory over time ([`memory`]). Above the agents
//! and bsp-results; below only the command line.
//!
//! `bsp bench env`: control steps per second of the port, against bare `mj_step` and Python dm_control.
//!
//! Every measurement replays the same workload: the body's walk task reset with one seed and driven by the same
//! uniform actions (numpy's `RandomState(seed).uniform(-1, 1, size=(steps, nu))`, which `RandomState` reproduces),
//! resetting at episode ends. Everything that is compared runs on identical trajectories, alternating in blocks
//! (bare mj_step, one env and dm_control: 500 control steps each; the vector env on 1 and N threads: 25 steps),
//! because this machine's speed drifts by tens of percent over seconds. dm_control runs in its own process, stepping
//! block by block on request and timing each block itself. Each figure is the median over rounds.
pub mod memory;
mod peer;
pub mod playground;
pub mod ppo;
pub mod sac;
pub mod tdmpc2;

use anyhow::{Context, Result, bail};
use bsp_core::RandomState;
use bsp_core::repo_root;
use bsp_env::{Body, ControlEnv, Env, MjModel, TaskId, VecEnv, load_model, model_dir};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Environment stepping speed per body: bare mj_step, one env, the vector env on 1 and all threads.
    Env(EnvBenchArgs),
    /// DPT throughput on the default backend: inference (next-state query) and training updates (forward,
    /// backward, AdamW) of the default model on full-length walker-sized windows.
    Dpt(DptBenchArgs),
    /// PPO steps per second end to end (collection + updates), MLP and DPT actors; `--vs-sb3` runs
    /// Stable-Baselines3 with the same hyperparameters and prints the ratio.
    Ppo(crate::ppo::PpoBenchArgs),
    /// Resident memory of a bsp command sampled over its run (CSV, plot, summary JSON).
    Memory(crate::memory::MemoryArgs),
    /// SAC env steps per second against Stable-Baselines3's SAC at its defaults.
    Sac(crate::sac::SacBenchArgs),
    /// TD-MPC2's plan and update times per model size, their multiply-adds and the env steps per second they allow.
    Tdmpc2(crate::tdmpc2::TdBenchArgs),
}

#[derive(Args)]
pub struct DptBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Inference batch sizes (rollouts over this many envs).
    #[arg(long, value_delimiter = ',', default_value = "8,16")]
    infer_batch: Vec<usize>,
    /// Training batch sizes (windows per update).
    #[arg(long, value_delimiter = ',', default_value = "256,1024")]
    train_batch: Vec<usize>,
    /// Window length in steps (tokens are twice this).
    #[arg(long, default_value_t = 32)]
    window: usize,
    /// Timed repetitions per measurement (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Also time the same model and batches in PyTorch CPU (scripts/torch/dpt_bench.py in the venv of
    /// scripts/sb3/setup_venv.sh) in the same run and print the ratio; skipped with a note if torch is absent.
    #[arg(long)]
    vs_torch: bool,
    /// Python with torch (default .cache/sb3-venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Which engines to time: all, burn or host (one engine alone, for a profile).
    #[arg(long, default_value = "all", value_parser = ["all", "burn", "host"])]
    engine: String,
}

#[derive(serde::Serialize)]
struct DptBenchRow {
    kind: &'static str,
    /// "burn-flex", "host 1 thread" or "host 2 threads".
    engine: String,
    batch: usize,
    window: usize,
    seconds_median: f64,
    windows_per_sec: f64,
    tokens_per_sec: f64,
    /// The full computation's matmul FLOPs per second (what PyTorch and burn execute; the host engine skips some).
    gflops: f64,
    torch_windows_per_sec: Option<f64>,
    ratio_vs_torch: Option<f64>,
}

/// Matmul FLOPs (2 per multiply-add) of one window through the full DPT: a pass over `tokens` tokens of `steps`
/// steps, heads on every state and action token (or the query only), times 3 for forward + backward when `train`.
fn dpt_pass_flops(cfg: &bsp_nn::DptConfig, steps: usize, tokens: usize, query_only: bool) -> f64 {
    let (d, f, t) = (
        cfg.d_model as f64,
        (cfg.d_model * cfg.mlp_ratio) as f64,
        tokens as f64,
    );
    let (ds, da, l) = (cfg.obs_dim as f64, cfg.act_dim as f64, steps as f64);
    let embed = l * (ds + da) * d;
    let layer = t * 4.0 * d * d + 2.0 * t * t * d + t * 2.0 * d * f;
    let heads = if query_only {
        d * ds
    } else {
        l * d * (ds + da)
    };
    2.0 * (embed + cfg.layers as f64 * layer + heads)
}

/// The cores' f32 FMA peak in GFLOP/s as (value, how it was reckoned): cores x 2 FMA ports x SIMD lanes x 2 FLOPs x
/// the nominal clock of /proc/cpuinfo's model name (its `cpu MHz` where the name gives none).
fn fma_peak() -> (f64, String) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    // The nominal clock of the model name ("... @ 2.00GHz"), else the current one ("cpu MHz").
    let field = |key: &str| {
        info.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let ghz = field("model name")
        .and_then(|n| {
            n.rsplit_once('@')
                .map(|(_, g)| g.trim().trim_end_matches("GHz").to_string())
        })
        .and_then(|g| g.parse::<f64>().ok())
        .or_else(|| {
            field("cpu MHz")
                .and_then(|m| m.parse::<f64>().ok())
                .map(|m| m / 1e3)
        })
        .unwrap_or(f64::NAN);
    let lanes = bsp_nn::host::kernels::simd_lanes();
    let peak = cores as f64 * 2.0 * lanes as f64 * 2.0 * ghz;
    (
        peak,
        format!(
            "{cores} cores x 2 FMA x {lanes} f32 lanes (the widest gemm dispatches to here) x 2 x {ghz} GHz"
        ),
    )
}

/// PyTorch's windows/s for each (kind, batch), from scripts/torch/dpt_bench.py; None if torch is not installed.
fn torch_dpt(args: &DptBenchArgs) -> Result<Option<(String, Vec<(String, usize, f64)>)>> {
    let python = bsp_core::sb3_python(args.python.as_deref());
    let has_torch = python.exists()
        && Command::new(&python)
            .args(["-c", "import torch"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !has_torch {
        eprintln!(
            "--vs-torch: no torch at {} (run `bash scripts/sb3/setup_venv.sh` to install it); PyTorch skipped",
            python.display()
        );
        return Ok(None);
    }
    let join = |v: &[usize]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    let out = Command::new(&python)
        .arg(repo_root().join("scripts/torch/dpt_bench.py"))
        .args([
            "--infer-batch",
            &join(&args.infer_batch),
            "--train-batch",
            &join(&args.train_batch),
        ])
        .args([
            "--window",
            &args.window.to_string(),
            "--reps",
            &args.reps.to_string(),
        ])
        .output()
        .context("cannot run the PyTorch DPT benchmark")?;
    if !out.status.success() {
        bail!(
            "PyTorch DPT benchmark failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("PyTorch benchmark output")?;
    let rows = v["rows"]
        .as_array()
        .context("rows")?
        .iter()
        .map(|r| {
            (
                r["kind"].as_str().unwrap_or("").to_string(),
                r["batch"].as_u64().unwrap_or(0) as usize,
                r["windows_per_sec"].as_f64().unwrap_or(f64::NAN),
            )
        })
        .collect();
    let label = format!(
        "torch {} ({} threads)",
        v["torch"].as_str().unwrap_or("?"),
        v["threads"]
    );
    Ok(Some((label, rows)))
}

fn bench_dpt(args: DptBenchArgs) -> Result<()> {
    use bsp_nn::host::adam::BlockAdam;
    use bsp_nn::host::dpt::{HostDpt, LossWeights, Windows, Workspace};
    use bsp_nn::{
        DptConfig, MaskConfig, WindowBatch, masked_reconstruction_loss, next_state_error,
        sample_token_mask,
    };
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::Device;
    anyhow::ensure!(
        args.reps >= 1 && args.window >= 1,
        "need reps >= 1 and window >= 1"
    );
    let cfg = DptConfig::new(24, 6);
    let l = args.window;
    let mut rng = RandomState::new(0);
    // One batch of full windows and its token mask.
    let mut make = |b: usize| {
        let mut v = |n: usize| {
            (0..n)
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect::<Vec<f32>>()
        };
        let (states, actions, next_states) = (v(b * l * 24), v(b * l * 6), v(b * 24));
        let mut r = RandomState::new(1);
        let mask = sample_token_mask(&vec![l; b], l, 0.3, || r.random_sample());
        let batch = WindowBatch {
            batch: b,
            len: l,
            obs_dim: 24,
            act_dim: 6,
            states,
            actions,
            pad: vec![false; b * l],
            next_states,
            valid: vec![l; b],
        };
        (batch, mask)
    };
    let time = |reps: usize, f: &mut dyn FnMut()| -> f64 {
        f();
        median(
            (0..reps)
                .map(|_| {
                    let t0 = Instant::now();
                    f();
                    t0.elapsed().as_secs_f64()
                })
                .collect(),
        )
    };
    let infer_flops = dpt_pass_flops(&cfg, l, 2 * l + 1, true);
    let train_flops =
        3.0 * (dpt_pass_flops(&cfg, l, 2 * l, false) + dpt_pass_flops(&cfg, l, 2 * l + 1, true));
    let mut rows = Vec::new();
    let row = |kind, engine: &str, b: usize, secs: f64, tokens: usize, flops: f64| DptBenchRow {
        kind,
        engine: engine.to_string(),
        batch: b,
        window: l,
        seconds_median: secs,
        windows_per_sec: b as f64 / secs,
        tokens_per_sec: (b * tokens) as f64 / secs,
        gflops: b as f64 * flops / secs / 1e9,
        torch_windows_per_sec: None,
        ratio_vs_torch: None,
    };
    let engines = [("host 1 thread", 1usize), ("host 2 threads", 2)];
    let device = Device::flex();
    let model = cfg.init(0, &device)?;
    let host = HostDpt::from_burn(&model, &cfg, true)?;
    for &b in &args.infer_batch {
        let (data, _) = make(b);
        if args.engine != "host" {
            let (x, next) = (data.input(None, true, &device), data.next_states(&device));
            let secs = time(args.reps, &mut || {
                let e = next_state_error(&model, &x, next.clone());
                let _ = e.into_data();
            });
            rows.push(row(
                "inference",
                "burn-flex",
                b,
                secs,
                2 * l + 1,
                infer_flops,
            ));
        }
        for (name, threads) in engines.iter().copied().filter(|_| args.engine != "burn") {
            let mut ws = Workspace::new(threads);
            let win = Windows::of(&data, None);
            let secs = time(args.reps, &mut || {
                let e = host.next_state_errors(&mut ws, &win, &data.next_states);
                std::hint::black_box(e);
            });
            rows.push(row("inference", name, b, secs, 2 * l + 1, infer_flops));
        }
    }
    let device = Device::flex().autodiff();
    for &b in &args.train_batch {
        let (data, mask) = make(b);
        if args.engine != "host" {
            let mut model = cfg.init(0, &device)?;
            let mut optim = AdamWConfig::new().with_epsilon(1e-8).init();
            let (x, next) = (
                data.input(Some(mask.clone()), false, &device),
                data.next_states(&device),
            );
            let mask_cfg = MaskConfig::default();
            let secs = time(args.reps, &mut || {
                let loss = masked_reconstruction_loss(&model, &x, &mask_cfg)
                    + next_state_error(&model, &x, next.clone()).mean();
                let grads = GradientsParams::from_grads(loss.backward(), &model);
                model = optim.step(1e-4, model.clone(), grads);
            });
            rows.push(row(
                "train update",
                "burn-flex",
                b,
                secs,
                2 * l,
                train_flops,
            ));
        }
        for (name, threads) in engines.iter().copied().filter(|_| args.engine != "burn") {
            let mut host = host.clone();
            let mut ws = Workspace::new(threads);
            let mut adam = BlockAdam::new(host.params.len(), 1e-8, 1e-4);
            let win = Windows::of(&data, Some(&mask));
            let w = LossWeights {
                state: 1.0,
                action: 1.0,
                next_state: 1.0,
                query_masked: false,
            };
            let secs = time(args.reps, &mut || {
                host.training_grads(&mut ws, &win, &data.next_states, w);
                adam.step(&mut host.params, &ws.grad, 1e-4, None);
            });
            rows.push(row("train update", name, b, secs, 2 * l, train_flops));
        }
    }
    let torch = if args.vs_torch {
        torch_dpt(&args)?
    } else {
        None
    };
    if let Some((_, t)) = &torch {
        for r in rows.iter_mut() {
            if let Some((_, _, w)) = t.iter().find(|(k, b, _)| k == r.kind && *b == r.batch) {
                r.torch_windows_per_sec = Some(*w);
                r.ratio_vs_torch = Some(r.windows_per_sec / w);
            }
        }
    }
    let torch_label = torch.as_ref().map(|t| t.0.clone());
    let (peak, peak_how) = fma_peak();
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "bench": "dpt", "model": cfg, "torch": torch_label, "fma_peak_gflops": peak,
                "fma_peak": peak_how, "rows": rows
            }))?
        );
        return Ok(());
    }
    println!(
        "DPT d_model {} layers {} heads {}, window {l} steps; FMA peak {peak:.0} GFLOP/s ({peak_how})",
        cfg.d_model, cfg.layers, cfg.heads
    );
    if let Some(t) = &torch_label {
        println!("PyTorch: {t}");
    }
    println!(
        "| what | engine | batch | ms (median of {}) | windows/s | GFLOP/s (full computation) | % of peak | PyTorch windows/s | ratio |",
        args.reps
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.2} | {:.0} | {:.1} | {:.0}% | {} | {} |",
            r.kind,
            r.engine,
            r.batch,
            r.seconds_median * 1e3,
            r.windows_per_sec,
            r.gflops,
            100.0 * r.gflops / peak,
            r.torch_windows_per_sec
                .map_or("-".into(), |w| format!("{w:.0}")),
            r.ratio_vs_torch.map_or("-".into(), |x| format!("{x:.2}x"))
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct EnvBenchArgs {
    /// Also run the identical workload through Python dm_control and report the ratio.
    #[arg(long)]
    vs_dm_control: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Control steps per measurement (walker; humanoid runs half as many).
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Interleaved rounds; medians are reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Environments in the vector env.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Threads for the parallel vector env (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Seed of the workload (initial states and actions).
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// Python of the dm_control reference venv.
    #[arg(long)]
    python: Option<PathBuf>,
    /// Only these bodies (default: dm_control's walker, humanoid and cheetah; with --vs-playground, Playground's).
    #[arg(long, value_delimiter = ',')]
    body: Vec<Body>,
    /// MuJoCo Playground's own env (MJX on JAX, CPU, jit-compiled and vmapped, float32) against bsp's Playground
    /// tasks and their dm_control twins, one env and a batch of --envs, interleaved (issue 40).
    #[arg(long, conflicts_with = "vs_dm_control")]
    vs_playground: bool,
    /// Python of Playground's venv (`python3 scripts/setup.py --playground-venv`).
    #[arg(long)]
    playground_python: Option<PathBuf>,
}

#[derive(serde::Serialize)]
struct BodyResult {
    body: &'static str,
    task: &'static str,
    steps: usize,
    rounds: usize,
    bare_mj_step_steps_per_sec: f64,
    env_steps_per_sec: f64,
    vec_envs: usize,
    vec_1_thread_steps_per_sec: f64,
    vec_threads: usize,
    vec_n_threads_steps_per_sec: f64,
    /// vector env on `vec_threads` threads over the same on one thread.
    vec_speedup: f64,
    /// one env over bare mj_step.
    ratio_vs_bare: f64,
    dm_control_steps_per_sec: Option<f64>,
    /// one env over dm_control, one core each.
    ratio_vs_dm_control: Option<f64>,
}

/// What `bsp bench env --vs-playground` runs (crate::playground).
pub(crate) struct PlaygroundBench {
    pub steps: usize,
    pub rounds: usize,
    pub envs: usize,
    pub threads: usize,
    pub seed: u32,
    pub bodies: Vec<Body>,
    pub python: Option<PathBuf>,
    pub json: bool,
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

pub(crate) fn workload_actions(nu: usize, steps: usize, seed: u32) -> Vec<f64> {
    let mut r = RandomState::new(seed);
    (0..steps * nu).map(|_| r.uniform(-1.0, 1.0)).collect()
}

struct Workload {
    task: TaskId,
    seed: u32,
    steps: usize,
    nu: usize,
    actions: Vec<f64>,
}

/// One measured party of an interleaved run: runs block `k` of the workload and returns the seconds it took by its
/// own clock (`Some`), or `None` to be timed by the caller.
pub(crate) type Stepper<'a> = Box<dyn FnMut(usize) -> Result<Option<f64>> + 'a>;

/// Runs every stepper over the same blocks, one block each in turn (rotating who goes first), so that a machine
/// whose speed drifts over seconds slows all of them alike. Returns the seconds each one took.
pub(crate) fn interleaved(blocks: usize, steppers: &mut [Stepper<'_>]) -> Result<Vec<f64>> {
    let n = steppers.len();
    let mut total = vec![0.0; n];
    for k in 0..blocks {
        for j in (0..n).map(|j| (j + k) % n) {
            let t0 = Instant::now();
            let own = (steppers[j])(k)?;
            total[j] += own.unwrap_or_else(|| t0.elapsed().as_secs_f64());
        }
    }
    Ok(total)
}

/// Control steps per interleaved block of the single-env measurements. Long enough that switching between the
/// Rust process and Python's (which evicts caches and moves threads) is a small part of each block; 100 steps cost
/// the Rust side about a quarter of its speed here.
pub(crate) const BLOCK: usize = 500;
/// Vector-env steps per interleaved block.
pub(crate) const VEC_BLOCK: usize = 25;

/// Python dm_control stepping the same workload block by block on request (`dmc_reference.py serve`), timing each
/// block itself so the pipe's latency is not counted.
struct DmControl(crate::peer::Server);

impl DmControl {
    fn start(python: &Path, w: &Workload) -> Result<Self> {
        let script = repo_root().join("scripts/reference/dmc_reference.py");
        let mut cmd = Command::new(python);
        cmd.arg(&script)
            .args([
                "serve",
                "--task",
                w.task.name(),
                "--steps",
                &w.steps.to_string(),
            ])
            .args(["--seed", &w.seed.to_string()])
            .env("MUJOCO_GL", "disable");
        let (server, ready) = crate::peer::Server::start(cmd, "the dm_control benchmark process")?;
        if ready != "ready" {
            bail!("dm_control server said `{ready}` instead of `ready`");
        }
        Ok(Self(server))
    }

    /// Steps the next `n` control steps; returns Python's own timing of them.
    fn run(&mut self, n: usize) -> Result<f64> {
        self.0.run(n)
    }
}

impl Workload {
    fn single_env(&self, model: &Arc<MjModel>) -> Result<ControlEnv> {
        let mut env = ControlEnv::with_model(model.clone(), self.task, self.seed)?;
        env.reset(Some(self.seed))?;
        Ok(env)
    }

    /// Steps/s of bare mj_step, of one bsp env and (if `python` is given) of dm_control, on the same states and
    /// actions, interleaved block by block.
    fn single(
        &self,
        model: &Arc<MjModel>,
        python: Option<&Path>,
    ) -> Result<(f64, f64, Option<f64>)> {
        let (mut bare, mut env) = (self.single_env(model)?, self.single_env(model)?);
        let limit = env.spec().time_limit;
        let rows: Vec<&[f64]> = self.actions.chunks_exact(self.nu).collect();
        let mut dm = python.map(|p| DmControl::start(p, self)).transpose()?;
        let mut steppers: Vec<Stepper<'_>> = vec![
            Box::new(|k| {
                for (i, row) in rows.iter().enumerate().skip(k * BLOCK).take(BLOCK) {
                    bare.physics_mut().step_bare(row);
                    if (i + 1) % limit == 0 {
                        bare.reset(None)?;
                    }
                }
                Ok(None)
            }),
            Box::new(|k| {
                for row in &rows[k * BLOCK..(k + 1) * BLOCK] {
                    if env.step(row)?.done() {
                        env.reset(None)?;
                    }
                }
                Ok(None)
            }),
        ];
        if let Some(dm) = dm.as_mut() {
            steppers.push(Box::new(|_| dm.run(BLOCK).map(Some)));
        }
        let t = interleaved(self.steps / BLOCK, &mut steppers)?;
        let steps = (self.steps / BLOCK * BLOCK) as f64;
        Ok((steps / t[0], steps / t[1], t.get(2).map(|t| steps / t)))
    }

    /// (vector env on 1 thread, on `threads`) steps/s: identical envs and actions.
    fn vec(&self, model: &Arc<MjModel>, n: usize, threads: usize) -> Result<(f64, f64)> {
        let make = |threads| -> Result<VecEnv<ControlEnv>> {
            let envs = (0..n)
                .map(|i| {
                    ControlEnv::with_model(
                        model.clone(),
                        self.task,
                        self.seed.wrapping_add(i as u32),
                    )
                })
                .collect::<Result<Vec<_>, _>>()?;
            let mut venv = VecEnv::new(envs, threads)?;
            venv.reset()?;
            Ok(venv)
        };
        let (mut one, mut many) = (make(1)?, make(threads)?);
        let batches: Vec<&[f64]> = self.actions.chunks_exact(n * self.nu).collect();
        let blocks = batches.len() / VEC_BLOCK;
        anyhow::ensure!(
            blocks >= 1,
            "--steps too small for {n} envs: need at least {}",
            n * VEC_BLOCK
        );
        let run = |venv: &mut VecEnv<ControlEnv>, k: usize| -> Result<Option<f64>> {
            for b in &batches[k * VEC_BLOCK..(k + 1) * VEC_BLOCK] {
                venv.step(b)?;
            }
            Ok(None)
        };
        let t = interleaved(
            blocks,
            &mut [
                Box::new(|k| run(&mut one, k)),
                Box::new(|k| run(&mut many, k)),
            ],
        )?;
        let steps = (blocks * VEC_BLOCK * n) as f64;
        Ok((steps / t[0], steps / t[1]))
    }
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(args) => bench_env(args),
        BenchCommand::Dpt(args) => bench_dpt(args),
        BenchCommand::Ppo(args) => crate::ppo::bench_ppo(args),
        BenchCommand::Memory(args) => crate::memory::bench_memory(args),
        BenchCommand::Sac(args) => crate::sac::bench_sac(args),
        BenchCommand::Tdmpc2(args) => crate::tdmpc2::bench_tdmpc2(args),
    }
}

fn bench_env(args: EnvBenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.rounds >= 1 && args.envs >= 1 && args.steps >= 1000,
        "need rounds >= 1, envs >= 1, steps >= 1000"
    );
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if args.vs_playground {
        return crate::playground::bench_vs_playground(&PlaygroundBench {
            steps: args.steps,
            rounds: args.rounds,
            envs: args.envs,
            threads,
            seed: args.seed,
            bodies: args.body.clone(),
            python: args.playground_python.clone(),
            json: args.json,
        });
    }
    let python = args
        .python
        .clone()
        .unwrap_or_else(|| repo_root().join(".cache/venv/bin/python"));
    if args.vs_dm_control && !python.exists() {
        bail!(
            "{} not found: run `python3 scripts/setup.py --venv` to create the dm_control reference venv",
            python.display()
        );
    }
    let bodies = if args.body.is_empty() {
        Body::DM_CONTROL.to_vec()
    } else {
        args.body.clone()
    };
    if let Some(b) = bodies
        .iter()
        .find(|b| b.suite() != bsp_env::Suite::DmControl)
        && args.vs_dm_control
    {
        bail!(
            "--vs-dm-control times dm_control's own tasks; {b} is MuJoCo Playground's body, which dm_control \
             does not have: leave out --vs-dm-control, or bench one of {}",
            Body::DM_CONTROL.map(|b| b.name()).join(", ")
        );
    }
    let mut results = Vec::new();
    for body in bodies {
        // A moving task (walk) where the body has one; the cheetah has run only.
        let tasks = body.tasks();
        let task = tasks[1.min(tasks.len() - 1)];
        let model = load_model(body, &model_dir())?;
        let steps = if body.robot() == Body::Humanoid {
            args.steps / 2
        } else {
            args.steps
        };
        let nu = model.ffi().nu as usize;
        let w = Workload {
            task,
            seed: args.seed,
            steps,
            nu,
            actions: workload_actions(nu, steps, args.seed),
        };
        let (mut bare, mut env, mut v1, mut vn, mut py) = (vec![], vec![], vec![], vec![], vec![]);
        for round in 0..args.rounds {
            if !args.json {
                eprintln!("{}: round {}/{}", body, round + 1, args.rounds);
            }
            let (b, e, p) = w.single(&model, args.vs_dm_control.then_some(python.as_path()))?;
            let (one, many) = w.vec(&model, args.envs, threads)?;
            bare.push(b);
            env.push(e);
            py.extend(p);
            v1.push(one);
            vn.push(many);
        }
        let (bare, env, v1, vn) = (median(bare), median(env), median(v1), median(vn));
        let py = (!py.is_empty()).then(|| median(py));
        results.push(BodyResult {
            body: body.name(),
            task: task.name(),
            steps,
            rounds: args.rounds,
            bare_mj_step_steps_per_sec: bare,
            env_steps_per_sec: env,
            vec_envs: args.envs,
            vec_1_thread_steps_per_sec: v1,
            vec_threads: threads,
            vec_n_threads_steps_per_sec: vn,
            vec_speedup: vn / v1,
            ratio_vs_bare: env / bare,
            dm_control_steps_per_sec: py,
            ratio_vs_dm_control: py.map(|p| env / p),
        });
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"bench": "env", "results": results}))?
        );
        return Ok(());
    }
    println!(
        "| body | task | bare mj_step | bsp env (1 core) | env / bare | vec {} envs, 1 thread | vec, {} threads | speed-up | dm_control (1 core) | bsp / dm_control |",
        args.envs, threads
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &results {
        let fmt =
            |x: Option<f64>, suffix: &str| x.map_or("-".into(), |v| format!("{v:.2}{suffix}"));
        println!(
            "| {} | {} | {:.0} | {:.0} | {:.3} | {:.0} | {:.0} | {:.2}x | {} | {} |",
            r.body,
            r.task,
            r.bare_mj_step_steps_per_sec,
            r.env_steps_per_sec,
            r.ratio_vs_bare,
            r.vec_1_thread_steps_per_sec,
            r.vec_n_threads_steps_per_sec,
            r.vec_speedup,
            r.dm_control_steps_per_sec
                .map_or("-".into(), |v| format!("{v:.0}")),
            fmt(r.ratio_vs_dm_control, "x"),
        );
    }
    println!(
        "(control steps per second, median of {} interleaved rounds)",
        args.rounds
    );
    Ok(())
}
