//! `bsp bench env --vs-playground` (issue 40 item 3): bsp's MuJoCo Playground tasks against Playground's own env
//! (MJX's JAX implementation on this CPU, float32, `jax.jit` over `jax.vmap`, `scripts/reference/playground_bench.py`)
//! and against bsp's dm_control twins of the same tasks (what Playground's cheaper solver settings buy).
//!
//! One workload per body (its walk task; the cheetah's run), the actions of `bsp bench env` (numpy's
//! `RandomState(seed).uniform(-1, 1)`, which both sides draw alike). Two measurements, each interleaved block by block
//! between its three parties so that a drifting machine slows them alike: one env (bsp's Playground task, bsp's
//! dm_control twin, Playground at batch 1; blocks of 500 control steps) and a batch of `--envs` (bsp's vector env on
//! `--threads`, its twin's, Playground vmapped over the same batch; blocks of 25 batched steps). Playground steps
//! each block as one compiled `jax.lax.scan` and times it itself (after `block_until_ready`), so neither the pipe
//! nor Python's per-call dispatch is counted; its compile time is reported apart. Medians over `--rounds`.
use crate::{BLOCK, PlaygroundBench, Stepper, VEC_BLOCK, interleaved, median, workload_actions};
use anyhow::{Context, Result, bail};
use bsp_core::repo_root;
use bsp_env::{Body, ControlEnv, Env, MjModel, Suite, TaskId, VecEnv, load_model, model_dir};
use std::path::Path;
use std::process::Command;
use std::sync::Arc;

/// Playground's env serving batched steps of the workload on request.
struct Playground {
    server: crate::peer::Server,
    /// Seconds from the first reset to the end of the first (compiling) block.
    compile_seconds: f64,
}

impl Playground {
    fn start(
        python: &Path,
        task: TaskId,
        batch: usize,
        steps: usize,
        block: usize,
        seed: u32,
    ) -> Result<Self> {
        let script = repo_root().join("scripts/reference/playground_bench.py");
        let mut cmd = Command::new(python);
        cmd.arg(&script)
            .args(["serve", "--task", task.name()])
            .args(["--batch", &batch.to_string(), "--steps", &steps.to_string()])
            .args(["--block", &block.to_string(), "--seed", &seed.to_string()]);
        let (server, ready) = crate::peer::Server::start(cmd, "Playground's benchmark process")?;
        let Some(s) = ready.strip_prefix("ready ") else {
            bail!("Playground's benchmark process said `{ready}` instead of `ready <seconds>`");
        };
        let compile_seconds = s.parse().context("Playground's compile seconds")?;
        Ok(Self {
            server,
            compile_seconds,
        })
    }

    /// The next `n` batched steps; Playground's own timing of them.
    fn run(&mut self, n: usize) -> Result<f64> {
        self.server.run(n)
    }
}

#[derive(serde::Serialize)]
struct Row {
    body: &'static str,
    task: &'static str,
    twin: &'static str,
    /// Playground's env steps of a measurement (the one-env one; the batch runs as many batched steps per env).
    steps: usize,
    rounds: usize,
    bsp_env_steps_per_sec: f64,
    twin_env_steps_per_sec: f64,
    playground_batch1_steps_per_sec: f64,
    /// bsp's Playground task over Playground's own env, one env each.
    ratio_1: f64,
    batch: usize,
    threads: usize,
    bsp_vec_steps_per_sec: f64,
    twin_vec_steps_per_sec: f64,
    playground_batch_steps_per_sec: f64,
    /// bsp's vector env over Playground vmapped, the same batch.
    ratio_batch: f64,
    /// bsp's Playground task over its dm_control twin (vector env): what Playground's solver settings buy.
    solver_speedup: f64,
    playground_compile_seconds: [f64; 2],
}

fn envs(model: &Arc<MjModel>, task: TaskId, seed: u32, n: usize) -> Result<Vec<ControlEnv>> {
    (0..n)
        .map(|i| {
            let mut e = ControlEnv::with_model(model.clone(), task, seed.wrapping_add(i as u32))?;
            e.reset(Some(seed.wrapping_add(i as u32)))?;
            Ok(e)
        })
        .collect()
}

pub(crate) fn bench_vs_playground(a: &PlaygroundBench) -> Result<()> {
    let python = a
        .python
        .clone()
        .unwrap_or_else(|| repo_root().join(".cache/playground-venv/bin/python"));
    if !python.exists() {
        bail!(
            "{} not found: run `python3 scripts/setup.py --playground-venv` to create Playground's venv",
            python.display()
        );
    }
    let bodies = if a.bodies.is_empty() {
        vec![
            Body::PlaygroundWalker,
            Body::PlaygroundHumanoid,
            Body::PlaygroundCheetah,
        ]
    } else {
        a.bodies.clone()
    };
    if let Some(b) = bodies.iter().find(|b| b.suite() != Suite::Playground) {
        bail!(
            "--vs-playground times Playground's bodies; {b} is dm_control's (its twin is measured beside each \
             Playground body): bench one of playground-walker, playground-humanoid, playground-cheetah"
        );
    }
    anyhow::ensure!(
        a.steps >= a.envs * VEC_BLOCK && a.steps >= BLOCK,
        "--steps must be at least {} (500, and 25 batched steps of --envs)",
        BLOCK.max(a.envs * VEC_BLOCK)
    );
    let mut rows = Vec::new();
    for body in bodies {
        let tasks = body.tasks();
        let task = tasks[1.min(tasks.len() - 1)];
        let twin = task.twin();
        let model = load_model(body, &model_dir())?;
        let twin_model = load_model(body.robot(), &model_dir())?;
        let steps = if body.robot() == Body::Humanoid {
            a.steps / 2
        } else {
            a.steps
        };
        let nu = model.ffi().nu as usize;
        let actions = workload_actions(nu, steps, a.seed);
        // One env: blocks of BLOCK control steps.
        let rows1: Vec<&[f64]> = actions.chunks_exact(nu).collect();
        let blocks1 = steps / BLOCK;
        // The batch: blocks of VEC_BLOCK batched steps of `envs`.
        let batches: Vec<&[f64]> = actions.chunks_exact(a.envs * nu).collect();
        let blocks_n = batches.len() / VEC_BLOCK;
        let (mut e1, mut t1, mut p1, mut en, mut tn, mut pn) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        // Compiled once per body and batch size; each round continues the workload where the last one stopped.
        let mut pg1 = Playground::start(&python, task, 1, blocks1 * BLOCK, BLOCK, a.seed)?;
        let mut pgn = Playground::start(
            &python,
            task,
            a.envs,
            blocks_n * VEC_BLOCK * a.envs,
            VEC_BLOCK,
            a.seed,
        )?;
        let compile = [pg1.compile_seconds, pgn.compile_seconds];
        for round in 0..a.rounds {
            if !a.json {
                eprintln!("{body} vs Playground: round {}/{}", round + 1, a.rounds);
            }
            let mut mine = envs(&model, task, a.seed, 1)?.pop().expect("one env");
            let mut theirs = envs(&twin_model, twin, a.seed, 1)?.pop().expect("one env");
            let single = |env: &mut ControlEnv, k: usize| -> Result<Option<f64>> {
                for row in &rows1[k * BLOCK..(k + 1) * BLOCK] {
                    if env.step(row)?.done() {
                        env.reset(None)?;
                    }
                }
                Ok(None)
            };
            let t = interleaved(
                blocks1,
                &mut [
                    Box::new(|k| single(&mut mine, k)) as Stepper<'_>,
                    Box::new(|k| single(&mut theirs, k)),
                    Box::new(|_| pg1.run(BLOCK).map(Some)),
                ],
            )?;
            let n1 = (blocks1 * BLOCK) as f64;
            e1.push(n1 / t[0]);
            t1.push(n1 / t[1]);
            p1.push(n1 / t[2]);
            let mut mine = VecEnv::new(envs(&model, task, a.seed, a.envs)?, a.threads)?;
            let mut theirs = VecEnv::new(envs(&twin_model, twin, a.seed, a.envs)?, a.threads)?;
            mine.reset()?;
            theirs.reset()?;
            let vec = |venv: &mut VecEnv<ControlEnv>, k: usize| -> Result<Option<f64>> {
                for b in &batches[k * VEC_BLOCK..(k + 1) * VEC_BLOCK] {
                    venv.step(b)?;
                }
                Ok(None)
            };
            let t = interleaved(
                blocks_n,
                &mut [
                    Box::new(|k| vec(&mut mine, k)) as Stepper<'_>,
                    Box::new(|k| vec(&mut theirs, k)),
                    Box::new(|_| pgn.run(VEC_BLOCK).map(Some)),
                ],
            )?;
            let nn = (blocks_n * VEC_BLOCK * a.envs) as f64;
            en.push(nn / t[0]);
            tn.push(nn / t[1]);
            pn.push(nn / t[2]);
        }
        let (e1, t1, p1, en, tn, pn) = (
            median(e1),
            median(t1),
            median(p1),
            median(en),
            median(tn),
            median(pn),
        );
        rows.push(Row {
            body: body.name(),
            task: task.name(),
            twin: twin.name(),
            steps,
            rounds: a.rounds,
            bsp_env_steps_per_sec: e1,
            twin_env_steps_per_sec: t1,
            playground_batch1_steps_per_sec: p1,
            ratio_1: e1 / p1,
            batch: a.envs,
            threads: a.threads,
            bsp_vec_steps_per_sec: en,
            twin_vec_steps_per_sec: tn,
            playground_batch_steps_per_sec: pn,
            ratio_batch: en / pn,
            solver_speedup: en / tn,
            playground_compile_seconds: compile,
        });
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"bench": "env-vs-playground", "results": rows})
            )?
        );
        return Ok(());
    }
    println!(
        "| task | bsp (1 env) | bsp dm_control twin (1 env) | Playground MJX (batch 1) | bsp / MJX | bsp vec {} envs, {} threads | twin vec | MJX vmapped, batch {} | bsp / MJX | bsp Playground / dm_control twin |",
        a.envs, a.threads, a.envs
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {:.0} | {:.0} | {:.0} | {:.1}x | {:.0} | {:.0} | {:.0} | {:.1}x | {:.2}x |",
            r.task,
            r.bsp_env_steps_per_sec,
            r.twin_env_steps_per_sec,
            r.playground_batch1_steps_per_sec,
            r.ratio_1,
            r.bsp_vec_steps_per_sec,
            r.twin_vec_steps_per_sec,
            r.playground_batch_steps_per_sec,
            r.ratio_batch,
            r.solver_speedup,
        );
    }
    println!(
        "(env steps per second, median of {} interleaved rounds; Playground's compile time, not counted: {})",
        a.rounds,
        rows.iter()
            .map(|r| format!(
                "{} {:.1} s / {:.1} s",
                r.task, r.playground_compile_seconds[0], r.playground_compile_seconds[1]
            ))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}
