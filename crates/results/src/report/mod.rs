//! `bsp report DIR`: a self-contained HTML page (plots embedded) and a Markdown page from an experiment's results
//! directory (its `summary.json`, plots, resolved configs and README), with the published reference results of
//! `anchors/` drawn on the same axes where a task has them.
use crate::{Curve, Entry, plot};
use anyhow::{Context, Result};
use clap::Args;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct ReportArgs {
    /// A results directory (with summary.json), e.g. results/finetune-walker.
    pub dir: PathBuf,
    /// Where report.html and report.md go (default: DIR).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Other experiments' results directories whose entries join this report's table and plots (e.g.
    /// results/tdmpc2-walker beside results/finetune-walker), repeatable.
    #[arg(long = "with", value_name = "DIR")]
    pub with: Vec<PathBuf>,
}

fn read_summary(dir: &Path) -> Result<Summary> {
    let spath = dir.join("summary.json");
    serde_json::from_str(&std::fs::read_to_string(&spath).with_context(|| {
        format!(
            "cannot read {}; is {} a results directory?",
            spath.display(),
            dir.display()
        )
    })?)
    .with_context(|| format!("{} is not a results summary", spath.display()))
}

#[derive(serde::Deserialize)]
struct Summary {
    experiment: String,
    command: String,
    entries: Vec<Entry>,
}

fn anchors_dir() -> PathBuf {
    bsp_core::repo_root().join("anchors")
}

/// The returns of an anchor CSV (`step,reward,seed`), per step in order. The TD-MPC2 authors' steps already count
/// environment control steps (their action repeat of 2 is multiplied back in before the CSVs are written;
/// nicklashansen/tdmpc2 issue #45), the unit of our `step`: they are used as they are.
pub fn published_returns(path: &Path) -> Result<Vec<(usize, Vec<f64>)>> {
    let rows = crate::seeds::csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() >= 2, "{}: bad row {l:?}", path.display());
        let step: f64 = f[0]
            .parse()
            .with_context(|| format!("{}: step", path.display()))?;
        let r: f64 = f[1]
            .parse()
            .with_context(|| format!("{}: reward", path.display()))?;
        Ok((step as usize, r))
    })?;
    let mut by: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
    for (s, r) in rows {
        by.entry(s).or_default().push(r);
    }
    Ok(by.into_iter().collect())
}

/// Mean over seeds per step of an anchor CSV ([`published_returns`]).
fn anchor_curve(path: &Path) -> Result<Vec<(f64, f64)>> {
    Ok(published_returns(path)?
        .into_iter()
        .map(|(s, rs)| {
            (
                s as f64,
                rs.iter().fold(0.0, |a, r| a + r) / rs.len() as f64,
            )
        })
        .collect())
}

/// A published anchor: markers at the steps it was measured.
fn measured(label: &str, points: Vec<(f64, f64)>) -> Curve {
    Curve {
        label: label.into(),
        points: points.into_iter().map(|(x, y)| (x, y, y, y)).collect(),
        seeds: Vec::new(),
        markers: true,
    }
}

fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for (i, shift) in [18, 12, 6, 0].iter().enumerate() {
            s.push(if i <= c.len() {
                T[(n >> shift) as usize & 63] as char
            } else {
                '='
            });
        }
    }
    s
}

/// The HTML of Markdown text (CommonMark with GFM tables), the README's headings moved three levels down so they
/// sit under the report's own.
fn markdown_html(md: &str) -> String {
    use pulldown_cmark::{Event, HeadingLevel, Options, Parser, Tag, TagEnd};
    let down = |l: HeadingLevel| match l {
        HeadingLevel::H1 => HeadingLevel::H3,
        HeadingLevel::H2 => HeadingLevel::H4,
        HeadingLevel::H3 => HeadingLevel::H5,
        _ => HeadingLevel::H6,
    };
    let events = Parser::new_ext(md, Options::ENABLE_TABLES).map(|e| match e {
        Event::Start(Tag::Heading {
            level,
            id,
            classes,
            attrs,
        }) => Event::Start(Tag::Heading {
            level: down(level),
            id,
            classes,
            attrs,
        }),
        Event::End(TagEnd::Heading(l)) => Event::End(TagEnd::Heading(down(l))),
        other => other,
    });
    let mut out = String::new();
    pulldown_cmark::html::push_html(&mut out, events);
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// HTML of a line of Markdown whose only markup is `code`: escaped, each backtick pair a `<code>` element.
fn inline_code(s: &str) -> String {
    let mut out = String::new();
    for (i, part) in escape(s).split('`').enumerate() {
        if i % 2 == 1 {
            out.push_str(&format!("<code>{part}</code>"));
        } else {
            out.push_str(part);
        }
    }
    out
}

/// The tasks of `entries`, in registry order.
fn tasks_in_order(entries: &[Entry]) -> Vec<&str> {
    let mut tasks: Vec<&str> = entries.iter().map(|e| e.task.as_str()).collect();
    tasks.sort_by_key(|t| (task_rank(t), t.to_string()));
    tasks.dedup();
    tasks
}

/// The variants of `entries` on `task`, sorted by name.
fn variants_of<'a>(entries: &'a [Entry], task: &str) -> Vec<&'a str> {
    let mut variants: Vec<&str> = entries
        .iter()
        .filter(|e| e.task == task)
        .map(|e| e.variant.as_str())
        .collect();
    variants.sort();
    variants.dedup();
    variants
}

/// A task's place in the registry (walker stand, walk, run, humanoid ..., cheetah), the order a reader expects;
/// names that are no task come after them.
fn task_rank(name: &str) -> usize {
    bsp_env::TaskId::ALL
        .iter()
        .position(|t| t.name() == name)
        .unwrap_or(usize::MAX)
}

/// The order of a results directory's plots: by what they show (the stem without its task), then by task in
/// registry order, so `learning_curve_walker-stand` comes before `learning_curve_walker-walk` and `-run`.
fn png_order(p: &Path) -> (String, usize, String) {
    let stem = p
        .file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    // The longest task name the stem ends with (`walker-run` in `report_walker-run`).
    let task = bsp_env::TaskId::ALL
        .iter()
        .map(|t| t.name())
        .filter(|t| stem.ends_with(t))
        .max_by_key(|t| t.len());
    match task {
        Some(t) => (stem[..stem.len() - t.len()].to_string(), task_rank(t), stem),
        None => (stem.clone(), usize::MAX, stem),
    }
}

/// `anchors/published.json`: the published numbers that are not curves (URLB's).
fn published() -> Result<serde_json::Value> {
    Ok(serde_json::from_str(
        &std::fs::read_to_string(anchors_dir().join("published.json"))
            .context("anchors/published.json")?,
    )?)
}

/// The TD-MPC2 authors' per-seed CSV of agent `name` (`tdmpc2`, `sac`) on `task`.
pub fn anchor_csv(name: &str, task: &str) -> PathBuf {
    anchors_dir()
        .join("tdmpc2-results")
        .join(name)
        .join(format!("{task}.csv"))
}

/// The published results at 100k environment steps beside this report's best variant there, one row per task that
/// has anchors: `[task, ours (variant, IQM [CI], seeds), TD-MPC2, SAC, URLB ICM, URLB CIC]` (a published number
/// is the authors' mean over seeds at step 100000; `-` where there is none).
fn published_at_100k(entries: &[Entry], published: &serde_json::Value) -> Result<Vec<[String; 6]>> {
    let tasks = tasks_in_order(entries);
    let mut rows = Vec::new();
    for task in tasks {
        let anchor = |name: &str| -> Result<String> {
            let path = anchor_csv(name, task);
            if !path.exists() {
                return Ok("-".into());
            }
            Ok(anchor_curve(&path)?
                .iter()
                .find(|p| p.0 == 100_000.0)
                .map_or("-".into(), |p| format!("{:.1}", p.1)))
        };
        let (tdmpc2, sac) = (anchor("tdmpc2")?, anchor("sac")?);
        if tdmpc2 == "-" && sac == "-" {
            continue;
        }
        // Each variant's first evaluation at or past 100k (PPO's rollouts end at 100,352); the best IQM.
        let variants = variants_of(entries, task);
        let best = variants
            .iter()
            .filter_map(|v| {
                entries
                    .iter()
                    .filter(|e| e.task == task && e.variant == *v && e.step >= 100_000)
                    .min_by_key(|e| e.step)
            })
            .max_by(|a, b| a.iqm.total_cmp(&b.iqm));
        let ours = best.map_or("-".into(), |e| {
            format!(
                "{} {:.1} [{:.1}, {:.1}] ({} seeds)",
                e.variant, e.iqm, e.ci95[0], e.ci95[1], e.seeds
            )
        });
        let urlb = |k: &str| {
            published["urlb"][task][k]
                .as_f64()
                .map_or("-".into(), |v| format!("{v:.0}"))
        };
        rows.push([
            task.to_string(),
            ours,
            tdmpc2,
            sac,
            urlb("icm"),
            urlb("cic"),
        ]);
    }
    Ok(rows)
}

/// Draws `report_<task>.png/svg` for every task with anchors; returns their stems' file names.
fn anchor_plots(
    dir: &Path,
    entries: &[Entry],
    published: &serde_json::Value,
) -> Result<Vec<String>> {
    let tasks = tasks_in_order(entries);
    let mut out = Vec::new();
    for task in tasks {
        if !anchor_csv("tdmpc2", task).exists() {
            continue;
        }
        let variants = variants_of(entries, task);
        let mut curves: Vec<Curve> = variants
            .iter()
            .map(|v| {
                let es: Vec<&Entry> = entries
                    .iter()
                    .filter(|e| e.task == task && e.variant == *v)
                    .collect();
                Curve::from_entries(v, &es, false)
            })
            .collect();
        let xmax = entries
            .iter()
            .filter(|e| e.task == task)
            .map(|e| e.step as f64)
            .fold(0.0, f64::max);
        curves.extend(published_markers(task, xmax, published)?);
        let stem = format!("report_{task}");
        plot(
            &dir.join(&stem),
            &format!("{task}: this experiment (IQM) and published results (control steps)"),
            "episode return",
            &curves,
        )?;
        out.push(stem);
    }
    Ok(out)
}

/// The published anchors of `task` inside an experiment's steps (up to `xmax`), as markers at the steps they were
/// measured: the TD-MPC2 authors' TD-MPC2 and SAC curves, URLB's ICM and CIC after 100k fine-tuning steps.
fn published_markers(task: &str, xmax: f64, published: &serde_json::Value) -> Result<Vec<Curve>> {
    let mut curves = Vec::new();
    for (name, label) in [
        ("tdmpc2", "TD-MPC2 (published)"),
        ("sac", "SAC (published)"),
    ] {
        let c = anchor_curve(&anchor_csv(name, task))?;
        // The published points inside the experiment's steps.
        let inside: Vec<(f64, f64)> = c.into_iter().filter(|p| p.0 <= xmax).collect();
        curves.push(measured(label, inside));
    }
    for (key, label) in [
        ("icm", "URLB ICM, 100k fine-tuning"),
        ("cic", "URLB CIC, 100k fine-tuning"),
    ] {
        if let Some(v) = published["urlb"][task][key].as_f64()
            && xmax >= 100_000.0
        {
            curves.push(measured(label, vec![(100_000.0, v)]));
        }
    }
    Ok(curves)
}

/// The milestones of the across-task aggregates.
const MILESTONES: [usize; 3] = [30_000, 50_000, 100_000];

/// The across-task section of a report: IQM rows, probability-of-improvement rows (each `pretrained` variant over
/// its `random` twin), and the performance profile plot's stem when one was drawn.
struct Across {
    iqm: Vec<[String; 5]>,
    poi: Vec<[String; 5]>,
    profile: Option<String>,
}

/// rliable-style aggregates over the suite tasks of `entries` (None with fewer than two): each variant present on
/// at least two tasks at a milestone, normalised score return / 1000, stratified bootstrap intervals; the
/// performance profile at the last milestone any two variants share drawn into `out`.
fn across_tasks(entries: &[Entry], out: &Path) -> Result<Option<Across>> {
    use crate::aggregate::{iqm_across, poi_across, profile, runs_at};
    // Episode returns of suite tasks only (pretrain-explorers' entries are per body and not returns).
    let entries: Vec<Entry> = entries
        .iter()
        .filter(|e| e.task.parse::<bsp_env::TaskId>().is_ok())
        .cloned()
        .collect();
    let entries = &entries[..];
    if tasks_in_order(entries).len() < 2 {
        return Ok(None);
    }
    let mut variants: Vec<&str> = entries.iter().map(|e| e.variant.as_str()).collect();
    variants.sort();
    variants.dedup();
    let cell = |v: (f64, [f64; 2]), n: usize| {
        format!("{:.3} [{:.3}, {:.3}] ({n} tasks)", v.0, v.1[0], v.1[1])
    };
    let mut iqm_rows = Vec::new();
    let mut poi_rows = Vec::new();
    for v in &variants {
        let cells: Vec<String> = MILESTONES
            .iter()
            .map(|&s| {
                let r = runs_at(entries, v, s);
                if r.len() < 2 {
                    "-".into()
                } else {
                    cell(iqm_across(&r, s as u32), r.len())
                }
            })
            .collect();
        if cells.iter().any(|c| c != "-") {
            let tasks: Vec<String> = MILESTONES
                .iter()
                .map(|&s| runs_at(entries, v, s))
                .max_by_key(|r| r.len())
                .map(|r| {
                    let mut t: Vec<String> = r.keys().cloned().collect();
                    t.sort_by_key(|x| task_rank(x));
                    t
                })
                .unwrap_or_default();
            iqm_rows.push([
                v.to_string(),
                tasks.join(", "),
                cells[0].clone(),
                cells[1].clone(),
                cells[2].clone(),
            ]);
        }
        let twin = v.replacen("pretrained", "random", 1);
        if v.contains("pretrained") && variants.contains(&twin.as_str()) {
            let cells: Vec<String> = MILESTONES
                .iter()
                .map(|&s| {
                    let (x, y) = (runs_at(entries, v, s), runs_at(entries, &twin, s));
                    let n = x.keys().filter(|t| y.contains_key(*t)).count();
                    if n < 2 {
                        "-".into()
                    } else {
                        cell(poi_across(&x, &y, s as u32), n)
                    }
                })
                .collect();
            if cells.iter().any(|c| c != "-") {
                poi_rows.push([
                    format!("P({v} > {twin})"),
                    String::new(),
                    cells[0].clone(),
                    cells[1].clone(),
                    cells[2].clone(),
                ]);
            }
        }
    }
    let mut profile_stem = None;
    for &s in MILESTONES.iter().rev() {
        let curves: Vec<Curve> = variants
            .iter()
            .filter_map(|v| {
                let r = runs_at(entries, v, s);
                (r.len() >= 2).then(|| {
                    let taus: Vec<f64> = (0..=50).map(|i| i as f64 / 50.0).collect();
                    Curve {
                        label: v.to_string(),
                        points: profile(&r, &taus, s as u32),
                        seeds: Vec::new(),
                        markers: false,
                    }
                })
            })
            .collect();
        if curves.len() >= 2 {
            let stem = format!("profile_{}k", s / 1000);
            crate::plot_on(
                &out.join(&stem),
                &format!(
                    "performance profile at {}k steps, all tasks pooled (95% stratified bootstrap)",
                    s / 1000
                ),
                crate::XAxis {
                    desc: "normalised score tau (return / 1000)",
                    thousands: false,
                },
                "share of runs above tau",
                &curves,
            )?;
            profile_stem = Some(stem);
            break;
        }
    }
    Ok(Some(Across {
        iqm: iqm_rows,
        poi: poi_rows,
        profile: profile_stem,
    }))
}

/// The Markdown and HTML of the across-task section.
fn across_text(a: &Across) -> (String, String) {
    let header = ["variant", "tasks", "at 30k", "at 50k", "at 100k"];
    let note = "Normalised score = return / 1000 (DeepMind Control's maximum); IQM over every run of every task \
        pooled, the probability of improvement averaged over the tasks both variants have (rliable's), 95% \
        stratified bootstrap intervals (seeds resampled within each task, 2000 times); each task's evaluation at \
        the step or the first after it within 10k. Only variants on at least two tasks at a step.";
    let mut md = format!(
        "
## Across tasks (rliable-style aggregates)

{note}

| {} |
|{}|
",
        header.join(" | "),
        header.iter().map(|_| "---").collect::<Vec<_>>().join("|")
    );
    let mut html = format!(
        "<h2>Across tasks (rliable-style aggregates)</h2><p>{}</p><table><tr>",
        escape(note)
    );
    for h in header {
        html.push_str(&format!("<th>{h}</th>"));
    }
    html.push_str("</tr>");
    for r in a.iqm.iter().chain(&a.poi) {
        md.push_str(&format!(
            "| {} |
",
            r.join(" | ")
        ));
        html.push_str("<tr>");
        for c in r {
            html.push_str(&format!("<td>{}</td>", escape(c)));
        }
        html.push_str("</tr>");
    }
    html.push_str("</table>");
    if let Some(p) = &a.profile {
        let s = format!(
            "The performance profile (`{p}.png`, among the plots): the share of runs whose normalised score \
             exceeds each threshold."
        );
        md.push_str(&format!(
            "
{s}
"
        ));
        html.push_str(&format!("<p>{}</p>", inline_code(&s)));
    }
    (md, html)
}

pub fn run(args: ReportArgs) -> Result<()> {
    let dir = &args.dir;
    let mut summary = read_summary(dir)?;
    let mut joined = Vec::new();
    for w in &args.with {
        let other = read_summary(w)?;
        joined.push(format!("`{}` (`{}`)", other.experiment, other.command));
        summary.entries.extend(other.entries);
    }
    let out = args.out.clone().unwrap_or_else(|| dir.clone());
    if out.exists() && !out.is_dir() {
        anyhow::bail!(
            "--out {}: is a file; the report needs a directory to write report.html, report.md and the plots into",
            out.display()
        );
    }
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let published = published()?;
    let anchor_stems = anchor_plots(&out, &summary.entries, &published)?;
    let across = across_tasks(&summary.entries, &out)?;
    let (across_md, across_html) = across.as_ref().map(across_text).unwrap_or_default();
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(&out)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    pngs.sort_by_key(|p| png_order(p));
    if out != *dir {
        for e in std::fs::read_dir(dir)?.flatten() {
            if e.path().extension().is_some_and(|x| x == "png") {
                pngs.push(e.path());
            }
        }
    }
    // The table: every task x variant at 50k, 100k and its last step.
    let mut groups: Vec<(String, String)> = summary
        .entries
        .iter()
        .map(|e| (e.task.clone(), e.variant.clone()))
        .collect();
    groups.dedup();
    let mut rows = Vec::new();
    for (t, v) in &groups {
        let es: Vec<&Entry> = summary
            .entries
            .iter()
            .filter(|e| &e.task == t && &e.variant == v)
            .collect();
        let at = |k: usize| {
            es.iter().find(|e| e.step >= k).map_or("-".into(), |e| {
                format!(
                    "{:.2} [{:.2}, {:.2}] (step {})",
                    e.iqm, e.ci95[0], e.ci95[1], e.step
                )
            })
        };
        let last = es.last().expect("non-empty group");
        rows.push([
            t.clone(),
            v.clone(),
            at(50_000),
            at(100_000),
            format!(
                "{:.2} [{:.2}, {:.2}] (step {})",
                last.iqm, last.ci95[0], last.ci95[1], last.step
            ),
            last.seeds.to_string(),
        ]);
    }
    let header = ["task", "variant", "at 50k", "at 100k", "final", "seeds"];
    let mut configs: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    configs.sort();
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap_or_default();
    let anchors_text = "Published anchors (from `anchors/`, not produced here), drawn as markers at the steps they \
        were measured, with no line between them: TD-MPC2's and SAC's are the TD-MPC2 authors' per-seed results \
        averaged over seeds; their steps count environment control steps (action repeat multiplied in by the \
        authors), the unit of the curves here. URLB's ICM and CIC numbers are returns after 2M reward-free \
        pretraining steps and 100k DDPG fine-tuning steps, drawn at 100k.";
    // Markdown.
    let mut md = format!(
        "# Report: {}\n\nCommand: `{}`\n\n## Results\n\n| {} |\n|{}|\n",
        summary.experiment,
        summary.command,
        header.join(" | "),
        header.iter().map(|_| "---").collect::<Vec<_>>().join("|")
    );
    for r in &rows {
        md.push_str(&format!("| {} |\n", r.join(" | ")));
    }
    if !joined.is_empty() {
        md.push_str(&format!(
            "\nJoined from other experiments: {}.\n",
            joined.join("; ")
        ));
    }
    md.push_str("\nIQM over seeds with 95% bootstrap intervals (from `summary.json`).\n");
    md.push_str(&across_md);
    let beside = published_at_100k(&summary.entries, &published)?;
    let beside_header = [
        "task",
        "best here at 100k",
        "TD-MPC2 (published)",
        "SAC (TD-MPC2 authors)",
        "URLB ICM",
        "URLB CIC",
    ];
    if !beside.is_empty() {
        md.push_str(&format!(
            "\n## Beside the published results at 100k environment steps\n\n| {} |\n|{}|\n",
            beside_header.join(" | "),
            beside_header
                .iter()
                .map(|_| "---")
                .collect::<Vec<_>>()
                .join("|")
        ));
        for r in &beside {
            md.push_str(&format!("| {} |\n", r.join(" | ")));
        }
        md.push_str("\nPublished: the authors' mean over seeds at step 100,000 (their CSVs count environment steps); URLB's after 2M reward-free steps and 100k of DDPG fine-tuning.\n");
    }
    md.push_str(&format!("\n## Plots\n\n{anchors_text}\n\n"));
    for p in &pngs {
        let name = p.file_name().unwrap_or_default().to_string_lossy();
        md.push_str(&format!("![{name}]({name})\n\n"));
    }
    md.push_str("## The experiment's own reading\n\n");
    md.push_str(&readme.replace("\n# ", "\n### ").replacen("# ", "### ", 1));
    md.push_str("\n## Resolved configurations\n\n");
    for c in &configs {
        let text = std::fs::read_to_string(c)?;
        md.push_str(&format!(
            "### {}\n\n```toml\n{text}```\n\n",
            c.file_name().unwrap_or_default().to_string_lossy()
        ));
    }
    // HTML, plots embedded.
    let mut html = format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>bsp report: {e}</title><style>body{{font-family:sans-serif;\
         max-width:1000px;margin:2em auto;padding:0 1em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;\
         padding:3px 8px}}pre{{background:#f6f6f6;padding:8px;overflow-x:auto;white-space:pre-wrap}}img{{max-width:100%}}\
         </style></head><body><h1>Report: {e}</h1><p>Command: <code>{c}</code></p><h2>Results</h2><table><tr>",
        e = escape(&summary.experiment),
        c = escape(&summary.command)
    );
    for h in header {
        html.push_str(&format!("<th>{h}</th>"));
    }
    html.push_str("</tr>");
    for r in &rows {
        html.push_str("<tr>");
        for c in r {
            html.push_str(&format!("<td>{}</td>", escape(c)));
        }
        html.push_str("</tr>");
    }
    html.push_str(&format!(
        "</table>{}<p>IQM over seeds with 95% bootstrap intervals.</p>{across_html}{}<h2>Plots</h2><p>{}</p>",
        if joined.is_empty() {
            String::new()
        } else {
            format!(
                "<p>Joined from other experiments: {}.</p>",
                inline_code(&joined.join("; "))
            )
        },
        if beside.is_empty() {
            String::new()
        } else {
            let mut t = String::from(
                "<h2>Beside the published results at 100k environment steps</h2><table><tr>",
            );
            for h in beside_header {
                t.push_str(&format!("<th>{}</th>", escape(h)));
            }
            t.push_str("</tr>");
            for r in &beside {
                t.push_str("<tr>");
                for c in r {
                    t.push_str(&format!("<td>{}</td>", escape(c)));
                }
                t.push_str("</tr>");
            }
            t.push_str("</table><p>Published: the authors' mean over seeds at step 100,000 (their CSVs count environment steps); URLB's after 2M reward-free steps and 100k of DDPG fine-tuning.</p>");
            t
        },
        inline_code(anchors_text)
    ));
    for p in &pngs {
        let bytes = std::fs::read(p)?;
        html.push_str(&format!(
            "<figure><img alt=\"{n}\" src=\"data:image/png;base64,{}\"><figcaption>{n}</figcaption></figure>",
            base64(&bytes),
            n = escape(&p.file_name().unwrap_or_default().to_string_lossy())
        ));
    }
    html.push_str(&format!(
        "<h2>The experiment's own reading</h2><div class=\"readme\">{}</div><h2>Resolved configurations</h2>",
        markdown_html(&readme)
    ));
    for c in &configs {
        html.push_str(&format!(
            "<h3>{}</h3><pre class=\"toml\">{}</pre>",
            escape(&c.file_name().unwrap_or_default().to_string_lossy()),
            escape(&std::fs::read_to_string(c)?)
        ));
    }
    html.push_str("</body></html>\n");
    let hp = out.join("report.html");
    bsp_core::write_atomic(&hp, html.as_bytes())?;
    bsp_core::write_atomic(&out.join("report.md"), md.as_bytes())?;
    println!(
        "report: {} ({} plots{}; Markdown beside it)",
        hp.display(),
        pngs.len(),
        if anchor_stems.is_empty() {
            String::new()
        } else {
            format!(", {} with published anchors", anchor_stems.len())
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests;
