//! `bsp bench tdmpc2`: where a TD-MPC2 decision's time goes on this machine, per model size: one plan (MPPI at
//! the preset's settings, or the policy prior alone with `tdmpc2.plan = false`) and one update (batch 256, horizon
//! 3), each timed over `--reps` calls after a replay of random episodes is filled, with their multiply-adds and the
//! rate that makes. The environment steps per second of training follow as `action_repeat / (plan + update)`; an
//! evaluation episode costs 500 plans more.
use crate::median;
use anyhow::Result;
use bsp_agents::tdmpc2::{TdMpc2, TdRunConfig};
use clap::Args;
use std::time::Instant;

#[derive(Args)]
pub struct TdBenchArgs {
    /// Model sizes (the authors' presets, millions of parameters).
    #[arg(long, value_delimiter = ',', default_value = "1,5")]
    sizes: Vec<usize>,
    /// Timed plans and updates per round.
    #[arg(long, default_value_t = 20)]
    reps: usize,
    /// Timed rounds; medians are reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Overrides of the walker-stand preset (e.g. --set tdmpc2.num_samples=256), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    model_size: usize,
    params: usize,
    plan: bool,
    iterations: usize,
    num_samples: usize,
    plan_seconds: f64,
    plan_gmacs: f64,
    update_seconds: f64,
    update_gmacs: f64,
    /// Multiply-adds per second over plan + update.
    gmac_per_s: f64,
    /// Training env steps per second (action repeat / (plan + update)), evaluation not counted.
    train_sps: f64,
    /// Seconds of one 100k-step run: 50k decisions' plans and updates, plus 11 evaluations of `eval.episodes`
    /// 500-decision episodes.
    run_hours: f64,
}

pub fn bench_tdmpc2(args: TdBenchArgs) -> Result<()> {
    let preset =
        bsp_agents::presets::preset("tdmpc2", "walker-stand").expect("walker-stand TD-MPC2 preset");
    let mut rows = Vec::new();
    for &size in &args.sizes {
        let mut sets = vec![
            format!("tdmpc2.model_size={size}"),
            "tdmpc2.seed_steps=1000000".into(),
            "tdmpc2.log_every=500".into(),
        ];
        sets.extend(args.sets.iter().cloned());
        let cfg = TdRunConfig::parse(preset, &sets)?;
        let mut agent = TdMpc2::new(cfg.clone())?;
        // Two random episodes into the replay (no updates: seed steps not reached).
        agent.iterate()?;
        agent.iterate()?;
        let (mut plan_t, mut upd_t) = (Vec::new(), Vec::<f64>::new());
        for _ in 0..args.rounds {
            let t = Instant::now();
            for _ in 0..args.reps {
                agent.act_now()?;
            }
            plan_t.push(t.elapsed().as_secs_f64() / args.reps as f64);
            let t = Instant::now();
            for _ in 0..args.reps {
                agent.update()?;
            }
            upd_t.push(t.elapsed().as_secs_f64() / args.reps as f64);
        }
        let (plan_s, upd_s) = (median(plan_t), median(upd_t));
        let (pm, um) = agent.macs();
        let repeat = cfg.env.action_repeat as f64;
        let decisions = cfg.total_steps as f64 / repeat;
        let evals = (cfg.total_steps / cfg.eval.every.max(1)) as f64 + 1.0;
        let eval_plans = evals * cfg.eval.episodes as f64 * 1000.0 / repeat;
        let run_s = decisions * (plan_s + upd_s) + eval_plans * plan_s;
        let params = agent.model.enc.params.len()
            + agent.model.dynamics.params.len()
            + agent.model.reward.params.len()
            + agent.model.pi.params.len()
            + agent.model.qs.iter().map(|q| q.params.len()).sum::<usize>();
        rows.push(Row {
            model_size: size,
            params,
            plan: cfg.tdmpc2.plan,
            iterations: cfg.tdmpc2.iterations,
            num_samples: cfg.tdmpc2.num_samples,
            plan_seconds: plan_s,
            plan_gmacs: pm / 1e9,
            update_seconds: upd_s,
            update_gmacs: um / 1e9,
            gmac_per_s: (pm + um) / 1e9 / (plan_s + upd_s),
            train_sps: repeat / (plan_s + upd_s),
            run_hours: run_s / 3600.0,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!(
        "TD-MPC2 on walker-stand, one thread (median of {} rounds of {} calls)",
        args.rounds, args.reps
    );
    println!(
        "{:>5} {:>9} {:>5} {:>9} {:>8} {:>9} {:>8} {:>8} {:>8} {:>9}",
        "size", "params", "plan", "plan s", "GMAC", "update s", "GMAC", "GMAC/s", "sps", "100k h"
    );
    for r in &rows {
        println!(
            "{:>5} {:>9} {:>5} {:>9.4} {:>8.2} {:>9.4} {:>8.2} {:>8.1} {:>8.2} {:>9.1}",
            r.model_size,
            r.params,
            r.plan,
            r.plan_seconds,
            r.plan_gmacs,
            r.update_seconds,
            r.update_gmacs,
            r.gmac_per_s,
            r.train_sps,
            r.run_hours
        );
    }
    Ok(())
}
