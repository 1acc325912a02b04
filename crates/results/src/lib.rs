//! bsp's results: the contract every experiment writes (per-seed CSVs, [`seeds`]; `summary.json` entries: IQM
//! over seeds with a 95% bootstrap interval; learning-curve plots as PNG and SVG, bar charts in [`bars`]; a results
//! directory staged and swapped in whole), the aggregates across tasks ([`aggregate`], rliable's), and `bsp report`
//! ([`report`]: the HTML and Markdown pages with the published anchors). Reads and writes files only: it runs no
//! job. Above bsp-core and bsp-env.
use anyhow::{Context, Result, bail};
use bsp_core::RandomState;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

pub mod aggregate;
pub mod bars;
pub mod report;
pub mod seeds;

/// The interquartile mean: the mean of the values left after cutting `floor(n / 4)` from each end (scipy's
/// `trim_mean(x, 0.25)`, which rliable uses).
pub fn iqm(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    mid.iter().sum::<f64>() / mid.len() as f64
}

/// 95% percentile-bootstrap interval of the IQM over seeds (2000 resamples of the seeds with replacement, from a
/// fixed stream). With one task per entry this is rliable's stratified bootstrap: the stratum is the task.
pub fn bootstrap_ci(values: &[f64], seed: u32) -> [f64; 2] {
    bootstrap_interval(values, seed, iqm)
}

/// 95% percentile-bootstrap interval of `stat` over `values` (2000 resamples with replacement from the stream
/// `seed`).
pub fn bootstrap_interval(values: &[f64], seed: u32, stat: impl Fn(&[f64]) -> f64) -> [f64; 2] {
    let n = values.len();
    let mut rng = RandomState::new(seed);
    let mut stats: Vec<f64> = (0..2000)
        .map(|_| {
            let sample: Vec<f64> = (0..n).map(|_| values[rng.below(n)]).collect();
            stat(&sample)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| stats[((q * (stats.len() - 1) as f64).round()) as usize];
    [at(0.025), at(0.975)]
}

/// The median (the mean of the middle two of an even count).
pub fn median(values: &[f64]) -> f64 {
    let mut w = values.to_vec();
    w.sort_by(f64::total_cmp);
    let n = w.len();
    if n % 2 == 1 {
        w[n / 2]
    } else {
        0.5 * (w[n / 2 - 1] + w[n / 2])
    }
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Entry {
    pub task: String,
    pub variant: String,
    /// Environment control steps.
    pub step: usize,
    pub seeds: usize,
    pub iqm: f64,
    pub ci95: [f64; 2],
    pub per_seed: Vec<f64>,
}

impl Entry {
    pub fn new(task: &str, variant: &str, step: usize, per_seed: Vec<f64>) -> Self {
        Self {
            task: task.into(),
            variant: variant.into(),
            step,
            seeds: per_seed.len(),
            iqm: iqm(&per_seed),
            ci95: bootstrap_ci(&per_seed, step as u32),
            per_seed,
        }
    }
}

/// Writes `dir/summary.json`.
pub fn write_summary(dir: &Path, experiment: &str, command: &str, entries: &[Entry]) -> Result<()> {
    let v = serde_json::json!({"experiment": experiment, "command": command, "entries": entries});
    let path = dir.join("summary.json");
    bsp_core::write_atomic(&path, serde_json::to_string_pretty(&v)?.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// A results directory being written: every file goes into a staging directory beside the target, which replaces
/// the target whole on [`Staged::commit`], so a results directory never mixes two runs' files. A target holding
/// another experiment's results, or this experiment's under another configuration, is refused unless `force`.
/// What a collect does not make is not lost with the old directory: a `bsp report` there is drawn again from the
/// new files, and the files of another tool ([`made_elsewhere`]) are carried over.
pub struct Staged {
    /// Where to write the files now.
    pub dir: PathBuf,
    target: PathBuf,
    /// The `## Reading` section a person wrote into the target's README, carried over when the configuration is
    /// the same (dropped with `--force`: it is about other numbers).
    reading: String,
    /// The old directory's files that a collect does not make, to carry over (empty with `--force`).
    carry: Vec<PathBuf>,
    /// Whether the old directory held a `bsp report` (drawn again after the commit).
    report: bool,
}

/// Whether a results directory's file `name` is made by something other than an experiment's collect or
/// `bsp report` (a script's diagnostics, a probe's output beside the results): not a per-seed CSV, a plot, a
/// recorded configuration, the summary, the comparisons, the README or the report.
pub fn made_elsewhere(name: &str) -> bool {
    let ext = name.rsplit_once('.').map_or("", |x| x.1);
    !(matches!(ext, "csv" | "png" | "svg")
        || (name.starts_with("config-") && ext == "toml")
        || matches!(
            name,
            "summary.json" | "comparisons.json" | "README.md" | "report.md" | "report.html"
        ))
}

/// `command` without the options that say where results go and which tasks a sitting of finetune-walker runs (it
/// carries the others over): `--results`, `--tasks`. Two commands that agree on the rest describe the same
/// configuration.
pub fn identity(command: &str) -> String {
    let mut out = Vec::new();
    let mut skip = false;
    for w in command.split_whitespace() {
        if skip {
            skip = false;
            continue;
        }
        if matches!(w, "--tasks" | "--results") {
            skip = true;
            continue;
        }
        out.push(w);
    }
    out.join(" ")
}

/// Starts writing the results of `experiment` (made by `command`) to `target`; see [`Staged`].
pub fn stage(target: &Path, experiment: &str, command: &str, force: bool) -> Result<Staged> {
    let name = target
        .file_name()
        .context("a results directory needs a name")?
        .to_string_lossy()
        .to_string();
    let mut reading = String::new();
    let nonempty = std::fs::read_dir(target)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if nonempty {
        let old: Option<serde_json::Value> = std::fs::read_to_string(target.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
        let refuse = |why: String| -> Result<Staged> {
            bail!(
                "{} {why}; pass --force to replace the whole directory, or choose another --results",
                target.display()
            )
        };
        match old {
            _ if force => {}
            None => {
                return refuse(
                    "holds files but no readable summary.json (not an experiment's results)".into(),
                );
            }
            Some(v) if v["experiment"].as_str() != Some(experiment) => {
                return refuse(format!(
                    "holds the results of experiment {}, not {experiment}",
                    v["experiment"]
                ));
            }
            Some(v) if identity(v["command"].as_str().unwrap_or_default()) != identity(command) => {
                return refuse(format!(
                    "holds results of another configuration (made by `{}`; this is `{command}`)",
                    v["command"].as_str().unwrap_or_default()
                ));
            }
            Some(_) => {
                reading = std::fs::read_to_string(target.join("README.md"))
                    .ok()
                    .and_then(|t| t.find("\n## Reading").map(|i| t[i..].to_string()))
                    .unwrap_or_default();
            }
        }
    }
    let (mut carry, mut report) = (Vec::new(), false);
    if nonempty && !force {
        for e in std::fs::read_dir(target)?.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name == "report.md" {
                report = true;
            } else if e.path().is_file() && made_elsewhere(&name) {
                carry.push(e.path());
            }
        }
        carry.sort();
    }
    let dir = target.with_file_name(format!(".{name}.staging"));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("cannot clear {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(Staged {
        dir,
        target: target.to_path_buf(),
        reading,
        carry,
        report,
    })
}

impl Staged {
    /// Whether the target's README had a `## Reading` section that this commit carries over.
    pub fn has_reading(&self) -> bool {
        !self.reading.is_empty()
    }

    /// Writes `README.md` from `text` (with the carried `## Reading` section) and puts the staged directory in the
    /// target's place; the old one goes only after the new one is complete.
    pub fn commit(self, readme: String) -> Result<PathBuf> {
        let path = self.dir.join("README.md");
        std::fs::write(&path, readme + &self.reading)
            .with_context(|| format!("cannot write {}", path.display()))?;
        for f in &self.carry {
            let to = self.dir.join(f.file_name().expect("a file"));
            if !to.exists() {
                std::fs::copy(f, &to)
                    .with_context(|| format!("cannot carry {} over", f.display()))?;
                println!("kept {} (not made by this collect)", f.display());
            }
        }
        let name = self
            .target
            .file_name()
            .expect("named")
            .to_string_lossy()
            .to_string();
        let old = self.target.with_file_name(format!(".{name}.old"));
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        if self.target.exists() {
            std::fs::rename(&self.target, &old)
                .with_context(|| format!("cannot move {} aside", self.target.display()))?;
        }
        std::fs::rename(&self.dir, &self.target)
            .with_context(|| format!("cannot move the results into {}", self.target.display()))?;
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        if self.report {
            crate::report::run(crate::report::ReportArgs {
                dir: self.target.clone(),
                out: None,
                with: Vec::new(),
            })
            .with_context(|| format!("cannot draw {}'s report again", self.target.display()))?;
        }
        Ok(self.target)
    }
}

/// One curve to draw: IQM and its interval per step, and optionally each seed's own curve.
#[derive(Clone, Debug)]
pub struct Curve {
    pub label: String,
    /// (step, iqm, lo, hi)
    pub points: Vec<(f64, f64, f64, f64)>,
    pub seeds: Vec<Vec<(f64, f64)>>,
    /// Drawn as markers at its points (with their range as an error bar), no line: numbers measured only at those
    /// steps, as published anchors are (a line between them would suggest values nobody measured).
    pub markers: bool,
}

impl Curve {
    /// From entries of one task and variant, sorted by step.
    pub fn from_entries(label: &str, entries: &[&Entry], with_seeds: bool) -> Self {
        let mut e: Vec<&&Entry> = entries.iter().collect();
        e.sort_by_key(|x| x.step);
        let n = e.iter().map(|x| x.per_seed.len()).min().unwrap_or(0);
        Self {
            label: label.into(),
            points: e
                .iter()
                .map(|x| (x.step as f64, x.iqm, x.ci95[0], x.ci95[1]))
                .collect(),
            seeds: if with_seeds {
                (0..n)
                    .map(|s| e.iter().map(|x| (x.step as f64, x.per_seed[s])).collect())
                    .collect()
            } else {
                Vec::new()
            },
            markers: false,
        }
    }
}

/// matplotlib's tab10, by position, for the curves [`color_of`] has no colour for.
const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The fixed colour of a variant or published curve, so that one name has one colour in every plot of every
/// experiment and report (tab20: a dark shade for an arm, the light one for its normaliser variant); None for a
/// label not in the table (a seed, a benchmark's series), which takes the plot's palette by position.
pub fn color_of(label: &str) -> Option<RGBColor> {
    Some(match label {
        "ppo-pretrained" | "ppo" => RGBColor(31, 119, 180),
        "ppo-pretrained-fresh-norm" => RGBColor(174, 199, 232),
        "ppo-random" | "random-gaussian" => RGBColor(255, 127, 14),
        "ppo-random-pretrained-norm" | "random-uniform" => RGBColor(255, 187, 120),
        "ppo-mlp" => RGBColor(44, 160, 44),
        "sac-pretrained" | "ddpg" | "bsp" => RGBColor(214, 39, 40),
        "full-obs" => RGBColor(23, 190, 207),
        "simnorm-off" => RGBColor(148, 103, 189),
        "smooth-off" => RGBColor(44, 160, 44),
        "hard-clip" => RGBColor(127, 127, 127),
        "dead-end-off" => RGBColor(255, 127, 14),
        "ddpg-noise-0.3" => RGBColor(255, 152, 150),
        "sac-hard" => RGBColor(60, 60, 60),
        "sac-soft" => RGBColor(0, 128, 128),
        "sac-pretrained-fresh-norm" => RGBColor(255, 152, 150),
        "sac-random" => RGBColor(148, 103, 189),
        "sac-mlp" => RGBColor(140, 86, 75),
        "sac-mlp-norm" => RGBColor(196, 156, 148),
        "sb3-sac" => RGBColor(227, 119, 194),
        "tdmpc2" | "TD-MPC2 (bsp)" => RGBColor(23, 190, 207),
        "TD-MPC2 (published)" | "TD-MPC2 (authors, mean and range over seeds)" => {
            RGBColor(127, 127, 127)
        }
        "SAC (published)" => RGBColor(188, 189, 34),
        "URLB ICM, 100k fine-tuning" => RGBColor(199, 199, 199),
        "URLB CIC, 100k fine-tuning" => RGBColor(219, 219, 141),
        _ => return None,
    })
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_axis: XAxis,
    y_desc: &str,
    curves: &[Curve],
) -> Result<(), Box<dyn std::error::Error>>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let xmax = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let all_y = curves.iter().flat_map(|c| {
        c.points
            .iter()
            .flat_map(|p| [p.2, p.3])
            .chain(c.seeds.iter().flatten().map(|p| p.1))
    });
    let (ymin, ymax) = all_y.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
        (a.min(y), b.max(y))
    });
    let pad = ((ymax - ymin) * 0.05).max(1e-9);
    let (ymin, ymax) = if ymin.is_finite() {
        (ymin - pad, ymax + pad)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..xmax * 1.02, ymin..ymax)?;
    chart
        .configure_mesh()
        .x_desc(x_axis.desc)
        .y_desc(y_desc)
        .x_label_formatter(&|x| {
            if x_axis.thousands {
                format!("{:.0}k", x / 1000.0)
            } else if xmax < 5.0 {
                // A unit interval (a score threshold): tenths.
                format!("{x:.1}")
            } else {
                format!("{x:.0}")
            }
        })
        .draw()?;
    for (i, c) in curves.iter().enumerate() {
        let color = color_of(&c.label).unwrap_or(COLORS[i % COLORS.len()]);
        if c.markers {
            for p in &c.points {
                if p.3 > p.2 {
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(p.0, p.2), (p.0, p.3)],
                        color.stroke_width(1),
                    )))?;
                }
            }
            chart
                .draw_series(
                    c.points
                        .iter()
                        .map(|p| Circle::new((p.0, p.1), 5, color.filled())),
                )?
                .label(c.label.clone())
                .legend(move |(x, y)| Circle::new((x + 10, y), 5, color.filled()));
            continue;
        }
        if let [p] = c.points.as_slice() {
            // A curve of one evaluation has no line to draw: its point, with its interval as a bar.
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(p.0, p.2), (p.0, p.3)],
                color.stroke_width(2),
            )))?;
            chart.draw_series(std::iter::once(Cross::new(
                (p.0, p.1),
                6,
                color.stroke_width(2),
            )))?;
        }
        if c.points.len() > 1 {
            let mut band: Vec<(f64, f64)> = c.points.iter().map(|p| (p.0, p.3)).collect();
            band.extend(c.points.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.18))))?;
        }
        for s in &c.seeds {
            chart.draw_series(LineSeries::new(
                s.iter().copied(),
                color.mix(0.35).stroke_width(1),
            ))?;
        }
        chart
            .draw_series(LineSeries::new(
                c.points.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))?
            .label(c.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    // With published markers, which sit anywhere on the plot, the legend goes to the corner that hides the fewest
    // drawn points (lower right, as every other plot has it, on a tie).
    let legend_at = if curves.iter().any(|c| c.markers) {
        legend_corner(curves, (0.0, xmax * 1.02), (ymin, ymax))
    } else {
        SeriesLabelPosition::LowerRight
    };
    chart
        .configure_series_labels()
        .position(legend_at)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// The corner of the plotting area where the legend box of `curves` covers the fewest of their points (IQM,
/// interval ends, seeds), lower right first on a tie. The box's size is estimated from the labels (plotters'
/// legend: about 7 px per character plus the swatch, 20 px per row, on a plotting area about 800 x 440 px).
pub(crate) fn legend_corner(curves: &[Curve], x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let chars = curves.iter().map(|c| c.label.len()).max().unwrap_or(0) as f64;
    let w = ((chars * 7.0 + 45.0) / 800.0).min(1.0) * (x.1 - x.0);
    let h = ((curves.len() as f64 * 20.0 + 12.0) / 440.0).min(1.0) * (y.1 - y.0);
    let points: Vec<(f64, f64)> = curves
        .iter()
        .flat_map(|c| {
            c.points
                .iter()
                .flat_map(|p| [(p.0, p.1), (p.0, p.2), (p.0, p.3)])
                .chain(c.seeds.iter().flatten().copied())
        })
        .collect();
    let corners = [
        (SeriesLabelPosition::LowerRight, x.1 - w, x.1, y.0, y.0 + h),
        (SeriesLabelPosition::UpperLeft, x.0, x.0 + w, y.1 - h, y.1),
        (SeriesLabelPosition::UpperRight, x.1 - w, x.1, y.1 - h, y.1),
        (SeriesLabelPosition::LowerLeft, x.0, x.0 + w, y.0, y.0 + h),
    ];
    let covered = |&(_, x0, x1, y0, y1): &(SeriesLabelPosition, f64, f64, f64, f64)| {
        points
            .iter()
            .filter(|p| p.0 >= x0 && p.0 <= x1 && p.1 >= y0 && p.1 <= y1)
            .count()
    };
    let best = corners
        .iter()
        .min_by_key(|c| covered(c))
        .expect("four corners");
    best.0.clone()
}

/// The x axis of a plot: its label, and whether its ticks read in thousands (environment steps).
#[derive(Clone, Copy)]
pub struct XAxis {
    pub desc: &'static str,
    pub thousands: bool,
}

const STEPS: XAxis = XAxis {
    desc: "environment steps",
    thousands: true,
};

/// Writes `stem.png` and `stem.svg` against environment steps.
pub fn plot(stem: &Path, title: &str, y_desc: &str, curves: &[Curve]) -> Result<()> {
    plot_on(stem, title, STEPS, y_desc, curves)
}

/// Writes `stem.png` and `stem.svg` against `x_axis`.
pub fn plot_on(
    stem: &Path,
    title: &str,
    x_axis: XAxis,
    y_desc: &str,
    curves: &[Curve],
) -> Result<()> {
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    draw(
        BitMapBackend::new(&png, (900, 540)).into_drawing_area(),
        title,
        x_axis,
        y_desc,
        curves,
    )
    .map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", png.display()))?;
    draw(
        SVGBackend::new(&svg, (900, 540)).into_drawing_area(),
        title,
        x_axis,
        y_desc,
        curves,
    )
    .map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", svg.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_trims_a_quarter_from_each_end() {
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0]), 2.5);
        assert_eq!(iqm(&[100.0, 1.0, 2.0, 3.0, -50.0]), 2.0);
        assert_eq!(iqm(&[7.0]), 7.0);
        let [lo, hi] = bootstrap_ci(&[1.0, 2.0, 3.0, 4.0, 5.0], 0);
        assert!(
            lo <= 3.0 && hi >= 3.0 && lo >= 1.0 && hi <= 5.0,
            "{lo} {hi}"
        );
        assert_eq!(bootstrap_ci(&[4.0; 5], 0), [4.0, 4.0]);
        // The steps-to-threshold table's statistic: a seed that never reaches the threshold counts as infinite.
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[1.0, f64::INFINITY]), f64::INFINITY);
        let [lo, hi] = bootstrap_interval(&[1.0, 2.0, f64::INFINITY], 9, median);
        assert!(lo >= 1.0 && hi == f64::INFINITY, "{lo} {hi}");
    }

    /// A curve of one evaluation (a seed stopped after its first) is drawn, as a cross with its interval: a line
    /// of one point draws nothing.
    #[test]
    fn a_curve_of_one_point_is_drawn() {
        let dir = std::env::temp_dir().join(format!("bsp-one-point-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let svg = |points: Vec<(f64, f64, f64, f64)>| {
            let curve = Curve {
                label: "sac-pretrained".into(),
                points,
                seeds: Vec::new(),
                markers: false,
            };
            plot(&dir.join("p"), "t", "y", &[curve]).unwrap();
            std::fs::read_to_string(dir.join("p.svg")).unwrap()
        };
        // The cross: two strokes of sac-pretrained's colour (#D62728); the one-point line is an invisible polyline.
        let cross = |s: &str| s.matches("<line opacity=\"1\" stroke=\"#D62728\"").count();
        assert_eq!(cross(&svg(vec![(0.0, 108.2, 100.0, 120.0)])), 2);
        assert_eq!(
            cross(&svg(vec![(0.0, 1.0, 1.0, 1.0), (10.0, 2.0, 2.0, 2.0)])),
            0
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
