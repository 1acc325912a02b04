//! Collecting a spec experiment: its runs' (or the committed seeds') evaluations into the results contract, the
//! README's tables and comparisons, and stage 1's table.
use super::logged::{LoggedTable, committed_logged, read_logged};
use super::{ExperimentSpec, carried, committed, fill, plan, pretrain_config_name, pretraining};
use crate::experiment::{
    ExperimentArgs, command_tail, commit_results, portable_any, portable_pretrain, read_evals,
    reading_placeholder, recorded_any_is,
};
use crate::jobs::check_recorded;
use anyhow::Result;
use bsp_results::aggregate::probability_of_improvement;
use bsp_results::seeds::{
    Evals, entries_so_far, entry_at, read_result_csv, seed_entries, steps_label, write_result_csv,
};
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::collections::BTreeMap;
use std::path::Path;

/// One cell's seeds that are missing: (task, variant, seeds).
type Missing<'a> = Vec<(&'a str, &'a str, Vec<u64>)>;

/// The whole experiment's results (every task and variant of `spec`, whatever a sitting ran).
pub(super) fn collect(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    runs: &Path,
    steps: usize,
) -> Result<()> {
    let name = spec.name.as_str();
    let tasks: Vec<&str> = spec.tasks.iter().map(String::as_str).collect();
    let variants = spec.variant_names();
    let mut command = match &spec.file {
        None => format!("bsp experiment {name}"),
        Some(file) => format!("bsp experiment --spec {file}"),
    };
    if let Some(n) = args.seeds {
        command.push_str(&format!(" --seeds {n}"));
    }
    command.push_str(&format!(" --steps {steps}"));
    command.push_str(&command_tail(args));
    super::backbones::check(spec, args, runs, steps)?;
    let recorded_backbones = crate::experiment::read_backbones(&args.results.join(name))?;
    let mut backbones = super::backbones::Rows::new();
    let staged = stage(&args.results.join(name), name, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries: Vec<Entry> = Vec::new();
    let mut missing: Missing = Vec::new();
    let mut unfinished: Missing = Vec::new();
    let mut anchors = Vec::new();
    let mut thresholds = String::from(
        "| task | variant | threshold | seeds reaching it | steps per seed | median [95% CI] |\n\
         |---|---|---:|---:|---|---|\n",
    );
    let mut tables = String::new();
    let mut tables_bare = String::new();
    let mut comparisons_line = String::new();
    let mut versus = String::new();
    let mut evaluated = String::new();
    let mut logged = spec.report.logged.as_ref().map(|_| LoggedTable::new());
    let mut poi_rows = Vec::new();
    let mut poi_md = String::from(
        "| task | x | y | step | P(x > y) [95% CI] | IQM x | IQM y |\n|---|---|---|---:|---|---:|---:|\n",
    );
    let mut cells: Vec<(String, CellSummary)> = Vec::new();
    let at = entry_at;
    for &task in &tasks {
        let mut curves = Vec::new();
        let mut logged_curves = Vec::new();
        let mut by_variant: Vec<(&str, Vec<Entry>)> = Vec::new();
        for &variant in &variants {
            let planned = spec.planned(args, spec.variant(variant).expect("selected"), task);
            if planned == 0 {
                continue; // the variant does not run on this task
            }
            let mut evals = Vec::new();
            let mut logs = Vec::new();
            for seed in 0..planned {
                let p = plan(spec, args, runs, task, variant, seed, steps)?;
                let (csv, ft, pt) = committed(spec, args, task, variant, seed);
                let config = out.join(super::config_name(spec, task, variant));
                let pconfig = out.join(pretrain_config_name(spec, task, variant));
                let fresh = p.dir.join("final_eval.json").exists();
                // A finished run directory counts only with this experiment's configuration (a run of another
                // sitting's options, or of another spec of the same name, is not this cell's seed).
                match &p.peer {
                    Some(run)
                        if fresh
                            && !super::peer::recorded_is(&p.dir.join("config.json"), &run.want) =>
                    {
                        anyhow::bail!(
                            "{} was run with another configuration than this experiment's; move it away",
                            p.dir.display()
                        )
                    }
                    None if fresh => {
                        check_recorded(&p.dir, &p.want, bsp_agents::AnyConfig::parse_recorded)?
                    }
                    _ => {}
                }
                let ev = if fresh {
                    Some(read_evals(&p.dir.join("eval.csv"))?)
                } else if carried(spec, args, task, variant, seed, steps, &p) {
                    if !config.exists() {
                        std::fs::copy(&ft, &config)?;
                        if p.pre.is_some() {
                            std::fs::copy(&pt, &pconfig)?;
                        }
                    }
                    Some(read_result_csv(&csv)?)
                } else if spec.report.partial_seeds
                    && let Some(ev) = so_far(spec, args, task, variant, seed, &p, &config)?
                {
                    add_seed(&mut unfinished, task, variant, seed);
                    Some(ev)
                } else {
                    None
                };
                let Some(ev) = ev else {
                    add_seed(&mut missing, task, variant, seed);
                    continue;
                };
                // A peer's configuration is its run's own record (with the library versions), carried as it was.
                match &p.peer {
                    Some(_) if fresh => {
                        std::fs::copy(p.dir.join("config.json"), &config)?;
                    }
                    Some(_) => {}
                    None => std::fs::write(&config, portable_any(&p.want).to_toml())?,
                }
                evaluated = format!(
                    ", evaluated every {} steps on {} episodes",
                    p.want.eval().every,
                    p.want.eval().episodes
                );
                if let Some(pre) = &p.pre {
                    std::fs::write(&pconfig, portable_pretrain(&pre.want).to_toml())?;
                    let key = (task.to_string(), variant.to_string(), seed);
                    let digest = match (spec.report.backbones, fresh) {
                        (false, _) => None,
                        (true, true) => super::backbones::finished_digest(pre)?,
                        (true, false) => recorded_backbones.get(&key).cloned(),
                    };
                    if let Some(d) = digest {
                        backbones.insert(key, d);
                    }
                }
                write_result_csv(&out.join(format!("{task}-{variant}-seed{seed}.csv")), &ev)?;
                evals.push(ev);
                if let Some(t) = logged.as_mut() {
                    let log = if fresh {
                        read_logged(&p.dir)?
                    } else {
                        committed_logged(&args.results.join(name), task, variant, seed)
                    };
                    t.seed(task, variant, seed, &log);
                    logs.push(log);
                }
            }
            let es = if spec.report.partial_seeds {
                entries_so_far(task, variant, &evals)
            } else {
                seed_entries(task, variant, &evals)
            };
            if let Some(c) = cell_summary(spec, &evals, &es) {
                cells.push((format!("{task} {variant}"), c));
            }
            if !es.is_empty() {
                curves.push((
                    variant,
                    Curve::from_entries(variant, &es.iter().collect::<Vec<_>>(), true),
                ));
            }
            for &th in spec.report.thresholds.get(task).into_iter().flatten() {
                if evals.is_empty() {
                    break; // no seed of this cell yet
                }
                thresholds.push_str(&threshold_row(task, variant, &evals, th));
            }
            if let Some(t) = logged.as_mut()
                && !logs.is_empty()
            {
                logged_curves.push(t.cell(task, variant, &logs, &es));
            }
            by_variant.push((variant, es));
        }
        if !logged_curves.is_empty() {
            LoggedTable::plots(&out, task, logged_curves)?;
        }
        // The default plot (its variants `report.plots`' `learning_curve` where it names them), then the others.
        let pick = |name: &str| spec.report.plots.iter().find(|p| p.name == name);
        let of = |variants: Option<&Vec<String>>| -> Vec<Curve> {
            curves
                .iter()
                .filter(|(v, _)| variants.is_none_or(|vs| vs.iter().any(|x| x == v)))
                .map(|(_, c)| c.clone())
                .collect()
        };
        let mut main = of(pick("learning_curve").map(|p| &p.variants));
        if let Some(agent) = &spec.report.anchors {
            let published = published(agent, task)?;
            if let Some(line) = at_steps(&published, steps) {
                anchors.push(format!("- {task}: {line}\n"));
            }
            if !main.is_empty() && !published.is_empty() {
                main.push(anchor_curve(agent, &published, steps));
            }
        }
        let title = format!("{task}: {} (IQM, 95% CI)", spec.report.plot_title);
        if !main.is_empty() {
            plot(
                &out.join(format!("learning_curve_{task}")),
                &title,
                "eval return",
                &main,
            )?;
        }
        for p in &spec.report.plots {
            let drawn = of(Some(&p.variants));
            if p.name != "learning_curve"
                && p.tasks
                    .as_ref()
                    .is_none_or(|ts| ts.iter().any(|t| t == task))
                && !drawn.is_empty()
            {
                plot(
                    &out.join(format!("{}_{task}", p.name)),
                    &title,
                    "eval return",
                    &drawn,
                )?;
            }
        }
        let table = task_table(spec, &by_variant, None);
        tables.push_str(&format!("\n### {task}\n\n{table}"));
        tables_bare.push_str(&table);
        if let Some(base) = &spec.report.versus
            && !curves.is_empty()
        {
            let t = task_table(spec, &by_variant, Some(base));
            versus.push_str(&format!("\n### {task}\n\n{t}"));
        }
        for [x, y] in &spec.report.compare {
            let (Some(xs), Some(ys)) = (
                by_variant.iter().find(|v| v.0 == x),
                by_variant.iter().find(|v| v.0 == y),
            ) else {
                continue;
            };
            let mut line = Vec::new();
            for &s in &spec.compare_at {
                let (Some(a), Some(b)) = (at(&xs.1, s), at(&ys.1, s)) else {
                    continue;
                };
                let (p, ci) = probability_of_improvement(&a.per_seed, &b.per_seed, s as u32);
                line.push(format!(
                    "{}k: {p:.2} [{:.2}, {:.2}]",
                    s / 1000,
                    ci[0],
                    ci[1]
                ));
                poi_md.push_str(&format!(
                    "| {task} | {x} | {y} | {} | {p:.2} [{:.2}, {:.2}] | {:.1} | {:.1} |\n",
                    steps_label(a.step),
                    ci[0],
                    ci[1],
                    a.iqm,
                    b.iqm
                ));
                poi_rows.push(serde_json::json!({
                    "task": task, "x": x, "y": y, "step": a.step, "probability_of_improvement": p,
                    "ci95": ci, "iqm_x": a.iqm, "iqm_y": b.iqm,
                }));
            }
            comparisons_line.push_str(&format!("\nP({x} > {y}): {}.\n", line.join("; ")));
        }
        entries.extend(by_variant.into_iter().flat_map(|v| v.1));
    }
    write_summary(&out, name, &command, &entries)?;
    if !backbones.is_empty() {
        crate::experiment::write_backbones(&out, &backbones)?;
    }
    // comparisons.json goes with the README's comparisons table (the default README shows it).
    let shows_table = spec
        .report
        .readme
        .as_ref()
        .is_none_or(|t| t.contains("{comparisons}"));
    if !spec.report.compare.is_empty() && shows_table {
        std::fs::write(
            out.join("comparisons.json"),
            serde_json::to_string_pretty(
                &serde_json::json!({ "probability_of_improvement": poi_rows }),
            )?,
        )?;
    }
    let logged = match logged {
        Some(t) => t.finish(&out)?,
        None => String::new(),
    };
    let probe = match super::probe_path(spec, runs) {
        Some(path) => {
            let name = path.file_name().expect("a file name");
            std::fs::copy(&path, out.join(name))?;
            format!("```toml\n{}```", std::fs::read_to_string(&path)?)
        }
        None => String::new(),
    };
    let stage1 = pretraining::table(pretraining::Chosen {
        spec,
        args,
        out: &out,
        runs,
        tasks: &tasks,
        variants: &variants,
        steps,
    })?;
    let status = status(spec, &command, &missing, &unfinished);
    let keep = reading_placeholder(&staged);
    let plan = match args.seeds {
        Some(n) => format!("{n} (`--seeds`)"),
        None => spec.report.plan.clone(),
    };
    let pretrain_steps = args
        .pretrain_steps
        .or(spec.pretrain_steps)
        .map_or("-".to_string(), |s| s.to_string());
    let intro = spec
        .report
        .intro
        .replace("{steps}", &steps.to_string())
        .replace("{pretrain_steps}", &pretrain_steps)
        .replace("{plan}", &plan);
    let pretrain_files = if spec.pretrain.is_empty() {
        ""
    } else {
        " and `config-pretrain-<task>-<variant>.toml`"
    };
    let files = format!(
        "Files: `<task>-<variant>-seedS.csv` (step, mean return, the 10 episodes' returns), `summary.json`, \
         `comparisons.json`, `learning_curve_<task>.png`/`.svg`, `config-<task>-<variant>.toml`{pretrain_files} \
         (the recorded configurations, seed 0 and run paths left out: a later sitting carries a committed seed \
         only when they are its own)."
    );
    let readme = match &spec.report.readme {
        None => format!(
            "# {name}\n\n{intro}\n\nCommand: `{command}`\n\n{status}\n\n## Eval return, IQM [95% CI] (seeds)\n{tables}\n\
             ## Probability of improvement (rliable's, 95% bootstrap interval; also in `comparisons.json`)\n\n{poi_md}\n\
             {stage1}{files}\n{keep}"
        ),
        Some(template) => {
            let seeds = args.seeds.unwrap_or(spec.seeds).to_string();
            let variants_list: String = spec
                .variants
                .iter()
                .filter_map(|v| v.about.as_ref().map(|a| format!("- `{}`: {a}\n", v.name)))
                .collect();
            let block =
                |f: fn(&CellSummary) -> &String, sep: &str, head: fn(&str) -> String| match cells
                    .as_slice()
                {
                    [(_, c)] => f(c).clone(),
                    cs => cs
                        .iter()
                        .map(|(label, c)| format!("{}{}", head(label), f(c)))
                        .collect::<Vec<_>>()
                        .join(sep),
                };
            let blocks: BTreeMap<&str, String> = [
                ("name", name.to_string()),
                ("anchors", anchors.concat()),
                ("thresholds", thresholds),
                ("final", block(|c| &c.last, "; ", |l| format!("{l}: "))),
                ("tail", block(|c| &c.tail, "; ", |l| format!("{l}: "))),
                ("peak", block(|c| &c.peak, "; ", |l| format!("{l}: "))),
                (
                    "per_seed",
                    block(|c| &c.per_seed, "\n", |l| format!("#### {l}\n\n")),
                ),
                ("logged", logged),
                ("tables_bare", tables_bare),
                ("comparisons_line", comparisons_line),
                ("probe", probe),
                ("intro", intro),
                ("command", command.clone()),
                ("status", status),
                ("tables", tables),
                ("comparisons", poi_md),
                ("pretraining", stage1),
                ("versus", versus),
                ("variants", variants_list),
                ("tasks", english_list(&tasks)),
                ("seeds", seeds),
                ("steps", steps.to_string()),
                ("pretrain_steps", pretrain_steps),
                ("evaluated", evaluated),
                ("files", files),
                ("reading", keep.to_string()),
            ]
            .into_iter()
            .collect();
            debug_assert!(super::README_BLOCKS.iter().all(|b| blocks.contains_key(b)));
            fill(template, &blocks)
        }
    };
    commit_results(
        staged,
        readme,
        name,
        missing.is_empty() && unfinished.is_empty(),
    )
}

/// One cell's (task x variant) lines for the `{final}`, `{tail}`, `{peak}` and `{per_seed}` blocks.
struct CellSummary {
    last: String,
    tail: String,
    peak: String,
    per_seed: String,
}

/// A cell's summary from its seeds' evaluations and their entries (None without any).
fn cell_summary(spec: &ExperimentSpec, evals: &[Evals], es: &[Entry]) -> Option<CellSummary> {
    let last = es.last()?;
    let goal = spec.report.goal.map_or(String::new(), |g| {
        let met = if last.iqm >= g { "met" } else { "not met" };
        format!("; goal >= {g}: {met}")
    });
    let tail: Vec<f64> = evals
        .iter()
        .map(|c| {
            let k = c.len().min(5);
            c[c.len() - k..].iter().map(|x| x.1).sum::<f64>() / k as f64
        })
        .collect();
    let tail = Entry::new(&last.task, &last.variant, last.step, tail);
    let peak = es.iter().max_by(|a, b| a.iqm.total_cmp(&b.iqm))?;
    let per = |e: &Entry| {
        e.per_seed
            .iter()
            .map(|x| format!("{x:.0}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut per_seed = String::from("| step | IQM | 95% CI | per seed |\n|---:|---:|---|---|\n");
    for e in spec.eval_at.iter().filter_map(|&s| entry_at(es, s)) {
        per_seed.push_str(&format!(
            "| {} | {:.1} | [{:.1}, {:.1}] | {} |\n",
            e.step,
            e.iqm,
            e.ci95[0],
            e.ci95[1],
            per(&e)
        ));
    }
    Some(CellSummary {
        last: format!(
            "**{:.1}** (95% bootstrap CI [{:.1}, {:.1}]) at step {}{goal}",
            last.iqm, last.ci95[0], last.ci95[1], last.step
        ),
        tail: format!(
            "IQM {:.1} [{:.1}, {:.1}] (per seed {})",
            tail.iqm,
            tail.ci95[0],
            tail.ci95[1],
            per(&tail)
        ),
        peak: format!("{:.1} at step {}", peak.iqm, peak.step),
        per_seed,
    })
}

/// `a`, `a and b`, `a, b and c`.
fn english_list(xs: &[&str]) -> String {
    match xs {
        [] => String::new(),
        [x] => x.to_string(),
        [init @ .., last] => format!("{} and {last}", init.join(", ")),
    }
}

/// One task's table: each variant's entries at `eval_at` and, with `versus`, a last column comparing it with that
/// variant: P(variant > versus) at each `compare_at` step. (The columns of a table without it are named in
/// thousands, `102k` for 102400, as the committed tables have them.)
fn task_table(
    spec: &ExperimentSpec,
    by_variant: &[(&str, Vec<Entry>)],
    versus: Option<&str>,
) -> String {
    let label = |s: &usize| match versus {
        Some(_) => steps_label(*s),
        None => format!("{}k", s / 1000),
    };
    let cols: Vec<String> = spec.eval_at.iter().map(label).collect();
    let (last, rule) = match versus {
        Some(base) => {
            let p: Vec<String> = spec.compare_at.iter().map(label).collect();
            (
                format!(" P(variant > {base}) at {} |", p.join(" / ")),
                "---|",
            )
        }
        None => (String::new(), ""),
    };
    let mut t = format!(
        "| variant | {} |{last}\n|---|{}{rule}\n",
        cols.join(" | "),
        "---|".repeat(cols.len())
    );
    let none = Vec::new();
    let base = versus.map(|b| {
        by_variant
            .iter()
            .find(|(n, _)| *n == b)
            .map_or(&none, |x| &x.1)
    });
    for (name, es) in by_variant {
        let cells: Vec<String> = spec
            .eval_at
            .iter()
            .map(|&s| fmt_entry(entry_at(es, s).as_ref()))
            .collect();
        t.push_str(&format!("| {name} | {} |", cells.join(" | ")));
        if let Some(b) = base {
            let poi: Vec<String> = spec
                .compare_at
                .iter()
                .map(|&s| match (entry_at(es, s), entry_at(b, s)) {
                    (Some(x), Some(y)) if Some(*name) != versus => {
                        let (p, ci) =
                            probability_of_improvement(&x.per_seed, &y.per_seed, s as u32);
                        format!("{p:.2} [{:.2}, {:.2}]", ci[0], ci[1])
                    }
                    _ => "-".into(),
                })
                .collect();
            t.push_str(&format!(" {} |", poi.join(" / ")));
        }
        t.push('\n');
    }
    t
}

/// `IQM [lo, hi] (seeds)`, or `-`.
fn fmt_entry(e: Option<&Entry>) -> String {
    e.map_or("-".into(), |e| {
        format!(
            "{:.1} [{:.1}, {:.1}] ({})",
            e.iqm, e.ci95[0], e.ci95[1], e.seeds
        )
    })
}

/// The README's line on what is complete and what is not run yet.
fn status(spec: &ExperimentSpec, command: &str, missing: &Missing, unfinished: &Missing) -> String {
    let unbuilt = spec
        .report
        .unbuilt
        .as_ref()
        .map_or(String::new(), |u| format!(" Not built yet: {u}."));
    if missing.is_empty() && unfinished.is_empty() {
        let done = spec
            .report
            .complete
            .as_deref()
            .unwrap_or("Complete for its arms.");
        return format!("{done}{unbuilt}");
    }
    let cells = |m: &Missing| {
        m.iter()
            .map(|(t, v, list)| {
                format!(
                    "{t} {v} seed{} {}",
                    if list.len() > 1 { "s" } else { "" },
                    list.iter()
                        .map(|x| x.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
            .collect::<Vec<_>>()
            .join("; ")
    };
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("not run yet: {}", cells(missing)));
    }
    if !unfinished.is_empty() {
        parts.push(format!(
            "not finished (counted at the evaluations they reached): {}",
            cells(unfinished)
        ));
    }
    format!(
        "**Partial**: `{}` without `--collect-only` runs the rest; {}.{unbuilt}",
        command.replace(" --collect-only", ""),
        parts.join("; ")
    )
}

/// Adds `seed` to the list of its cell (cells arrive in order, each cell's seeds together).
fn add_seed<'a>(list: &mut Missing<'a>, task: &'a str, variant: &'a str, seed: u64) {
    match list.last_mut() {
        Some((t, v, seeds)) if *t == task && *v == variant => seeds.push(seed),
        _ => list.push((task, variant, vec![seed])),
    }
}

/// An unfinished seed's evaluations so far (`report.partial_seeds`): its run directory's, when the run recorded
/// this cell's configuration, else the committed CSV's, when the committed configurations are this cell's (then
/// copied to `config`, as a carried seed's are). None without any evaluation.
fn so_far(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
    p: &super::Planned,
    config: &Path,
) -> Result<Option<Evals>> {
    if p.peer.is_some() {
        return Ok(None); // a peer cannot resume: its unfinished run starts again
    }
    let eval = p.dir.join("eval.csv");
    if eval.exists() && recorded_any_is(&p.dir.join("config.toml"), &p.want) {
        let ev = read_evals(&eval)?;
        return Ok((!ev.is_empty()).then_some(ev));
    }
    let (csv, ft, pt) = committed(spec, args, task, variant, seed);
    if !super::plan::recorded_are(&ft, &pt, p) || !csv.exists() {
        return Ok(None);
    }
    let ev = read_result_csv(&csv)?;
    if !config.exists() {
        std::fs::copy(&ft, config)?;
    }
    Ok((!ev.is_empty()).then_some(ev))
}

/// The TD-MPC2 authors' published returns of `agent` on `task` (`anchors/tdmpc2-results/AGENT/<task>.csv`,
/// `step,reward,seed`), per step in order; empty where they published none.
fn published(agent: &str, task: &str) -> Result<Vec<(usize, Vec<f64>)>> {
    let path = bsp_results::report::anchor_csv(agent, task);
    if !path.exists() {
        return Ok(Vec::new());
    }
    bsp_results::report::published_returns(&path)
}

/// `a, b, c (N seeds)`: the published returns at `steps`, if any.
fn at_steps(published: &[(usize, Vec<f64>)], steps: usize) -> Option<String> {
    let (_, rs) = published.iter().find(|p| p.0 == steps)?;
    let rs: Vec<String> = rs.iter().map(|r| format!("{r:.1}")).collect();
    Some(format!("{} ({} seeds)", rs.join(", "), rs.len()))
}

/// The published results up to `steps` as markers at the steps they were measured: the mean over seeds, their
/// range as the bar.
fn anchor_curve(agent: &str, published: &[(usize, Vec<f64>)], steps: usize) -> Curve {
    let name = if agent == "tdmpc2" { "TD-MPC2" } else { "SAC" };
    Curve {
        label: format!("{name} (the TD-MPC2 authors', mean and range over seeds)"),
        points: published
            .iter()
            .filter(|(s, _)| *s <= steps)
            .map(|(s, rs)| {
                let mean = rs.iter().sum::<f64>() / rs.len() as f64;
                let lo = rs.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = rs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                (*s as f64, mean, lo, hi)
            })
            .collect(),
        seeds: Vec::new(),
        markers: true,
    }
}

/// The steps-to-threshold table's row of one cell: each seed's first evaluation at or above `th`, how many reach
/// it, and the median over seeds (a seed that never does counts as never) with a 95% bootstrap interval (2000
/// resamples seeded by the threshold).
fn threshold_row(task: &str, variant: &str, seeds: &[Evals], th: f64) -> String {
    let per: Vec<Option<usize>> = seeds
        .iter()
        .map(|c| c.iter().find(|x| x.1 >= th).map(|x| x.0))
        .collect();
    let v: Vec<f64> = per
        .iter()
        .map(|s| s.map_or(f64::INFINITY, |s| s as f64))
        .collect();
    let [lo, hi] = bsp_results::bootstrap_interval(&v, th as u32, bsp_results::median);
    let text = |s: f64| {
        if s.is_finite() {
            format!("{s:.0}")
        } else {
            "never".into()
        }
    };
    let each: Vec<String> = per
        .iter()
        .map(|s| s.map_or("never".into(), |s| s.to_string()))
        .collect();
    format!(
        "| {task} | {variant} | {th:.0} | {}/{} | {} | {} [{}, {}] |\n",
        per.iter().filter(|s| s.is_some()).count(),
        per.len(),
        each.join(", "),
        text(bsp_results::median(&v)),
        text(lo),
        text(hi)
    )
}
