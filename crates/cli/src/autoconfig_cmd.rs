//! `bsp probe`: a random-policy probe of a task and the defaults derived from it (spec 7.3).
use anyhow::{Context, Result};
use bsp_env::TaskId;
use bsp_pipeline::autoconfig;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct ProbeArgs {
    /// The task to probe (any registered task).
    #[arg(long)]
    task: TaskId,
    /// Full episodes of uniform random actions.
    #[arg(long, default_value_t = 5)]
    episodes: usize,
    /// The env's seed (the action stream derives from it).
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// Where to write the derived preset (TOML, one table of `--set` keys per command); default: print only.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the measurements and the derived values as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ProbeArgs) -> Result<()> {
    let p = autoconfig::measure(args.task, args.episodes, args.seed)?;
    let derived = autoconfig::derive(&p);
    let command = format!(
        "bsp probe --task {} --episodes {} --seed {}",
        args.task, args.episodes, args.seed
    );
    if args.json {
        let d: serde_json::Map<String, serde_json::Value> = derived
            .iter()
            .map(|(t, items)| {
                (
                    t.to_string(),
                    serde_json::to_value(items).expect("serialises"),
                )
            })
            .collect();
        println!("{}", serde_json::json!({"probe": p, "derived": d}));
    } else {
        println!(
            "{}: {} random-policy episodes, {} steps (seed {})",
            p.task, p.episodes, p.steps, p.seed
        );
        println!(
            "measured: action half-range {}, reward mean {:.4} std {:.4} max |r| {:.4}, return {:.1}, action jerk \
             {:.4}, obs-norm change p01 {:.3e} p50 {:.3e}, normaliser settled after {} steps",
            p.action_half_range,
            p.reward_mean,
            p.reward_std,
            p.reward_abs_max,
            p.return_mean,
            p.action_jerk,
            p.obs_norm_change_p01,
            p.obs_norm_change_p50,
            p.normaliser_warmup
        );
        for (table, items) in &derived {
            println!("[{table}]");
            for it in items {
                println!("  {} = {}    ({})", it.key, it.value, it.because);
            }
        }
    }
    if let Some(out) = &args.out {
        bsp_core::fs::write_atomic(out, autoconfig::preset_toml(&p, &command).as_bytes())
            .with_context(|| format!("cannot write {}", out.display()))?;
        if !args.json {
            println!("preset written to {}", out.display());
        }
    }
    Ok(())
}
