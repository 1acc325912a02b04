//! bsp's lab: everything that runs many jobs or reads their results. The committed experiments (seeds as `bsp`
//! subprocesses, resumable, aggregated under the results contract), the statistics and plots of `results/`
//! (IQM with bootstrap intervals), the HTML + Markdown report with the published anchors, and the speed benchmarks
//! against the Python peers. Above the pipeline; below only the command line.
pub mod aggregate;
pub mod bench;
pub mod bench_memory;
pub mod bench_playground;
pub mod bench_ppo;
pub mod bench_sac;
pub mod bench_tdmpc2;
pub mod experiment;
pub mod experiment_finetune;
pub mod experiment_linear_probes;
pub mod experiment_ppo;
pub mod experiment_pretrain;
pub mod experiment_spec;
pub mod experiment_tdmpc2;
pub mod jobs;
mod peer;
pub mod report;
pub mod results;
pub mod rollout;
pub mod sweep;

use std::path::PathBuf;

/// The repository root (for the reference scripts, the anchors and the venvs that `scripts/setup.py` makes).
pub fn repo_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}
