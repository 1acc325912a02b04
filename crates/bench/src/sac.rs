//! `bsp bench sac`: SAC environment steps per second end to end (collection + one gradient step per transition)
//! on walker-stand at Stable-Baselines3's SAC defaults (`configs/sac/walker-stand.toml`: 256x256 ReLU actor and
//! twin critics, batch 256, one env), against SB3's SAC with the same numbers (`--vs-sb3`, through
//! `scripts/sb3/sac.py bench`). Both sides are timed after a warm-up past `learning_starts`, so every timed step
//! carries its update; the two alternate round by round and each figure is the median over rounds. Both use the
//! same thread count (`--threads`: bsp's `sac.threads`, torch's `set_num_threads`).
//!
//! `--model RUN` adds issue 39's model-reuse row: SAC with the observation normaliser (`sac-mlp-norm`) against the
//! same with `RUN`'s DPT as the body model imagining half of every batch (`finetune.model`, the defaults: 5000
//! one-step rollouts every 250 transitions, the reward model's steps, and the DPT's own training at
//! `--model-lr`), alternated round by round in the same process; the ratio is the model's env steps/s over
//! `sac-mlp-norm`'s (issue 39's goal: >= 0.5).
use crate::median;
use anyhow::{Result, bail};
use bsp_agents::sac::{Sac, SacRunConfig};
use bsp_core::repo_root;
use bsp_core::sb3_python;
use clap::Args;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

#[derive(Args)]
pub struct SacBenchArgs {
    /// Also run Stable-Baselines3 (needs the venv of scripts/sb3/setup_venv.sh) and print the ratio.
    #[arg(long)]
    vs_sb3: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Timed environment steps per round (each with its gradient step).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Steps past learning_starts before the clock starts.
    #[arg(long, default_value_t = 200)]
    warmup: usize,
    /// Timed rounds; medians are reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Threads on both sides.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Python with stable-baselines3 (default .cache/sb3-venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
    /// A walker pretraining run (`bsp pretrain --body walker`): also time SAC with its DPT as the body model
    /// against sac-mlp-norm.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The body model's learning rate on the task's transitions (`finetune.model_lr`; body-reuse's model arms).
    #[arg(long, default_value = "3e-4")]
    model_lr: String,
}

#[derive(serde::Serialize)]
struct ModelReport {
    run: String,
    model_lr: String,
    norm_sps: f64,
    norm_rounds: Vec<f64>,
    model_sps: f64,
    model_rounds: Vec<f64>,
    /// model_sps / norm_sps.
    ratio: f64,
}

#[derive(serde::Serialize)]
struct Report {
    config: &'static str,
    threads: usize,
    steps: usize,
    rounds: usize,
    bsp_sps: f64,
    bsp_rounds: Vec<f64>,
    sb3_sps: Option<f64>,
    sb3_rounds: Vec<f64>,
    ratio_vs_sb3: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    model: Option<ModelReport>,
}

fn config(args: &SacBenchArgs, extra: &[String]) -> Result<SacRunConfig> {
    let preset =
        bsp_agents::presets::preset("sac", "walker-stand").expect("walker-stand SAC preset");
    let mut sets = vec![
        format!("total_steps={}", 1_000_000),
        format!("sac.threads={}", args.threads),
        "sac.log_every=1".into(),
        "eval.episodes=1".into(),
    ];
    sets.extend(extra.iter().cloned());
    Ok(SacRunConfig::parse(preset, &sets)?)
}

/// sac-mlp-norm's configuration and the same with `run`'s body model.
fn model_configs(
    args: &SacBenchArgs,
    run: &std::path::Path,
) -> Result<(SacRunConfig, SacRunConfig)> {
    let norm = vec!["sac.obs_norm=true".to_string()];
    let mut model = norm.clone();
    model.push(format!("finetune.model={:?}", run.display().to_string()));
    model.push(format!("finetune.model_lr={}", args.model_lr));
    Ok((config(args, &norm)?, config(args, &model)?))
}

fn bsp_sps(cfg: &SacRunConfig, args: &SacBenchArgs) -> Result<f64> {
    let mut sac = Sac::new(cfg.clone(), None)?;
    while sac.transitions < cfg.sac.learning_starts + args.warmup {
        sac.iterate()?;
    }
    let (s0, start) = (sac.steps, Instant::now());
    while sac.steps < s0 + args.steps {
        sac.iterate()?;
    }
    Ok((sac.steps - s0) as f64 / start.elapsed().as_secs_f64())
}

fn sb3_sps(python: &PathBuf, cfg: &SacRunConfig, args: &SacBenchArgs) -> Result<f64> {
    let s = &cfg.sac;
    let mut cmd = Command::new(python);
    cmd.arg(repo_root().join("scripts/sb3/sac.py"))
        .arg("bench")
        .args(["--task", &cfg.env.task])
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--threads", &args.threads.to_string()])
        .args(["--batch-size", &s.batch_size.to_string()])
        .args(["--learning-starts", &s.learning_starts.to_string()])
        .args(["--utd", &s.utd.to_string()])
        .arg("--hidden")
        .args(cfg.actor.mlp.hidden.iter().map(|h| h.to_string()));
    crate::ppo::sb3_output_sps(cmd, python, "SB3 SAC benchmark")
}

pub fn bench_sac(args: SacBenchArgs) -> Result<()> {
    anyhow::ensure!(
        args.rounds >= 1 && args.steps >= 1 && args.threads >= 1,
        "need --rounds, --steps and --threads >= 1"
    );
    let python = sb3_python(args.python.as_deref());
    if args.vs_sb3 && !python.exists() {
        bail!(
            "{} not found: run `bash scripts/sb3/setup_venv.sh` (installs torch + stable-baselines3, ~6 GB) first",
            python.display()
        );
    }
    let cfg = config(&args, &[])?;
    let models = args
        .model
        .as_ref()
        .map(|run| model_configs(&args, run))
        .transpose()?;
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    let (mut norm, mut model) = (Vec::new(), Vec::new());
    for round in 0..args.rounds {
        ours.push(bsp_sps(&cfg, &args)?);
        if let Some((n, m)) = &models {
            norm.push(bsp_sps(n, &args)?);
            model.push(bsp_sps(m, &args)?);
            if !args.json {
                eprintln!(
                    "round {}: sac-mlp-norm {:.1} steps/s, with the body model {:.1} steps/s",
                    round + 1,
                    norm[round],
                    model[round]
                );
            }
        }
        if args.vs_sb3 {
            theirs.push(sb3_sps(&python, &cfg, &args)?);
        }
        if !args.json {
            eprintln!(
                "round {}: bsp {:.1} steps/s{}",
                round + 1,
                ours[round],
                theirs
                    .get(round)
                    .map_or(String::new(), |s| format!(", SB3 {s:.1} steps/s"))
            );
        }
    }
    let b = median(ours.clone());
    let s = (!theirs.is_empty()).then(|| median(theirs.clone()));
    let report = Report {
        config: "walker-stand, SB3 SAC defaults (256x256, batch 256, 1 env, 1 gradient step per step)",
        threads: args.threads,
        steps: args.steps,
        rounds: args.rounds,
        bsp_sps: b,
        bsp_rounds: ours,
        sb3_sps: s,
        sb3_rounds: theirs,
        ratio_vs_sb3: s.map(|s| b / s),
        model: args.model.as_ref().map(|run| {
            let (n, m) = (median(norm.clone()), median(model.clone()));
            ModelReport {
                run: run.display().to_string(),
                model_lr: args.model_lr.clone(),
                norm_sps: n,
                norm_rounds: norm.clone(),
                model_sps: m,
                model_rounds: model.clone(),
                ratio: m / n,
            }
        }),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "SAC walker-stand, {} threads: bsp {:.1} env steps/s{}",
            args.threads,
            b,
            match s {
                Some(s) => format!(", SB3 {s:.1} env steps/s, ratio {:.2}x", b / s),
                None => String::new(),
            }
        );
        if let Some(m) = &report.model {
            println!(
                "SAC walker-stand with the observation normaliser, {} threads: {:.1} env steps/s; with the body \
                 model imagining half of each batch (finetune.model_lr = {}): {:.1} env steps/s, ratio {:.2}x",
                args.threads, m.norm_sps, m.model_lr, m.model_sps, m.ratio
            );
        }
    }
    Ok(())
}
