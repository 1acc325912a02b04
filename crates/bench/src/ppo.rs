//! `bsp bench ppo`: PPO environment steps per second end to end (collection + updates), against Stable-Baselines3
//! on the same task with the same hyperparameters (`--vs-sb3`), plus the DPT actor's speed.
//!
//! Two configurations are timed: `preset` (the walker-stand preset: 16 envs x 256 steps, minibatch 256, 256x256
//! ReLU actor and critic, observation and reward normalisation) and `sb3-defaults` (SB3's PPO defaults: 1 env,
//! 2048 steps, minibatch 64, 64x64 tanh, no normalisation). SB3 runs the same numbers through
//! `scripts/sb3/ppo_bench.py` (DummyVecEnv, VecNormalize where normalising) in its own process; the two sides
//! alternate round by round and each figure is the median over rounds. Only training is timed (not set-up). The
//! preset's target-KL stop is off on both sides, so every iteration does its full epochs x minibatches.
use crate::median;
use anyhow::{Context, Result, bail};
use bsp_agents::{Ppo, RunConfig};
use bsp_core::repo_root;
use clap::Args;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

#[derive(Args)]
pub struct PpoBenchArgs {
    /// Also run Stable-Baselines3 (needs the venv of scripts/sb3/setup_venv.sh) and print the ratio.
    #[arg(long)]
    vs_sb3: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Environment steps per timed run (rounded up to whole rollouts).
    #[arg(long, default_value_t = 20480)]
    steps: usize,
    /// Steps of the single timed run of the DPT actor.
    #[arg(long, default_value_t = 4096)]
    dpt_steps: usize,
    /// Timed rounds; medians are reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Python with stable-baselines3 (default .cache/sb3-venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
}

#[derive(serde::Serialize)]
struct Row {
    config: &'static str,
    actor: &'static str,
    engine: &'static str,
    bsp_sps: f64,
    sb3_sps: Option<f64>,
    ratio_vs_sb3: Option<f64>,
}

fn config(name: &str, steps: usize, dpt: bool, engine: &str) -> Result<RunConfig> {
    let preset = bsp_agents::presets::preset("ppo", "walker-stand").expect("walker-stand preset");
    // No target-KL stop: both sides do the full epochs x minibatches of work every iteration.
    let mut sets = vec![
        format!("total_steps={steps}"),
        "eval.episodes=1".into(),
        "ppo.target_kl=none".into(),
        format!("ppo.engine=\"{engine}\""),
    ];
    if name == "sb3-defaults" {
        sets.extend(
            [
                "ppo.n_envs=1",
                "ppo.n_steps=2048",
                "ppo.minibatch_size=64",
                "ppo.obs_norm=false",
                "ppo.reward_norm=false",
                "ppo.log_std_init=0.0",
                "actor.mlp.hidden=[64,64]",
                "actor.mlp.activation=\"tanh\"",
                "critic.hidden=[64,64]",
                "critic.activation=\"tanh\"",
            ]
            .map(String::from),
        );
    }
    if dpt {
        sets.push("actor.kind=\"dpt\"".into());
    }
    Ok(RunConfig::parse(preset, &sets)?)
}

/// Steps per second of `cfg` trained to `total_steps` (training only).
fn bsp_sps(cfg: RunConfig) -> Result<f64> {
    let mut ppo = Ppo::new(cfg, burn::tensor::Device::flex().autodiff(), None)?;
    let start = Instant::now();
    while ppo.steps < ppo.cfg.total_steps {
        ppo.iterate()?;
    }
    Ok(ppo.steps as f64 / start.elapsed().as_secs_f64())
}

fn sb3_sps(python: &PathBuf, cfg: &RunConfig) -> Result<f64> {
    let p = &cfg.ppo;
    let hidden: Vec<String> = cfg.actor.mlp.hidden.iter().map(|h| h.to_string()).collect();
    let act = match cfg.actor.mlp.activation {
        bsp_agents::burn_nets::Activation::Relu => "relu",
        bsp_agents::burn_nets::Activation::Tanh => "tanh",
    };
    let mut cmd = Command::new(python);
    cmd.arg(repo_root().join("scripts/sb3/ppo_bench.py")).args([
        "--task".into(),
        cfg.env.task.clone(),
        "--steps".into(),
        cfg.total_steps.to_string(),
        "--n-envs".into(),
        p.n_envs.to_string(),
        "--n-steps".into(),
        p.n_steps.to_string(),
        "--batch-size".into(),
        p.minibatch_size.to_string(),
        "--epochs".into(),
        p.epochs.to_string(),
        "--lr".into(),
        p.lr.to_string(),
        "--gamma".into(),
        p.gamma.to_string(),
        "--gae-lambda".into(),
        p.gae_lambda.to_string(),
        "--clip-range".into(),
        p.clip_range.to_string(),
        "--ent-coef".into(),
        p.ent_coef.to_string(),
        "--vf-coef".into(),
        p.vf_coef.to_string(),
        "--max-grad-norm".into(),
        p.max_grad_norm.to_string(),
        "--hidden".into(),
        hidden.join(","),
        "--activation".into(),
        act.into(),
        "--log-std-init".into(),
        p.log_std_init.to_string(),
    ]);
    if p.obs_norm {
        cmd.arg("--norm-obs");
    }
    if p.reward_norm {
        cmd.arg("--norm-reward");
    }
    sb3_output_sps(cmd, python, "SB3 benchmark")
}

/// The Python of the venv made by scripts/sb3/setup_venv.sh (torch + stable-baselines3), unless one is given.
/// Runs an SB3 benchmark script (`cmd`, through `python`) and reads `sps` from the JSON line it prints last;
/// `what` names it in errors.
pub fn sb3_output_sps(mut cmd: Command, python: &PathBuf, what: &str) -> Result<f64> {
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {}", python.display()))?;
    if !out.status.success() {
        bail!(
            "{what} failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .last()
        .with_context(|| format!("{what} printed nothing"))?;
    let v: serde_json::Value =
        serde_json::from_str(line).with_context(|| format!("{what} output is not JSON"))?;
    v["sps"].as_f64().context("SB3 output lacks sps")
}

pub fn bench_ppo(args: PpoBenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.rounds >= 1 && args.steps >= 1,
        "need rounds >= 1 and steps >= 1"
    );
    let python = bsp_core::sb3_python(args.python.as_deref());
    if args.vs_sb3 && !python.exists() {
        bail!(
            "{} not found: run `bash scripts/sb3/setup_venv.sh` (installs torch + stable-baselines3, ~6 GB) first",
            python.display()
        );
    }
    let mut rows = Vec::new();
    const ENGINES: [&str; 2] = ["tensor", "host"];
    for name in ["preset", "sb3-defaults"] {
        // Rounds alternate bsp's two engines and SB3 on the same config, so drifts of this VM's speed hit all alike.
        let cfgs: Vec<RunConfig> = ENGINES
            .iter()
            .map(|e| config(name, args.steps, false, e))
            .collect::<Result<_>>()?;
        let (mut ours, mut theirs) = (vec![Vec::new(); ENGINES.len()], Vec::new());
        for round in 0..args.rounds {
            for (k, cfg) in cfgs.iter().enumerate() {
                ours[k].push(bsp_sps(cfg.clone())?);
            }
            if args.vs_sb3 {
                theirs.push(sb3_sps(&python, &cfgs[0])?);
            }
            if !args.json {
                let b: Vec<String> = ENGINES
                    .iter()
                    .zip(&ours)
                    .map(|(e, o)| format!("bsp {e} {:.0} steps/s", o[round]))
                    .collect();
                eprintln!(
                    "{name} round {}: {}{}",
                    round + 1,
                    b.join(", "),
                    theirs
                        .get(round)
                        .map_or(String::new(), |s| format!(", SB3 {s:.0} steps/s"))
                );
            }
        }
        let s = (!theirs.is_empty()).then(|| median(theirs));
        for (engine, o) in ENGINES.iter().zip(ours) {
            let b = median(o);
            rows.push(Row {
                config: if name == "preset" {
                    "preset"
                } else {
                    "sb3-defaults"
                },
                actor: "mlp",
                engine,
                bsp_sps: b,
                sb3_sps: s,
                ratio_vs_sb3: s.map(|s| b / s),
            });
        }
    }
    // The DPT actor on each of its engines (the PPO loss on the tensor engine either way).
    for (label, dpt_engine) in [
        ("tensor, DPT on burn", "burn"),
        ("tensor, DPT on host", "host"),
    ] {
        let mut dpt = config("preset", args.dpt_steps, true, "tensor")?;
        dpt.actor.engine = match dpt_engine {
            "host" => bsp_nn::Engine::Host,
            _ => bsp_nn::Engine::Burn,
        };
        rows.push(Row {
            config: "preset",
            actor: "dpt",
            engine: label,
            bsp_sps: bsp_sps(dpt)?,
            sb3_sps: None,
            ratio_vs_sb3: None,
        });
    }
    if args.json {
        // The headline ratio: the preset with the faster engine (the host engine, where it is faster).
        let ratio = rows
            .iter()
            .filter(|r| r.config == "preset" && r.actor == "mlp")
            .max_by(|a, b| a.bsp_sps.total_cmp(&b.bsp_sps))
            .and_then(|r| r.ratio_vs_sb3);
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"task": "walker-stand", "steps": args.steps,
                "rounds": args.rounds, "ratio_vs_sb3": ratio, "rows": rows})
            )?
        );
    } else {
        println!(
            "| config | actor | engine | bsp steps/s | SB3 steps/s | ratio |\n|---|---|---|---:|---:|---:|"
        );
        for r in &rows {
            println!(
                "| {} | {} | {} | {:.0} | {} | {} |",
                r.config,
                r.actor,
                r.engine,
                r.bsp_sps,
                r.sb3_sps.map_or("-".into(), |s| format!("{s:.0}")),
                r.ratio_vs_sb3.map_or("-".into(), |s| format!("{s:.2}x"))
            );
        }
    }
    Ok(())
}
