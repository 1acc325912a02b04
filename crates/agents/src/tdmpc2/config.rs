//! TD-MPC2's run configuration (`TdRunConfig`, the `[tdmpc2]` section), the model sizes and the presets.
use super::*;

/// `algo = "tdmpc2"`: the key that makes a configuration file a TD-MPC2 run's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TdAlgo {
    Tdmpc2,
}

/// A TD-MPC2 run (`bsp train --algo tdmpc2`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TdRunConfig {
    pub algo: TdAlgo,
    #[serde(default)]
    pub seed: u64,
    /// Environment control steps (a decision counts `env.action_repeat` of them; the authors use 2).
    pub total_steps: usize,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub tdmpc2: TdConfig,
    #[serde(default)]
    pub eval: EvalConfig,
}

/// The `[tdmpc2]` section; defaults are the authors' `config.yaml` (model size 5).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TdConfig {
    /// The authors' presets by parameter count: 1, 5, 19, 48 or 317 (millions).
    pub model_size: usize,
    /// Overrides of the preset's widths (None: the preset's), as the authors' keys of the same names.
    pub enc_dim: Option<usize>,
    pub mlp_dim: Option<usize>,
    pub latent_dim: Option<usize>,
    pub num_q: Option<usize>,
    /// Plan with MPPI (false: act with the policy prior alone).
    pub plan: bool,
    pub batch_size: usize,
    pub horizon: usize,
    pub rho: f64,
    pub lr: f64,
    pub enc_lr_scale: f64,
    pub grad_clip_norm: f64,
    pub tau: f64,
    /// None: the authors' heuristic from the episode length in decisions, clamp((L/5 - 1)/(L/5), 0.95, 0.995).
    pub discount: Option<f64>,
    pub buffer_size: usize,
    /// Decisions of uniform random actions (and the updates at once after them); None: max(1000, 5 x episode
    /// length in decisions), the authors' rule.
    pub seed_steps: Option<usize>,
    pub consistency_coef: f64,
    pub reward_coef: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    pub log_std_min: f64,
    pub log_std_max: f64,
    pub num_bins: usize,
    pub vmin: f64,
    pub vmax: f64,
    pub simnorm_dim: usize,
    pub dropout: f64,
    pub iterations: usize,
    pub num_samples: usize,
    pub num_elites: usize,
    pub num_pi_trajs: usize,
    pub min_std: f64,
    pub max_std: f64,
    pub temperature: f64,
    /// Decisions per logged iteration (one line of metrics.jsonl; checkpoints fall between iterations).
    pub log_every: usize,
}

impl Default for TdConfig {
    fn default() -> Self {
        Self {
            model_size: 5,
            enc_dim: None,
            mlp_dim: None,
            latent_dim: None,
            num_q: None,
            plan: true,
            batch_size: 256,
            horizon: 3,
            rho: 0.5,
            lr: 3e-4,
            enc_lr_scale: 0.3,
            grad_clip_norm: 20.0,
            tau: 0.01,
            discount: None,
            buffer_size: 1_000_000,
            seed_steps: None,
            consistency_coef: 20.0,
            reward_coef: 0.1,
            value_coef: 0.1,
            entropy_coef: 1e-4,
            log_std_min: -10.0,
            log_std_max: 2.0,
            num_bins: 101,
            vmin: -10.0,
            vmax: 10.0,
            simnorm_dim: 8,
            dropout: 0.01,
            iterations: 6,
            num_samples: 512,
            num_elites: 64,
            num_pi_trajs: 24,
            min_std: 0.05,
            max_std: 2.0,
            temperature: 0.5,
            log_every: 500,
        }
    }
}

/// The widths of a model-size preset (the authors' `MODEL_SIZE`): encoder width, MLP width, latent, encoder
/// layers, Q functions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub enc_dim: usize,
    pub mlp_dim: usize,
    pub latent_dim: usize,
    pub num_enc_layers: usize,
    pub num_q: usize,
}

pub fn model_dims(size: usize) -> Option<Dims> {
    let d = |enc_dim, mlp_dim, latent_dim, num_enc_layers, num_q| Dims {
        enc_dim,
        mlp_dim,
        latent_dim,
        num_enc_layers,
        num_q,
    };
    Some(match size {
        1 => d(256, 384, 128, 2, 2),
        5 => d(256, 512, 512, 2, 5),
        19 => d(1024, 1024, 768, 3, 5),
        48 => d(1792, 1792, 768, 4, 5),
        317 => d(4096, 4096, 1376, 5, 8),
        _ => return None,
    })
}

/// The smallest TD-MPC2 that runs every path of the agent in seconds (widths 32 and 16, batches of 16, 32 planner
/// samples over 2 iterations): the tests' configuration, before their steps, ensemble and evaluation settings.
pub const TINY: [&str; 8] = [
    "tdmpc2.enc_dim=32",
    "tdmpc2.mlp_dim=32",
    "tdmpc2.latent_dim=16",
    "tdmpc2.batch_size=16",
    "tdmpc2.num_samples=32",
    "tdmpc2.num_elites=8",
    "tdmpc2.num_pi_trajs=4",
    "tdmpc2.iterations=2",
];

/// Whether TOML text is a TD-MPC2 configuration (its `algo` key says "tdmpc2").
pub fn is_tdmpc2(text: &str) -> bool {
    crate::config::algo_of(text).as_deref() == Some("tdmpc2")
}

crate::config::run_config_file!(TdRunConfig);

impl TdRunConfig {
    /// The preset's widths with the overrides applied.
    pub fn dims(&self) -> Dims {
        let t = &self.tdmpc2;
        let d = model_dims(t.model_size).expect("validated model size");
        Dims {
            enc_dim: t.enc_dim.unwrap_or(d.enc_dim),
            mlp_dim: t.mlp_dim.unwrap_or(d.mlp_dim),
            latent_dim: t.latent_dim.unwrap_or(d.latent_dim),
            num_enc_layers: d.num_enc_layers,
            num_q: t.num_q.unwrap_or(d.num_q),
        }
    }

    pub fn mppi(&self) -> MppiConfig {
        let t = &self.tdmpc2;
        MppiConfig {
            horizon: t.horizon,
            samples: t.num_samples,
            elites: t.num_elites,
            iterations: t.iterations,
            pi_trajs: t.num_pi_trajs,
            min_std: t.min_std as f32,
            max_std: t.max_std as f32,
            temperature: t.temperature as f32,
        }
    }

    /// Decisions the run makes.
    pub(super) fn decisions(&self) -> usize {
        self.total_steps.div_ceil(self.env.action_repeat.max(1))
    }

    pub fn validate(&self) -> Result<(), AgentError> {
        self.env.validate()?;
        let t = &self.tdmpc2;
        if model_dims(t.model_size).is_none() {
            return Err(AgentError::Config(format!(
                "tdmpc2.model_size must be one of the authors' presets 1, 5, 19, 48, 317 (millions of parameters), \
                 got {}",
                t.model_size
            )));
        }
        if self.env.dead_end.enabled {
            return Err(AgentError::Config(
                "TD-MPC2 bootstraps through every step (no termination): set env.dead_end.enabled = false".into(),
            ));
        }
        let (body, tasks) = self.env.tasks()?;
        if tasks.len() != 1 {
            return Err(AgentError::Config(format!(
                "env.task: TD-MPC2 trains on one task, not the {body} body's cycle"
            )));
        }
        require_counts(&[("total_steps", self.total_steps)])?;
        require_counts(&keyed!(
            t,
            "tdmpc2",
            [
                batch_size,
                horizon,
                buffer_size,
                iterations,
                num_samples,
                num_elites,
                simnorm_dim,
                log_every
            ]
        ))?;
        require_counts(&[("eval.episodes", self.eval.episodes)])?;
        if t.num_pi_trajs >= t.num_samples || t.num_elites > t.num_samples {
            return Err(AgentError::Config(format!(
                "tdmpc2: num_pi_trajs ({}) must be below num_samples ({}) and num_elites ({}) at most it",
                t.num_pi_trajs, t.num_samples, t.num_elites
            )));
        }
        let d = self.dims();
        if d.enc_dim == 0 || d.mlp_dim == 0 || d.latent_dim == 0 || d.num_q < 2 {
            return Err(AgentError::Config(
                "tdmpc2: enc_dim, mlp_dim and latent_dim must be at least 1 and num_q at least 2 (targets read two \
                 Q functions)"
                    .into(),
            ));
        }
        if !d.latent_dim.is_multiple_of(t.simnorm_dim) {
            return Err(AgentError::Config(format!(
                "tdmpc2.simnorm_dim ({}) must divide the latent width ({})",
                t.simnorm_dim, d.latent_dim
            )));
        }
        if t.num_bins < 2 || !(t.vmin.is_finite() && t.vmax.is_finite() && t.vmin < t.vmax) {
            return Err(AgentError::Config(
                "tdmpc2.num_bins must be at least 2 and tdmpc2.vmin below tdmpc2.vmax (discrete regression)".into(),
            ));
        }
        for (k, v) in keyed!(t, "tdmpc2", [rho, tau, dropout]) {
            if !(0.0..=1.0).contains(&v) || (k == "tdmpc2.dropout" && v >= 1.0) {
                return Err(AgentError::Config(format!(
                    "{k} must be in [0, 1), got {v}"
                )));
            }
        }
        if let Some(g) = t.discount
            && !(0.0..1.0).contains(&g)
        {
            return Err(AgentError::Config(format!(
                "tdmpc2.discount must be in [0, 1), got {g}"
            )));
        }
        require_positive(&keyed!(
            t,
            "tdmpc2",
            [
                lr,
                enc_lr_scale,
                grad_clip_norm,
                min_std,
                max_std,
                temperature
            ]
        ))?;
        require_nonnegative(&keyed!(
            t,
            "tdmpc2",
            [consistency_coef, reward_coef, value_coef, entropy_coef]
        ))?;
        if t.min_std > t.max_std
            || !(t.log_std_min.is_finite()
                && t.log_std_max.is_finite()
                && t.log_std_min < t.log_std_max)
        {
            return Err(AgentError::Config(
                "tdmpc2: min_std must not exceed max_std, and log_std_min must be below log_std_max".into(),
            ));
        }
        let ds = body.obs_dim() as f64;
        let need = bsp_core::memory::Need {
            what: "the replay buffer",
            keys: "tdmpc2.buffer_size (or the run's decisions, total_steps / env.action_repeat, if fewer)",
            bytes: t.buffer_size.min(self.decisions()) as f64
                * (ds + body.act_dim() as f64 + 1.0)
                * 4.0,
        };
        bsp_core::memory::check_fits(&[need], None)?;
        Ok(())
    }
}
