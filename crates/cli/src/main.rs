//! `bsp`: the command line of Body Schema Pretraining.
//!
//! Argument parsing and dispatch only: each subcommand's work is a library call (`bsp_pipeline`, `bsp_agents`,
//! `bsp_lab`, ...).
mod autoconfig_cmd;
mod dpt_cmd;
mod env_cmd;
mod pretrain_cmd;
mod rollout;
mod train_cmd;

use bsp_bench as bench;
use bsp_lab::{experiment, sweep};
use bsp_results::report;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bsp",
    version,
    about = "Body Schema Pretraining: reward-free body-dynamics pretraining for RL"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Random-policy rollouts of every task, printing returns and speed (a smoke check of the environments).
    Rollout(rollout::RolloutArgs),
    /// Inspect and check the environments.
    #[command(subcommand)]
    Env(env_cmd::EnvCommand),
    /// Train and inspect the Dynamics Predictor Transformer.
    #[command(subcommand)]
    Dpt(dpt_cmd::DptCommand),
    /// A random-policy probe of a task and the defaults derived from it (spec 7.3's auto-config).
    Probe(autoconfig_cmd::ProbeArgs),
    /// Stage 1: reward-free curiosity pretraining of the DPT on a body.
    Pretrain(pretrain_cmd::PretrainArgs),
    /// Stage 2 on a task with PPO, SAC or DDPG, reusing a pretraining run (or a random-init DPT): backbone,
    /// features, body model, data.
    Finetune(train_cmd::FinetuneArgs),
    /// Train an agent on a task from scratch: PPO, SAC, DDPG or TD-MPC2.
    Train(train_cmd::TrainArgs),
    /// Run a committed experiment (seeds in parallel, resumable) and write results/NAME/.
    Experiment(experiment::ExperimentArgs),
    /// An experiment spec file run here, or as Slurm job arrays (--slurm) of its pretraining runs and its runs.
    Sweep(sweep::SweepArgs),
    /// An HTML + Markdown report of a results directory, with the published anchors on the same axes.
    Report(report::ReportArgs),
    /// Speed benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

/// Whether a long command prints one line per update or round: asked for (`--log`), or stderr is not a terminal
/// (where a progress bar would show nothing until the end).
fn line_log(asked: bool) -> bool {
    use std::io::IsTerminal;
    asked || !std::io::stderr().is_terminal()
}

/// SIGINT and SIGTERM ask the running command to stop at its next checkpoint (a second one ends it at once).
fn install_stop_handlers() {
    let flag = bsp_core::rundir::stop_handle();
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registered first, so it sees the flag as the previous signal left it: set means this is the second.
        let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone());
        let _ = signal_hook::flag::register(sig, flag.clone());
    }
}

fn main() {
    let cli = Cli::parse();
    install_stop_handlers();
    let result = match cli.command {
        Command::Rollout(args) => rollout::run(args),
        Command::Probe(args) => autoconfig_cmd::run(args),
        Command::Env(cmd) => env_cmd::run(cmd),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Dpt(cmd) => dpt_cmd::run(cmd),
        Command::Pretrain(args) => pretrain_cmd::run(args),
        Command::Train(args) => train_cmd::run(args),
        Command::Finetune(args) => train_cmd::finetune(args),
        Command::Report(args) => report::run(args),
        Command::Sweep(args) => sweep::run(args),
        Command::Experiment(args) => experiment::run(args),
    };
    if let Err(e) = result {
        if bsp_core::rundir::stop_requested() {
            eprintln!("stopped: {e:#}");
            std::process::exit(130);
        }
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
