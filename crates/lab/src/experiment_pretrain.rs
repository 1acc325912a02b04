//! `bsp experiment pretrain-explorers` (spec 5.1): PPO vs DDPG as the curiosity agent of stage 1 on walker and
//! humanoid, and on walker the random-action control, each a `bsp pretrain` run of its own in
//! `runs/experiments/pretrain-explorers/<body>-<algo>-seedS` (unfinished runs are resumed from their checkpoint,
//! finished ones kept if their configuration is this invocation's). Results in `results/pretrain-explorers/`.
use crate::experiment::ExperimentArgs;
use crate::jobs::{Job, run_jobs};
use anyhow::{Context, Result};
use bsp_pipeline::pretrain::{Algo, PretrainConfig, RoundMetrics, resolve};
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::path::{Path, PathBuf};

const NAME: &str = "pretrain-explorers";
/// Environment steps per run: 20 rounds of 8 envs x 1000 steps (2,000 DPT updates of 64 windows at the presets).
const STEPS: usize = 160_000;

/// (body, algo, variant name, the variant's overrides of the preset) of a cell.
pub(crate) type Cell = (&'static str, Algo, &'static str, &'static [&'static str]);

/// Every cell.
const CELLS: [Cell; 8] = [
    WALKER_PPO,
    (
        "walker",
        Algo::Random,
        "random-gaussian",
        &["random.actions=\"gaussian\""],
    ),
    (
        "walker",
        Algo::Random,
        "random-uniform",
        &["random.actions=\"uniform\""],
    ),
    ("walker", Algo::Ddpg, "ddpg", &[]),
    // SB3's DDPG: one update of 256 per environment step (8,000 per round).
    (
        "walker",
        Algo::Ddpg,
        "ddpg-sb3",
        &["ddpg.updates_per_round=8000", "ddpg.batch_size=256"],
    ),
    HUMANOID_PPO,
    (
        "humanoid",
        Algo::Random,
        "random-gaussian",
        &["random.actions=\"gaussian\""],
    ),
    ("humanoid", Algo::Ddpg, "ddpg", &[]),
];

/// The `bsp pretrain` run of `cell` and `seed` at `steps` environment steps with the user's `user_sets`: its
/// directory (`root/pretrain-explorers/<body>-<variant>-seedS`, absolute), configuration, overrides and rounds.
/// finetune-walker's pretrained backbones are the walker-ppo runs of this experiment.
pub(crate) fn cell_run(
    root: &Path,
    cell: Cell,
    seed: u64,
    steps: usize,
    user_sets: &[String],
) -> Result<(PathBuf, PretrainConfig, Vec<String>, usize)> {
    let (body, algo, variant, extra) = cell;
    let extra: Vec<String> = extra.iter().map(|x| x.to_string()).collect();
    body_run(root, body, algo, variant, &extra, seed, steps, user_sets)
}

/// [`cell_run`] of the cell (`body`, `algo`, `variant`, `extra`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn body_run(
    root: &Path,
    body: &str,
    algo: Algo,
    variant: &str,
    extra: &[String],
    seed: u64,
    steps: usize,
    user_sets: &[String],
) -> Result<(PathBuf, PretrainConfig, Vec<String>, usize)> {
    // One thread per run for everything: runs go two at a time on this machine's two cores, and a run's numbers
    // depend on its thread count, so it is fixed whatever --jobs says.
    let mut sets = vec![
        format!("seed={seed}"),
        "collect.threads=1".to_string(),
        "dpt_train.threads=1".to_string(),
    ];
    sets.extend(extra.iter().cloned());
    let rounds = steps.div_ceil(resolve(body, algo, None, &sets)?.steps_per_round());
    sets.push(format!("rounds={rounds}"));
    sets.extend(user_sets.iter().cloned());
    let want = resolve(body, algo, None, &sets)?;
    let dir = root.join(NAME).join(format!("{body}-{variant}-seed{seed}"));
    Ok((std::path::absolute(&dir)?, want, sets, rounds))
}

/// The walker PPO-curiosity cell (finetune-walker's pretraining).
pub(crate) const WALKER_PPO: Cell = ("walker", Algo::Ppo, "ppo", &[]);

/// The humanoid PPO-curiosity cell (ddpg-divergence's humanoid backbones).
pub(crate) const HUMANOID_PPO: Cell = ("humanoid", Algo::Ppo, "ppo", &[]);

/// The cells `--cells` selects, in its order (all without it); an unknown name is an error listing the known ones.
fn selected(args: &ExperimentArgs) -> Result<Vec<Cell>> {
    let name = |c: &Cell| format!("{}-{}", c.0, c.2);
    if args.cells.is_empty() {
        return Ok(CELLS.to_vec());
    }
    // In the order given: the runs go in that order.
    args.cells
        .iter()
        .map(|want| {
            CELLS
                .iter()
                .find(|c| &name(c) == want)
                .copied()
                .with_context(|| {
                    format!(
                        "unknown cell {want:?}; the cells: {}",
                        CELLS.iter().map(name).collect::<Vec<_>>().join(", ")
                    )
                })
        })
        .collect()
}

/// The `bsp pretrain` job of `dir` for configuration `want` (`sets` applied to the `variant` explorer's preset):
/// None when a finished run with that configuration is there; a resume when an unfinished one has a checkpoint;
/// a fresh run otherwise. A run of another configuration is an error.
pub(crate) fn pretrain_job(
    dir: &Path,
    want: &PretrainConfig,
    variant: &str,
    sets: &[String],
    label: String,
    rounds: usize,
) -> Result<Option<Job>> {
    let mut a: Vec<String> = vec!["pretrain".into(), "--log".into()];
    if dir.join("config.toml").exists() {
        crate::jobs::check_recorded(dir, want, |t| PretrainConfig::parse(t, &[]))?;
        if dir.join("buffer.json").exists() {
            println!("{label}: done earlier, kept");
            return Ok(None);
        }
        if dir.join("checkpoints").join("latest").exists() {
            println!("{label}: unfinished, resuming from its checkpoint");
            a.extend(["--resume".into(), dir.display().to_string()]);
        }
        // Else it ended before its first checkpoint: `bsp pretrain --out` starts it again in place (it refuses a
        // directory bsp did not make).
    } else {
        bsp_core::rundir::check_ours(dir, "pretrain")?;
    }
    if a.len() == 2 {
        a.extend([
            "--body".into(),
            want.env.task.clone(),
            "--algo".into(),
            variant.into(),
        ]);
        a.extend(["--out".into(), dir.display().to_string()]);
        for s in sets {
            a.extend(["--set".into(), s.clone()]);
        }
    }
    let log = crate::experiment::log_beside(dir);
    Ok(Some(Job {
        program: None,
        label,
        log,
        dir: dir.to_path_buf(),
        args: a,
        total: rounds as u64,
    }))
}

pub(crate) fn read_metrics(dir: &Path) -> Result<Vec<RoundMetrics>> {
    let p = dir.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).with_context(|| format!("corrupt line in {}", p.display()))
        })
        .collect()
}

pub(crate) fn rounds_done(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .map(|t| t.lines().count() as u64)
        .unwrap_or(0)
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    let seeds = args.seeds.unwrap_or(3);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    anyhow::ensure!(
        args.sitting_seeds.is_none() && args.sac_sets.is_empty() && args.ppo_sets.is_empty(),
        "{NAME} takes --seeds, --steps, --cells, --set (the pretraining runs'), --jobs and --collect-only"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let runs = args.runs.join(NAME);
    std::fs::create_dir_all(&runs)?;
    let runs = runs.canonicalize()?;
    let mut jobs = Vec::new();
    let mut rounds = 0;
    let cells = selected(args)?;
    for &cell in &cells {
        for seed in 0..seeds {
            let (dir, want, sets, r) = cell_run(&args.runs, cell, seed, steps, &args.sets)?;
            rounds = r;
            if args.collect_only {
                continue;
            }
            let label = format!("{} {} seed {seed}", cell.0, cell.2);
            jobs.extend(pretrain_job(
                &dir,
                &want,
                cell.1.name(),
                &sets,
                label,
                rounds,
            )?);
        }
    }
    run_jobs(NAME, "rounds", jobs, args.jobs, rounds_done)?;
    aggregate(args, &cells, &runs, seeds, steps, rounds)
}

fn cell_of(cells: &[Cell], body: &str, variant: &str) -> Cell {
    *cells
        .iter()
        .find(|c| c.0 == body && c.2 == variant)
        .expect("a selected cell")
}

/// A run's rounds as a committed per-seed CSV holds them (each metric at the CSV's precision, read back), so that a
/// seed gives the same results whether it is read from its run directory or carried from its committed CSV.
fn at_csv_precision(m: &RoundMetrics) -> RoundMetrics {
    let p = crate::experiment::at_precision;
    let mut m = m.clone();
    for x in [
        &mut m.mlm_loss_train,
        &mut m.mlm_loss_heldout,
        &mut m.next_state_error_heldout,
        &mut m.copy_last_error_heldout,
        &mut m.next_state_k_heldout,
        &mut m.copy_last_k_heldout,
        &mut m.intrinsic_mean,
        &mut m.intrinsic_std,
        &mut m.action_saturation,
    ] {
        *x = p(*x, 5);
    }
    m.coverage_knn_entropy = p(m.coverage_knn_entropy, 4);
    for k in ["explained_variance", "grad_norm"] {
        if let Some(v) = m.agent[k].as_f64() {
            m.agent[k] = serde_json::json!(p(v, 4));
        }
    }
    m.seconds.total = p(m.seconds.total, 1);
    m
}

/// A committed per-seed CSV's rounds (the columns [`aggregate`] writes; what it does not write stays empty).
fn read_committed_rounds(path: &Path) -> Result<Vec<RoundMetrics>> {
    crate::experiment::csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 22, "{}: malformed line {l:?}", path.display());
        let x = |i: usize| -> Result<f64> { Ok(f[i].parse::<f64>()?) };
        let n = |i: usize| -> Result<usize> { Ok(f[i].parse::<usize>()?) };
        let agent = |i: usize| -> Result<serde_json::Value> {
            let v = x(i)?;
            Ok(if v.is_nan() {
                serde_json::Value::Null
            } else {
                serde_json::json!(v)
            })
        };
        Ok(RoundMetrics {
            round: n(3)?,
            step: n(4)?,
            dpt_updates: n(5)?,
            mlm_loss_train: x(6)?,
            dpt_loss_train: f64::NAN,
            mlm_loss_heldout: x(7)?,
            next_state_error_heldout: x(8)?,
            copy_last_error_heldout: x(9)?,
            next_state_k_heldout: x(10)?,
            copy_last_k_heldout: x(11)?,
            intrinsic_mean: x(12)?,
            intrinsic_std: x(13)?,
            intrinsic_max: f64::NAN,
            task_mix: Default::default(),
            truncations: [
                ("dead_end", n(18)?),
                ("time_limit", n(19)?),
                ("round_end", n(20)?),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
            action_saturation: x(14)?,
            coverage_knn_entropy: x(15)?,
            buffer_transitions: 0,
            buffer_episodes: 0,
            buffer_evicted: 0,
            agent: serde_json::json!({ "explained_variance": agent(16)?, "grad_norm": agent(17)? }),
            seconds: bsp_pipeline::pretrain::Seconds {
                total: x(21)?,
                ..Default::default()
            },
        })
    })
}

/// A seed's rounds and its configuration file: from its run directory when it finished, else the seed an earlier
/// sitting committed (`<body>-<variant>-seedS.csv`) when the committed `config-<body>-<variant>.toml` is this
/// invocation's configuration (seed aside).
fn seed_metrics(
    args: &ExperimentArgs,
    cell: Cell,
    seed: u64,
    steps: usize,
    dir: &Path,
) -> Result<(Vec<RoundMetrics>, PathBuf)> {
    if dir.join("buffer.json").exists() {
        let ms = read_metrics(dir)?.iter().map(at_csv_precision).collect();
        return Ok((ms, dir.join("config.toml")));
    }
    let (body, _, variant, _) = cell;
    let old = args.results.join(NAME);
    let config = old.join(format!("config-{body}-{variant}.toml"));
    let mut want = cell_run(&args.runs, cell, seed, steps, &args.sets)?.1;
    want.seed = 0;
    let same = std::fs::read_to_string(&config)
        .ok()
        .and_then(|t| PretrainConfig::parse(&t, &[]).ok())
        .is_some_and(|mut c| {
            c.seed = 0;
            c == want
        });
    let csv = old.join(format!("{body}-{variant}-seed{seed}.csv"));
    anyhow::ensure!(
        same && csv.exists(),
        "{body}-{variant} seed {seed}: no finished run directory ({}) and no committed seed of this configuration \
         in {}",
        dir.display(),
        old.display()
    );
    Ok((read_committed_rounds(&csv)?, config))
}

/// One metric of a round, by name.
fn metric(m: &RoundMetrics, name: &str) -> f64 {
    match name {
        "intrinsic_mean" => m.intrinsic_mean,
        "mlm_loss_train" => m.mlm_loss_train,
        "mlm_loss_heldout" => m.mlm_loss_heldout,
        "next_state_error_heldout" => m.next_state_error_heldout,
        "next_state_ratio" => m.next_state_error_heldout / m.copy_last_error_heldout,
        "k_step_ratio" => m.next_state_k_heldout / m.copy_last_k_heldout,
        "explained_variance" => m.agent["explained_variance"].as_f64().unwrap_or(f64::NAN),
        "grad_norm" => m.agent["grad_norm"].as_f64().unwrap_or(f64::NAN),
        "action_saturation" => m.action_saturation,
        "coverage_knn_entropy" => m.coverage_knn_entropy,
        _ => unreachable!("known metric"),
    }
}

/// (file stem, metric, title, y axis) of every plot, each drawn per body.
const PLOTS: [(&str, &str, &str, &str); 9] = [
    (
        "intrinsic",
        "intrinsic_mean",
        "intrinsic reward = DPT next-state error on the agent's own transitions (Figure 4)",
        "mean raw intrinsic reward per transition",
    ),
    (
        "mlm_loss",
        "mlm_loss_train",
        "DPT masked-reconstruction loss (train batches)",
        "MLM loss",
    ),
    (
        "mlm_loss_heldout",
        "mlm_loss_heldout",
        "DPT masked-reconstruction loss on held-out random-policy data",
        "MLM loss",
    ),
    (
        "heldout_next_state",
        "next_state_ratio",
        "held-out 1-step next-state error / copy-last",
        "error in units of copy-last",
    ),
    (
        "heldout_k_step",
        "k_step_ratio",
        "held-out k-step open-loop next-state error / copy-last at k",
        "error in units of copy-last",
    ),
    (
        "action_saturation",
        "action_saturation",
        "share of action components with |a| >= 0.99 (Figure 5)",
        "saturated fraction",
    ),
    (
        "coverage",
        "coverage_knn_entropy",
        "state coverage: k-NN entropy of the round's states",
        "entropy estimate (nats)",
    ),
    (
        "explained_variance",
        "explained_variance",
        "PPO explorer: explained variance of its value function",
        "explained variance",
    ),
    (
        "grad_norm",
        "grad_norm",
        "PPO explorer: gradient norm before clipping",
        "global grad norm",
    ),
];

fn aggregate(
    args: &ExperimentArgs,
    cells: &[Cell],
    runs: &Path,
    seeds: u64,
    steps: usize,
    rounds: usize,
) -> Result<()> {
    let mut command = format!("bsp experiment {NAME} --seeds {seeds} --steps {steps}");
    if !args.cells.is_empty() {
        command.push_str(&format!(" --cells {}", args.cells.join(",")));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut long = String::from(
        "body,variant,seed,round,step,dpt_updates,mlm_loss_train,mlm_loss_heldout,next_state_error_heldout,\
         copy_last_error_heldout,next_state_k_heldout,copy_last_k_heldout,intrinsic_mean,intrinsic_std,\
         action_saturation,coverage_knn_entropy,explained_variance,grad_norm,dead_end,time_limit,round_end,seconds\n",
    );
    // (body, variant) -> per seed metrics
    let mut all: Vec<(&str, &str, Vec<Vec<RoundMetrics>>)> = Vec::new();
    for &(body, _, variant, _) in cells {
        let mut per = Vec::new();
        for seed in 0..seeds {
            let dir = runs.join(format!("{body}-{variant}-seed{seed}"));
            let (ms, config) =
                seed_metrics(args, cell_of(cells, body, variant), seed, steps, &dir)?;
            anyhow::ensure!(
                ms.len() == rounds,
                "{} has {} of {rounds} rounds",
                dir.display(),
                ms.len()
            );
            let mut csv = String::from(long.lines().next().unwrap_or_default());
            csv.push('\n');
            for m in &ms {
                let row = format!(
                    "{body},{variant},{seed},{},{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{},{},{},{:.1}\n",
                    m.round,
                    m.step,
                    m.dpt_updates,
                    m.mlm_loss_train,
                    m.mlm_loss_heldout,
                    m.next_state_error_heldout,
                    m.copy_last_error_heldout,
                    m.next_state_k_heldout,
                    m.copy_last_k_heldout,
                    m.intrinsic_mean,
                    m.intrinsic_std,
                    m.action_saturation,
                    m.coverage_knn_entropy,
                    metric(m, "explained_variance"),
                    metric(m, "grad_norm"),
                    m.truncations["dead_end"],
                    m.truncations["time_limit"],
                    m.truncations["round_end"],
                    m.seconds.total
                );
                csv.push_str(&row);
                long.push_str(&row);
            }
            std::fs::write(out.join(format!("{body}-{variant}-seed{seed}.csv")), csv)?;
            if seed == 0 {
                std::fs::copy(&config, out.join(format!("config-{body}-{variant}.toml")))?;
            }
            per.push(ms);
        }
        all.push((body, variant, per));
    }
    std::fs::write(out.join("rounds.csv"), long)?;
    let entries_of =
        |per: &[Vec<RoundMetrics>], body: &str, variant: &str, name: &str| -> Vec<Entry> {
            (0..rounds)
                .map(|r| {
                    Entry::new(
                        body,
                        variant,
                        per[0][r].step,
                        per.iter().map(|ms| metric(&ms[r], name)).collect(),
                    )
                })
                .collect()
        };
    let mut summary = Vec::new();
    for (body, variant, per) in &all {
        summary.extend(entries_of(per, body, variant, "next_state_ratio"));
    }
    write_summary(&out, NAME, &command, &summary)?;
    for (stem, name, title, y) in PLOTS {
        for body in ["walker", "humanoid"] {
            let curves: Vec<Curve> = all
                .iter()
                .filter(|(b, _, _)| *b == body)
                .filter(|(_, v, _)| {
                    !matches!(name, "explained_variance" | "grad_norm") || *v == "ppo"
                })
                .map(|(b, v, per)| {
                    let e = entries_of(per, b, v, name);
                    let refs: Vec<&Entry> = e.iter().collect();
                    Curve::from_entries(v, &refs, true)
                })
                .collect();
            if curves.is_empty() {
                continue;
            }
            plot(
                &out.join(format!("{stem}_{body}")),
                &format!("{body}: {title}"),
                y,
                &curves,
            )?;
        }
    }
    // The table of final values.
    let mut table = String::from(
        "| body | explorer | 1-step error / copy-last | k-step / copy-last | 1-step error | copy-last | held-out MLM \
         loss | intrinsic reward (raw) | saturation | coverage (nats) | PPO explained variance | dead-end truncations |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (body, variant, per) in &all {
        let f = |name: &str| {
            let e = Entry::new(
                body,
                variant,
                steps,
                per.iter()
                    .map(|ms| metric(ms.last().unwrap(), name))
                    .collect(),
            );
            if e.iqm.is_nan() {
                return "-".to_string();
            }
            format!("{:.3} [{:.3}, {:.3}]", e.iqm, e.ci95[0], e.ci95[1])
        };
        let copy = per
            .iter()
            .map(|ms| ms.last().unwrap().copy_last_error_heldout)
            .sum::<f64>()
            / per.len() as f64;
        let dead: usize = per
            .iter()
            .flat_map(|ms| ms.iter().map(|m| m.truncations["dead_end"]))
            .sum();
        table.push_str(&format!(
            "| {body} | {variant} | {} | {} | {} | {copy:.2} | {} | {} | {} | {} | {} | {dead} |\n",
            f("next_state_ratio"),
            f("k_step_ratio"),
            f("next_state_error_heldout"),
            f("mlm_loss_heldout"),
            f("intrinsic_mean"),
            f("action_saturation"),
            f("coverage_knn_entropy"),
            f("explained_variance"),
        ));
    }
    // The probe and the random control as the first cell's seed 0 recorded them (copied into the results).
    let first = all
        .first()
        .and_then(|(b, v, _)| {
            let text = std::fs::read_to_string(out.join(format!("config-{b}-{v}.toml"))).ok()?;
            PretrainConfig::parse(&text, &[]).ok()
        })
        .context("no recorded configuration to describe")?;
    let (k, knn, states) = (first.probe.k, first.probe.knn, first.probe.coverage_states);
    let std = first.ppo.log_std_init.exp();
    let readme = format!(
        "# {NAME}\n\nSpec 5.1 and issue 15: the curiosity agent of stage 1 (`bsp pretrain`: PPO, DDPG at the \
         preset's budget and at SB3's setting) against the random-action controls (`random-gaussian`: PPO's initial \
         action distribution, N(0, {std:.3}^2) clipped; `random-uniform`: uniform in the bounds); {seeds} seeds each, {rounds} \
         rounds = {steps} environment steps and {} DPT updates per run (presets `configs/pretrain/<body>.toml`; \
         resolved: `config-<body>-<variant>.toml`).\n\n\
         Command: `{command}`\n\nFinal round, IQM over seeds (with {seeds} seeds the IQM is the mean) and 95% \
         bootstrap interval:\n\n{table}\n\
         Held-out next-state error: squared error of the DPT's next-state query on fixed random-policy (uniform) \
         windows of the body (`probe` section; the same windows for every run of a body), summed over dimensions in \
         units of that set's per-dimension std; `copy-last` predicts no change; k-step: {k} steps open loop (the \
         model's predictions fed back, true actions), against copy-last at {k} steps. Coverage: Kozachenko-Leonenko \
         k-NN (k = {knn}) entropy estimate of {states} states sampled from each round's, standardised by the held-out set's \
         statistics.\n\n\
         Files: `<body>-<variant>-seedS.csv` (every round of every run), `rounds.csv` (all, long format), \
         `summary.json` (held-out 1-step next-state error in units of copy-last per body x variant x round), plots \
         `<metric>_<body>.png/.svg` (IQM over seeds with the 95% band, thin lines: seeds): `intrinsic` (Figure 4), \
         `action_saturation` (Figure 5), `heldout_next_state`, `heldout_k_step` (the scaling curves against \
         reward-free steps, the DPT updates growing with them), `mlm_loss`, `mlm_loss_heldout`, `coverage`, and the \
         PPO explorer's `explained_variance` and `grad_norm`.\n",
        all[0].2[0].last().map_or(0, |m| m.dpt_updates)
    );
    let out = staged.commit(readme)?;
    println!("{NAME}: results in {}", out.display());
    Ok(())
}
