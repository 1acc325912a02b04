//! bsp's lab: everything that runs many jobs. The committed experiments (seeds as `bsp` subprocesses, resumable,
//! carried across sittings, aggregated under the results contract of `bsp-results`), the spec files' generic runner
//! (`experiment_spec`), `bsp sweep` and the random rollouts. Above the pipeline and `bsp-results`; below only the
//! command line.
pub mod experiment;
pub mod experiment_linear_probes;
pub mod experiment_pretrain;
pub mod experiment_spec;
pub mod jobs;
pub mod rollout;
pub mod sweep;
