//! `bsp experiment linear-probes` (issue 39, item 1): what each DPT output a stage-2 agent could read carries
//! ([`bsp_pipeline::linear_probe`]), pretrained against random-init, over 3 backbone seeds.
//!
//! Backbones: seed S's walker pretraining (pretrain-explorers' `walker-ppo`, 160k reward-free steps) and a
//! random-init DPT of the same architecture drawn from seed S, read through the same normaliser. Data, recorded
//! once: `sac`, 20 episodes of a trained SAC policy (body-reuse's `sac-mlp-norm` walker-run seed 0 at 100k,
//! actions sampled from its policy) and `random`, 20 episodes of uniform random actions on walker (its tasks
//! cycled). Targets: the next-state change, every walker task's reward, and on `sac` the discounted return
//! (gamma 0.99) of walker-run.
use crate::experiment::{
    ExperimentArgs, commit_results, portable_any, portable_pretrain, reading_placeholder,
    recorded_any_is, recorded_pretrain_is, run_phases,
};
use crate::experiment_pretrain::{body_run, pretrain_job};
use anyhow::{Context, Result};
use bsp_pipeline::linear_probe::{Backbone, FEATURES, Score, probes, table};
use bsp_results::seeds::csv_rows;
use bsp_results::{Entry, stage, write_summary};
use plotters::style::RGBColor;
use std::path::Path;

const NAME: &str = "linear-probes";
const SEEDS: u64 = 3;
const PRETRAIN_STEPS: usize = 160_000;
/// The trained policy whose episodes are probed: body-reuse's from-scratch baseline on walker-run, seed 0.
const POLICY: (&str, &str, u64) = ("walker-run", "sac-mlp-norm", 0);
const EPISODES: usize = 20;
const HORIZON: usize = 16;
const GAMMA: f64 = 0.99;
const DATA: [&str; 2] = ["sac", "random"];
const BACKBONES: [&str; 2] = ["pretrained", "random-init"];

/// The recorded data set `name`, recording it first if it is not there.
fn data(runs: &Path, name: &str, policy_run: &Path) -> Result<bsp_data::Dataset> {
    let dir = runs.join(NAME).join(format!("data-{name}"));
    if !dir.join(bsp_data::record::META).exists() {
        let d = match name {
            "sac" => {
                let mut sac = bsp_agents::sac::Sac::load_run(policy_run)?;
                sac.record(EPISODES, 0, true)?
            }
            _ => bsp_data::record::record_random("walker", EPISODES * 1000, 0, |_| {})?,
        };
        d.save(&dir)?;
    }
    Ok(bsp_data::Dataset::load(&dir)?)
}

fn csv_name(data: &str, backbone: &str, seed: u64) -> String {
    format!("{data}-{backbone}-seed{seed}.csv")
}

fn write_scores(path: &Path, scores: &[Score]) -> Result<()> {
    let mut csv = String::from("feature,target,r2,lambda,fit_rows,heldout_rows\n");
    for s in scores {
        csv.push_str(&format!(
            "{},{},{:.6},{:e},{},{}\n",
            s.feature, s.target, s.r2, s.lambda, s.fit_rows, s.heldout_rows
        ));
    }
    std::fs::write(path, csv).with_context(|| format!("cannot write {}", path.display()))
}

fn read_scores(path: &Path) -> Result<Vec<Score>> {
    csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 6, "{}: malformed line {l:?}", path.display());
        Ok(Score {
            feature: f[0].into(),
            target: f[1].into(),
            r2: f[2].parse()?,
            lambda: f[3].parse()?,
            fit_rows: f[4].parse()?,
            heldout_rows: f[5].parse()?,
        })
    })
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        args.tasks.is_empty()
            && args.variants.is_empty()
            && args.cells.is_empty()
            && args.sets.is_empty()
            && args.ppo_sets.is_empty()
            && args.sitting_seeds.is_none(),
        "{NAME} takes --seeds, --steps (the probed SAC policy's), --pretrain-steps, --pretrain-set, --sac-set, \
         --jobs, --runs, --results, --force and --collect-only"
    );
    let policy_steps = args.steps.unwrap_or(100_000);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let seeds = args.seeds.unwrap_or(SEEDS);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    std::fs::create_dir_all(args.runs.join(NAME))?;
    let runs = std::path::absolute(&args.runs)?;
    let pre: Vec<_> = (0..seeds)
        .map(|s| {
            body_run(
                &args.runs,
                "walker",
                bsp_pipeline::pretrain::Algo::Ppo,
                "ppo",
                &[],
                s,
                pretrain_steps,
                &args.pretrain_sets,
            )
        })
        .collect::<Result<_>>()?;
    let (task, variant, pseed) = POLICY;
    let reuse = crate::experiment_spec::ExperimentSpec::builtin("body-reuse")?;
    let policy =
        crate::experiment_spec::plan(&reuse, args, &runs, task, variant, pseed, policy_steps)?;
    let policy = (policy.dir, policy.want, policy.args);
    if !args.collect_only {
        let mut phase1 = Vec::new();
        for (s, (d, w, sets, rounds)) in pre.iter().enumerate() {
            phase1.extend(pretrain_job(
                d,
                w,
                "ppo",
                sets,
                format!("pretrain walker-ppo seed {s}"),
                *rounds,
            )?);
        }
        let phase2: Vec<_> = crate::experiment::any_job(
            &policy.0,
            &policy.1,
            format!("{task} {variant} seed {pseed} (the probed policy)"),
            policy.2.clone(),
            policy_steps,
        )?
        .into_iter()
        .collect();
        run_phases(NAME, phase1, phase2, args.jobs)?;
    }
    let command = format!(
        "bsp experiment {NAME} --seeds {seeds} --results {}",
        args.results.display()
    );
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let old = args.results.join(NAME);
    let policy_done = policy.0.join("final_eval.json").exists();
    let pt_config = out.join("config-pretrain.toml");
    let sac_config = out.join("config-policy.toml");
    let carry_ok = recorded_pretrain_is(&old.join("config-pretrain.toml"), &pre[0].1)
        && recorded_any_is(&old.join("config-policy.toml"), &policy.1);
    let mut missing = Vec::new();
    // (data, backbone, seed) -> scores
    let mut all: Vec<((String, String, u64), Vec<Score>)> = Vec::new();
    let mut datasets: Vec<(&str, Option<bsp_data::Dataset>)> = Vec::new();
    for name in DATA {
        let have = policy_done || name == "random";
        datasets.push((
            name,
            if have {
                Some(data(&runs, name, &policy.0)?)
            } else {
                None
            },
        ));
    }
    for (seed, (pdir, ..)) in pre.iter().enumerate() {
        let seed = seed as u64;
        let ready = pdir.join("buffer.json").exists();
        let pretrained = if ready {
            Some(Backbone::pretrained(pdir)?)
        } else {
            None
        };
        for (name, d) in &datasets {
            for backbone in BACKBONES {
                let file = csv_name(name, backbone, seed);
                let scores = match (&pretrained, d) {
                    (Some(p), Some(d)) => {
                        let random;
                        let b = if backbone == "pretrained" {
                            p
                        } else {
                            random = Backbone::random_like(p, seed)?;
                            &random
                        };
                        let tab = table(b, d, HORIZON, 2)?;
                        // At the CSV's precision, as a carried seed is read back: the same results either way.
                        let mut s = probes(&tab, d, GAMMA, name == &"sac", 0)?;
                        for x in &mut s {
                            x.r2 = bsp_results::seeds::at_precision(x.r2, 6);
                        }
                        Some(s)
                    }
                    _ if carry_ok && old.join(&file).exists() => {
                        Some(read_scores(&old.join(&file))?)
                    }
                    _ => None,
                };
                match scores {
                    Some(s) => {
                        write_scores(&out.join(&file), &s)?;
                        all.push(((name.to_string(), backbone.to_string(), seed), s));
                    }
                    None => missing.push(format!("{name} {backbone} seed {seed}")),
                }
            }
        }
    }
    std::fs::write(&pt_config, portable_pretrain(&pre[0].1).to_toml())?;
    std::fs::write(&sac_config, portable_any(&policy.1).to_toml())?;
    // Summary: one entry per data:target x backbone/feature, "step" the pretraining's steps.
    let mut entries = Vec::new();
    let mut tables = String::new();
    for name in DATA {
        // In the order the probes wrote them.
        let mut targets: Vec<String> = Vec::new();
        for s in all.iter().filter(|x| x.0.0 == name).flat_map(|x| &x.1) {
            if !targets.contains(&s.target) {
                targets.push(s.target.clone());
            }
        }
        if targets.is_empty() {
            continue;
        }
        tables.push_str(&format!(
            "\n### Data `{name}`\n\n| target | backbone | {} |\n|---|---|{}\n",
            FEATURES.join(" | "),
            "---:|".repeat(FEATURES.len())
        ));
        let mut panels = Vec::new();
        for target in &targets {
            let mut bars = Vec::new();
            for backbone in BACKBONES {
                let mut cells = Vec::new();
                for feature in FEATURES {
                    let per: Vec<f64> = all
                        .iter()
                        .filter(|x| x.0.0 == name && x.0.1 == backbone)
                        .filter_map(|x| {
                            x.1.iter()
                                .find(|s| s.feature == feature && &s.target == target)
                                .map(|s| s.r2)
                        })
                        .collect();
                    if per.is_empty() {
                        cells.push("-".to_string());
                        continue;
                    }
                    let e = Entry::new(
                        &format!("{name}:{target}"),
                        &format!("{backbone}/{feature}"),
                        pretrain_steps,
                        per.clone(),
                    );
                    let (lo, hi) = per
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                            (a.min(v), b.max(v))
                        });
                    cells.push(format!("{:.3} [{lo:.3}, {hi:.3}]", e.iqm));
                    bars.push((backbone, feature, e.iqm, lo, hi));
                    entries.push(e);
                }
                tables.push_str(&format!(
                    "| {target} | {backbone} | {} |\n",
                    cells.join(" | ")
                ));
            }
            panels.push((target.clone(), bars));
        }
        let labels = FEATURES.map(|f| f.replace("state+action+query", "s+a+q"));
        bsp_results::bars::panels(
            &out.join(format!("r2_{name}")),
            &format!("linear probes on `{name}`: held-out R² (IQM over seeds, min-max)"),
            (&FEATURES, &labels.each_ref().map(String::as_str)),
            &[
                ("pretrained", RGBColor(31, 119, 180)),
                ("random-init", RGBColor(255, 127, 14)),
            ],
            &panels,
        )?;
    }
    write_summary(&out, NAME, &command, &entries)?;
    let status = if missing.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: `{}` without `--collect-only` runs the rest; not probed yet: {}.",
            command.replace(" --collect-only", ""),
            missing.join("; ")
        )
    };
    let keep = reading_placeholder(&staged);
    let readme = format!(
        "# {NAME}\n\nIssue 39, item 1: closed-form ridge probes (held-out episodes; `bsp dpt linear-probe` runs \
         one) from each DPT output a stage-2 agent could read, and from the normalised observation, to the \
         next-state change (with the action as an input too), every walker task's reward for reaching the state, \
         and the discounted return (gamma {GAMMA}) of the policy's own task. Backbones: {seeds} seeds of the walker \
         pretraining (PPO curiosity, {pretrain_steps} reward-free steps; pretrain-explorers' `walker-ppo`) and a \
         random-init DPT of the same architecture from the same seed, both read through the pretraining's \
         normaliser. Windows of {HORIZON} steps, built as SAC's DPT actor builds them. Data: `sac`, {EPISODES} \
         episodes of a trained SAC policy ({task} `{variant}` seed {pseed} of body-reuse at {policy_steps} steps, actions \
         sampled from it); `random`, {EPISODES} episodes of uniform random actions on walker (tasks cycled). \
         30% of the episodes held out, a quarter of the rest chooses the ridge penalty.\n\nCommand: \
         `{command}`\n\n{status}\n\nFeatures: `obs` the normalised observation; `state` the backbone's output at the \
         current state's token; `action` at the masked newest action's token; `query` at the next-state query \
         appended to the window (newest action masked); `query-action` the query with the newest action given \
         (the row the body model predicts from; an actor cannot read it); `state+action+query` the three an agent \
         can read, concatenated.\n\n## Held-out R², IQM over backbone seeds [min, max]\n{tables}\n\
         Files: `<data>-<backbone>-seedS.csv` (feature, target, R², chosen penalty, rows), `summary.json` (task = \
         data:target, variant = backbone/feature, step = pretraining steps), `r2_<data>.png`/`.svg` (blue pretrained, orange random-init), \
         `config-pretrain.toml`, `config-policy.toml`.\n{keep}"
    );
    commit_results(staged, readme, NAME, missing.is_empty())
}
