//! finetune-walker's collection: the summary, the comparisons, the steps to each threshold and the README.
use super::*;
use bsp_results::aggregate::probability_of_improvement;

/// Steps to reach `th` per seed (None: not within the run), their median (unreached seeds count as never) and a
/// 95% bootstrap interval of the median.
fn steps_to(curves: &SeedCurves, th: f64, seed: u32) -> (Vec<Option<usize>>, f64, [f64; 2]) {
    let per: Vec<Option<usize>> = curves
        .iter()
        .map(|c| c.iter().find(|(_, r)| *r >= th).map(|(s, _)| *s))
        .collect();
    let v: Vec<f64> = per
        .iter()
        .map(|s| s.map_or(f64::INFINITY, |s| s as f64))
        .collect();
    let median = |v: &[f64]| {
        let mut w = v.to_vec();
        w.sort_by(f64::total_cmp);
        let n = w.len();
        if n % 2 == 1 {
            w[n / 2]
        } else {
            0.5 * (w[n / 2 - 1] + w[n / 2])
        }
    };
    let mut rng = RandomState::new(seed);
    let mut stats: Vec<f64> = (0..2000)
        .map(|_| {
            let s: Vec<f64> = (0..v.len()).map(|_| v[rng.below(v.len())]).collect();
            median(&s)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| stats[((q * (stats.len() - 1) as f64).round()) as usize];
    (per, median(&v), [at(0.025), at(0.975)])
}

fn steps_text(s: f64) -> String {
    if s.is_finite() {
        format!("{s:.0}")
    } else {
        "never".into()
    }
}

pub(super) fn aggregate(
    args: &ExperimentArgs,
    runs: &Path,
    cells: &[(String, String)],
    steps: usize,
    pretrain_steps: usize,
) -> Result<()> {
    let old: PathBuf = args.results.join(NAME);
    let recorded_backbones = crate::experiment::read_backbones(&old)?;
    let mut backbones = std::collections::BTreeMap::new();
    let mut command =
        format!("bsp experiment {NAME} --steps {steps} --pretrain-steps {pretrain_steps}");
    if let Some(s) = args.seeds {
        command.push_str(&format!(" --seeds {s}"));
    }
    if args.no_baseline {
        command.push_str(" --no-baseline");
    }
    for x in &args.pretrain_sets {
        command.push_str(&format!(" --pretrain-set {x}"));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    for x in &args.sac_sets {
        command.push_str(&format!(" --sac-set {x}"));
    }
    let staged = stage(&old, NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut long = String::from("task,variant,seed,step,eval_return\n");
    let mut entries = Vec::new();
    let mut present: Vec<(String, String, SeedCurves)> = Vec::new();
    let mut missing: Vec<String> = Vec::new();
    let mut eval_schedule = None;
    for task in TASKS {
        for variant in VARIANTS {
            if !applies(task, variant) || (args.no_baseline && baseline(variant)) {
                continue;
            }
            let here = cells.iter().any(|(t, v)| t == task && v == variant);
            let srcs = sources(args, runs, &old, task, variant, steps)?;
            let done = srcs.iter().filter(|s| s.is_some()).count();
            if here {
                let sitting = srcs
                    .len()
                    .min(args.sitting_seeds.unwrap_or(u64::MAX) as usize);
                anyhow::ensure!(
                    srcs[..sitting].iter().all(Option::is_some),
                    "{task} {variant}: this sitting's runs did not finish"
                );
            }
            if done < srcs.len() {
                missing.push(format!("{task} {variant} ({done} of {} seeds)", srcs.len()));
            }
            if done == 0 {
                continue;
            }
            if !here {
                println!(
                    "{task} {variant}: {done} seed(s) finished earlier, carried into the results"
                );
            }
            let want0 = portable_want(args, runs, task, variant, steps)?;
            eval_schedule.get_or_insert(want0.eval());
            let mut per_seed: SeedCurves = Vec::new();
            let mut config_written = false;
            for (seed, src) in srcs.iter().enumerate() {
                let Some(src) = *src else { continue };
                let dir = run_dir(runs, task, variant, seed as u64);
                let csv_name = format!("{task}-{variant}-seed{seed}.csv");
                let evals = match src {
                    Source::Runs => read_evals(&dir.join("eval.csv"))?,
                    Source::Carried => read_result_csv(&old.join(&csv_name))?,
                };
                if uses_pretraining(variant) {
                    let key = (task.to_string(), variant.to_string(), seed as u64);
                    let digest = match src {
                        Source::Runs => Some(crate::experiment::backbone_digest(&pretrain_dir(
                            args,
                            seed as u64,
                        )?)?),
                        Source::Carried => recorded_backbones.get(&key).cloned(),
                    };
                    if let Some(d) = digest {
                        backbones.insert(key, d);
                    }
                }
                let mut csv = String::from("step,eval_return,episode_returns\n");
                for (step, mean, eps) in &evals {
                    let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
                    csv.push_str(&format!("{step},{mean:.3},{}\n", e.join(" ")));
                    long.push_str(&format!("{task},{variant},{seed},{step},{mean:.3}\n"));
                }
                std::fs::write(out.join(&csv_name), csv)?;
                if !config_written {
                    let ext = want0.ext();
                    let name = format!("config-{task}-{variant}.{ext}");
                    let from = match src {
                        Source::Runs => dir.join(want0.run_config()),
                        Source::Carried => old.join(&name),
                    };
                    std::fs::copy(from, out.join(name))?;
                    config_written = true;
                }
                per_seed.push(evals.iter().map(|e| (e.0, e.1)).collect());
            }
            let n = per_seed.iter().map(Vec::len).min().unwrap_or(0);
            anyhow::ensure!(n > 0, "{task} {variant}: no evaluations");
            for i in 0..n {
                let step = per_seed[0][i].0;
                anyhow::ensure!(
                    per_seed.iter().all(|c| c[i].0 == step),
                    "{task} {variant}: seeds were evaluated at different steps"
                );
                entries.push(Entry::new(
                    task,
                    variant,
                    step,
                    per_seed.iter().map(|c| c[i].1).collect(),
                ));
            }
            present.push((task.to_string(), variant.to_string(), per_seed));
        }
    }
    anyhow::ensure!(!present.is_empty(), "no finished cell to report");
    if present.iter().any(|(_, v, _)| uses_pretraining(v)) {
        // The pretraining configuration of seed 0 (the run directory's `config.toml` is this same text); the
        // seeds differ only in `seed`.
        let want = pretrain_run(args, 0)?.1;
        std::fs::write(out.join("config-pretrain.toml"), want.to_toml())?;
    }
    std::fs::write(out.join("eval_curves.csv"), long)?;
    if !backbones.is_empty() {
        crate::experiment::write_backbones(&out, &backbones)?;
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    write_summary(&out, NAME, &command, &entries)?;
    let (every, episodes) = eval_schedule.unwrap_or((0, 0));
    let of = |task: &str, v: &str| -> Vec<&Entry> {
        entries
            .iter()
            .filter(|e| e.task == task && e.variant == v)
            .collect()
    };
    let fmt = |e: &Entry| format!("{:.1} [{:.1}, {:.1}]", e.iqm, e.ci95[0], e.ci95[1]);
    let mut table = String::from(
        "| task | variant | seeds | IQM at 30k | IQM at 50k | IQM at 100k | final (step) | per seed (final) |\n\
         |---|---|---:|---|---|---|---|---|\n",
    );
    let mut thresh = String::from(
        "| task | variant | threshold | seeds reaching it | steps per seed | median [95% CI] |\n|---|---|---:|---:|---|---|\n",
    );
    for task in TASKS {
        let here: Vec<&(String, String, SeedCurves)> =
            present.iter().filter(|p| p.0 == task).collect();
        if here.is_empty() {
            continue;
        }
        for (name, pick) in [
            (
                "learning_curve",
                &(|v: &str| !v.ends_with("-norm")) as &dyn Fn(&str) -> bool,
            ),
            // PPO's 2x2 backbone x normaliser.
            ("normaliser", &|v: &str| {
                v.starts_with("ppo-")
                    && (v.ends_with("-norm") || v == "ppo-pretrained" || v == "ppo-random")
            }),
            // SAC from scratch with and without the DPT arms' normaliser, beside those arms.
            ("sac_normaliser", &|v: &str| {
                matches!(
                    v,
                    "sac-mlp"
                        | "sac-mlp-norm"
                        | "sac-random"
                        | "sac-pretrained"
                        | "sac-pretrained-fresh-norm"
                )
            }),
        ] {
            let drawn: Vec<Curve> = here
                .iter()
                .filter(|p| pick(&p.1))
                .map(|p| Curve::from_entries(&p.1, &of(task, &p.1), true))
                .collect();
            // The two ablation plots only where their ablation arms ran.
            let ablation = |v: &str| v.ends_with("-norm") && pick(v);
            if name != "learning_curve" && !here.iter().any(|p| ablation(&p.1)) {
                continue;
            }
            plot(
                &out.join(format!("{name}_{task}")),
                &format!("{task}: eval return (IQM, 95% CI)"),
                &format!("eval return ({episodes} deterministic episodes)"),
                &drawn,
            )?;
        }
        for (_, v, per_seed) in &here {
            let es = of(task, v);
            let at = |k: usize| {
                es.iter()
                    .find(|e| e.step >= k)
                    .map_or("-".to_string(), |e| fmt(e))
            };
            let last = es.last().expect("entries");
            let ps: Vec<String> = last.per_seed.iter().map(|x| format!("{x:.0}")).collect();
            table.push_str(&format!(
                "| {task} | {v} | {} | {} | {} | {} | {} (step {}) | {} |\n",
                last.seeds,
                at(30_000),
                at(50_000),
                at(100_000),
                fmt(last),
                last.step,
                ps.join(", ")
            ));
            for th in thresholds(task) {
                let (per, med, ci) = steps_to(per_seed, th, th as u32);
                let reached = per.iter().filter(|s| s.is_some()).count();
                let each: Vec<String> = per
                    .iter()
                    .map(|s| s.map_or("never".into(), |s| s.to_string()))
                    .collect();
                thresh.push_str(&format!(
                    "| {task} | {v} | {th:.0} | {reached}/{} | {} | {} [{}, {}] |\n",
                    per.len(),
                    each.join(", "),
                    steps_text(med),
                    steps_text(ci[0]),
                    steps_text(ci[1])
                ));
            }
        }
    }
    // Probability of improvement at 30k, 50k, 100k (the final evaluation at or after each).
    let mut poi = String::from(
        "| task | X | Y | step | P(X > Y) [95% CI] | IQM X | IQM Y |\n|---|---|---|---:|---|---|---|\n",
    );
    let mut poi_json = Vec::new();
    for task in TASKS {
        for (x, y) in COMPARE {
            let (ex, ey) = (of(task, x), of(task, y));
            if ex.is_empty() || ey.is_empty() {
                continue;
            }
            for k in [30_000, 50_000, 100_000] {
                let (Some(a), Some(b)) = (
                    ex.iter().find(|e| e.step >= k),
                    ey.iter().find(|e| e.step >= k),
                ) else {
                    continue;
                };
                let (p, ci) = probability_of_improvement(&a.per_seed, &b.per_seed, k as u32);
                poi.push_str(&format!(
                    "| {task} | {x} | {y} | {} | {p:.2} [{:.2}, {:.2}] | {} | {} |\n",
                    a.step,
                    ci[0],
                    ci[1],
                    fmt(a),
                    fmt(b)
                ));
                poi_json.push(serde_json::json!({
                    "task": task, "x": x, "y": y, "step": a.step, "probability_of_improvement": p, "ci95": ci,
                    "iqm_x": a.iqm, "iqm_y": b.iqm,
                }));
            }
        }
    }
    bsp_core::write_atomic(
        &out.join("comparisons.json"),
        serde_json::to_string_pretty(&serde_json::json!({"probability_of_improvement": poi_json}))?
            .as_bytes(),
    )?;
    let status = if missing.is_empty() {
        "Every cell is done.".to_string()
    } else {
        format!(
            "**Partial**: {} cell(s) not complete ({}); the tables below hold the finished seeds (the `seeds` \
             column), an interval over fewer seeds than planned is wider than the final one. The same command \
             continues (finished runs are kept, unfinished ones resumed).",
            missing.len(),
            missing.join(", ")
        )
    };
    let readme = format!(
        "# {NAME}\n\nSpec 5.4 / Figure 6 with issue 17's arms, at {steps} environment steps per run, evaluated \
         every {every} steps on {episodes} deterministic episodes:\n\n\
         - `ppo-pretrained` / `ppo-random`: PPO with the DPT actor from a pretrained backbone (seed S loads `bsp \
         pretrain --body walker` seed S, {pretrain_steps} reward-free steps, pretrain-explorers' walker-ppo run) or a \
         random one, `configs/finetune/<task>.toml`; `ppo-mlp`: the same PPO configuration with the MLP actor.\n\
         - `sac-pretrained` / `sac-random`: SAC with the frozen DPT actor (`configs/finetune/sac/<task>.toml`); \
         `sac-mlp`: SAC from scratch at Stable-Baselines3's defaults (`configs/sac/<task>.toml`).\n\
         - `sb3-sac` (walker-stand): Stable-Baselines3's SAC itself at its defaults (`scripts/sb3/sac.py`), the live \
         peer on this machine.\n\
         - `ppo-pretrained-fresh-norm`, `ppo-random-pretrained-norm` (walker-stand): the other cells of the 2x2 \
         {{pretrained, random}} backbone x {{pretraining's, fresh}} observation normaliser.\n\
         - `sac-mlp-norm` (walker-stand): `sac-mlp` with the DPT arms' observation normalisation \
         (`sac.obs_norm = true`): what the frozen-DPT arms owe to the normaliser alone; \
         `sac-pretrained-fresh-norm` (walker-stand): `sac-pretrained` with a fresh normaliser instead of the \
         pretraining run's (`finetune.normalizer = \"fresh\"`).\n\n\
         Seeds: 5 per variant on walker-stand, 3 on walker-walk and walker-run and for sb3-sac (unless `--seeds`), \
         fixed before the runs. Resolved configurations: `config-<task>-<variant>.toml` (`.json` for the peer), \
         `config-pretrain.toml`; `backbones.csv`: the SHA-256 of the backbone (DPT tensors, configuration and \
         normaliser) each pretrained cell's seed was fine-tuned from, recorded since 2026-12-19 (a later sitting \
         whose pretraining run of that seed gives another digest refuses to carry the seed).\n\n{status}\n\nCommand: `{command}`\n\nIQM over seeds with 95% bootstrap \
         intervals:\n\n{table}\nSteps to reach a return threshold (first evaluation at or above it; thresholds fixed \
         before the runs), per seed, and their median with a 95% bootstrap interval (a seed that never reaches it \
         counts as never):\n\n{thresh}\nProbability of improvement (rliable: P(X > Y) over pairs of seeds, ties \
         one half; 95% bootstrap interval; also in `comparisons.json`):\n\n{poi}\n\
         Files: `<task>-<variant>-seedS.csv` (every evaluation, with the episode returns), `eval_curves.csv` (all, \
         long format), `summary.json` (task x variant x eval step), `learning_curve_<task>.png/.svg` (IQM with its \
         95% band, thin lines: seeds), `normaliser_walker-stand.png/.svg` (PPO's 2x2), `sac_normaliser_walker-stand.png/.svg` (SAC \
         from scratch with and without the normaliser, beside the frozen-DPT arms). `bsp report results/{NAME}` \
         draws them with the published anchors.\n"
    );
    let out = staged.commit(readme)?;
    println!("{NAME}: results in {}", out.display());
    Ok(())
}
