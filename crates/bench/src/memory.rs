//! `bsp bench memory --out DIR --label NAME -- bsp ARGS...`: runs a bsp command as a child and samples its
//! resident set size (VmRSS from /proc) at an interval, to show that a long run's memory stays flat. Writes
//! `DIR/NAME.csv` (seconds, rss_mib), `DIR/NAME.png`/`.svg` and `DIR/NAME.json` (first, median, last and peak RSS,
//! and the growth from the end of the first tenth of the run to its end).
use anyhow::{Context, Result, bail};
use bsp_results::{Curve, XAxis, plot_on};
use clap::Args;
use std::path::PathBuf;
use std::process::Command;

#[derive(Args)]
pub struct MemoryArgs {
    /// Directory for the CSV, plots and JSON.
    #[arg(long, default_value = ".")]
    out: PathBuf,
    /// File stem and plot title.
    #[arg(long, default_value = "memory")]
    label: String,
    /// Seconds between samples.
    #[arg(long, default_value_t = 5.0)]
    every: f64,
    /// The bsp arguments to run (after `--`).
    #[arg(last = true, required_unless_present = "replot")]
    command: Vec<String>,
    /// Only re-draw the plot of a CSV this command wrote (DIR/NAME.csv); runs nothing.
    #[arg(long, value_name = "CSV")]
    replot: Option<PathBuf>,
}

/// Re-draws the plot of a CSV written earlier (`--replot DIR/NAME.csv`) without running anything.
fn replot(csv: &std::path::Path) -> Result<()> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("cannot read {}", csv.display()))?;
    let samples: Vec<(f64, f64)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let (t, r) = l.split_once(',').context("a seconds,rss_mib line")?;
            Ok((t.parse()?, r.parse()?))
        })
        .collect::<Result<_>>()?;
    draw(&csv.with_extension(""), &samples)
}

fn draw(stem: &std::path::Path, samples: &[(f64, f64)]) -> Result<()> {
    let label = stem
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string();
    plot_on(
        stem,
        &format!("{label}: resident memory"),
        XAxis {
            desc: "seconds since start",
            thousands: false,
        },
        "RSS (MiB)",
        &[Curve {
            label,
            points: samples.iter().map(|&(t, r)| (t, r, r, r)).collect(),
            seeds: Vec::new(),
            markers: false,
        }],
    )
}

/// VmRSS of process `pid` in MiB (None once it has exited).
fn rss_mib(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn bench_memory(args: MemoryArgs) -> Result<()> {
    if let Some(csv) = &args.replot {
        return replot(csv);
    }
    anyhow::ensure!(
        args.every.is_finite() && args.every > 0.0,
        "--every must be a positive number of seconds"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let exe = std::env::current_exe()?;
    let mut child = Command::new(&exe)
        .args(&args.command)
        .spawn()
        .context("cannot start the command")?;
    let start = std::time::Instant::now();
    let mut samples: Vec<(f64, f64)> = Vec::new();
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if let Some(r) = rss_mib(child.id()) {
            samples.push((start.elapsed().as_secs_f64(), r));
        }
        std::thread::sleep(std::time::Duration::from_secs_f64(args.every));
    };
    if !status.success() {
        bail!("the command failed ({status}); no figures written");
    }
    anyhow::ensure!(samples.len() >= 2, "the command ended before two samples");
    let mut csv = String::from("seconds,rss_mib\n");
    for (t, r) in &samples {
        csv.push_str(&format!("{t:.1},{r:.1}\n"));
    }
    let stem = args.out.join(&args.label);
    std::fs::write(stem.with_extension("csv"), csv)?;
    let mut sorted: Vec<f64> = samples.iter().map(|s| s.1).collect();
    sorted.sort_by(f64::total_cmp);
    let tenth = samples[samples.len() / 10].1;
    let last = samples.last().expect("samples").1;
    let summary = serde_json::json!({
        "command": format!("bsp {}", args.command.join(" ")),
        "seconds": start.elapsed().as_secs_f64(),
        "samples": samples.len(),
        "rss_mib_first": samples[0].1,
        "rss_mib_at_tenth": tenth,
        "rss_mib_median": sorted[sorted.len() / 2],
        "rss_mib_last": last,
        "rss_mib_peak": sorted[sorted.len() - 1],
        "growth_mib_tenth_to_end": last - tenth,
    });
    std::fs::write(
        stem.with_extension("json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    draw(&stem, &samples)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
