//! A pretrained DPT backbone handed to a stage-2 agent, and the check that it fits the actor.
use crate::error::AgentError;
use bsp_core::ObsNormalizer;
use bsp_nn::{Backbone, DptConfig};

/// A pretrained DPT backbone and the observation normaliser it was trained with, handed in by stage 2
/// (`bsp_pipeline::finetune` reads them from a pretraining run; PPO never reads a pretraining directory).
pub struct Pretrained {
    pub backbone: Backbone,
    /// The architecture it was trained with (checked against `actor.dpt` and the task's dimensions).
    pub config: DptConfig,
    pub normalizer: ObsNormalizer,
    /// Where it came from, for error messages.
    pub source: String,
}

/// Refuses a pretrained backbone that does not fit the actor: another body's (named, with the command that
/// pretrains this one) or another architecture (each differing key named). `want` is the actor's DPT
/// configuration for the task's dimensions.
pub fn check_pretrained(
    p: &Pretrained,
    want: &DptConfig,
    task: &str,
    body: bsp_env::Body,
) -> Result<(), AgentError> {
    let (ds, da) = (want.obs_dim, want.act_dim);
    // The next-state query's parameterisation is not the actor's business (it reads the backbone only).
    let want = DptConfig {
        next_state_residual: p.config.next_state_residual,
        ..want.clone()
    };
    if p.config.act_dim == da && p.config.obs_dim.abs_diff(ds) == 1 {
        let (was, now) = if p.config.obs_dim > ds {
            ("true", "false")
        } else {
            ("false", "true")
        };
        return Err(AgentError::Config(format!(
            "{}: this DPT reads {} observation values and {task} gives {ds}: it was pretrained with \
             env.reward_in_obs = {was} (the full-observation ablation's reward feature) and this run has {now}; \
             fine-tune with the same setting (--set env.reward_in_obs={was})",
            p.source, p.config.obs_dim
        )));
    }
    if (p.config.obs_dim, p.config.act_dim) != (ds, da) {
        let body_of = |o: usize, a: usize| {
            bsp_env::Body::ALL
                .iter()
                .find(|b| b.obs_dim() == o && b.act_dim() == a)
                .map_or("another body".to_string(), |b| format!("the {b} body"))
        };
        return Err(AgentError::Config(format!(
            "{}: this DPT was pretrained on {} ({} observation, {} action values), but {} is a task of \
             {} ({ds}, {da}): a backbone only transfers within its body; pretrain on this task's body \
             (`bsp pretrain --body {}`)",
            p.source,
            body_of(p.config.obs_dim, p.config.act_dim),
            p.config.obs_dim,
            p.config.act_dim,
            task,
            body_of(ds, da),
            body
        )));
    }
    if p.config != want {
        let (a, b) = (
            serde_json::to_value(&p.config).expect("serialises"),
            serde_json::to_value(&want).expect("serialises"),
        );
        let diff: Vec<String> = a
            .as_object()
            .expect("a struct")
            .iter()
            .filter(|(k, v)| b.get(k.as_str()) != Some(v))
            .map(|(k, v)| format!("{k}: pretrained {v}, actor.dpt {}", b[k.as_str()]))
            .collect();
        return Err(AgentError::Config(format!(
            "{}: the pretrained DPT's architecture differs from actor.dpt ({}); set actor.dpt to the \
             pretraining run's [dpt] section",
            p.source,
            diff.join("; ")
        )));
    }
    Ok(())
}
