//! DDPG as in Stable-Baselines3 (deterministic tanh actor, Q(s, a) critic, target networks with Polyak averaging,
//! Gaussian exploration noise), as the off-policy exploration agent of pretraining (spec 3.2, 5.1): it learns from
//! transitions sampled from the trajectory buffer, their rewards supplied by the caller at sampling time.
use crate::burn_nets::{HostMlp, Mlp};
use crate::config::MlpConfig;
use crate::error::AgentError;
use crate::policy::{host, randn, smoothness_penalty, tensor1, tensor2};
use bsp_core::{RandomState, derive_seed};
use bsp_nn::optim::{AdamMoments, BurnAdam};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

/// The `[ddpg]` section.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    /// Gradient steps (critic + actor + target update) per round.
    pub updates_per_round: usize,
    pub batch_size: usize,
    pub gamma: f64,
    /// Polyak coefficient: target <- (1 - tau) target + tau online.
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Std of the Gaussian exploration noise, in units of half the action range.
    pub noise_std: f64,
    /// Smoothness (jerk) penalty lambda (spec 4.2) on mu(s_{t+1}) - mu(s_t) of consecutive sampled steps.
    pub smooth_coef: f64,
    pub adam_eps: f64,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        // SB3's DDPG defaults (lr 1e-3, tau 0.005, gamma 0.99, batch 256 in SB3 2.x; batch 128 here to fit the
        // intrinsic-reward cost, see the README), with Gaussian noise of std 0.1.
        Self {
            updates_per_round: 250,
            batch_size: 128,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            noise_std: 0.1,
            smooth_coef: 0.0,
            adam_eps: 1e-8,
        }
    }
}

impl DdpgConfig {
    pub fn validate(&self) -> Result<(), AgentError> {
        if self.updates_per_round == 0 || self.batch_size == 0 {
            return Err(AgentError::Config(
                "ddpg.updates_per_round and ddpg.batch_size must be at least 1".into(),
            ));
        }
        for (k, v, lo, hi) in [
            ("ddpg.gamma", self.gamma, 0.0, 1.0),
            ("ddpg.tau", self.tau, 0.0, 1.0),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(AgentError::Config(format!(
                    "{k} must be in [{lo}, {hi}], got {v}"
                )));
            }
        }
        for (k, v) in [
            ("ddpg.actor_lr", self.actor_lr),
            ("ddpg.critic_lr", self.critic_lr),
            ("ddpg.adam_eps", self.adam_eps),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(AgentError::Config(format!(
                    "{k} must be a positive number, got {v}"
                )));
            }
        }
        for (k, v) in [
            ("ddpg.noise_std", self.noise_std),
            ("ddpg.smooth_coef", self.smooth_coef),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(AgentError::Config(format!("{k} must be >= 0, got {v}")));
            }
        }
        Ok(())
    }
}

/// One sampled transition batch, observations already normalised: `obs`/`next_obs` `[B, obs_dim]`, `actions`
/// `[B, act_dim]` (as applied), `rewards` `[B]`, `terminal` `[B]` (no bootstrap), and for the smoothness term the
/// rows whose `next_obs` is a step of the same episode where an action was taken.
pub struct TransitionBatch {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminal: Vec<bool>,
    pub continues: Vec<bool>,
}

/// What one round of updates logged (means over its updates).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct DdpgStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub q_mean: f64,
    pub smoothness_loss: f64,
    pub updates: usize,
}

pub struct Ddpg {
    pub cfg: DdpgConfig,
    pub actor: Mlp,
    pub critic: Mlp,
    pub target_actor: Mlp,
    pub target_critic: Mlp,
    actor_optim: BurnAdam,
    critic_optim: BurnAdam,
    pub updates: usize,
    obs_dim: usize,
    act_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    device: Device,
}

/// Collects every float parameter's values in module order.
struct Collect(Vec<Vec<f32>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(host(param.val()));
    }
}

/// target <- (1 - tau) target + tau online, parameter by parameter in module order.
struct Polyak {
    online: std::vec::IntoIter<Vec<f32>>,
    tau: f32,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let online = self.online.next().expect("same architecture");
        let (shape, device) = (tensor.shape(), tensor.device());
        let mut w = host(tensor);
        for (t, o) in w.iter_mut().zip(&online) {
            *t = (1.0 - self.tau) * *t + self.tau * o;
        }
        Param::from_mapped_value(
            id,
            Tensor::from_data(TensorData::new(w, shape), &device),
            mapper,
        )
    }
}

/// `target` moved towards `online` by `tau` (same architecture).
pub fn polyak<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Polyak {
        online: c.0.into_iter(),
        tau: tau as f32,
    })
}

impl Ddpg {
    /// Fresh networks from the seed streams "ddpg-actor" and "ddpg-critic"; targets start as copies.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: DdpgConfig,
        actor_net: &MlpConfig,
        critic_net: &MlpConfig,
        obs_dim: usize,
        act_dim: usize,
        low: Vec<f64>,
        high: Vec<f64>,
        seed: u64,
        device: Device,
    ) -> Result<Self, AgentError> {
        cfg.validate()?;
        let actor = bsp_nn::seeded(&device, derive_seed(seed, "ddpg-actor", 0) as u64, || {
            Mlp::new(
                obs_dim,
                &actor_net.hidden,
                act_dim,
                actor_net.activation,
                0.01,
                &device,
            )
        });
        let critic = bsp_nn::seeded(&device, derive_seed(seed, "ddpg-critic", 0) as u64, || {
            Mlp::new(
                obs_dim + act_dim,
                &critic_net.hidden,
                1,
                critic_net.activation,
                1.0,
                &device,
            )
        });
        Ok(Self {
            actor_optim: BurnAdam::new(cfg.adam_eps),
            critic_optim: BurnAdam::new(cfg.adam_eps),
            target_actor: actor.clone(),
            target_critic: critic.clone(),
            actor,
            critic,
            cfg,
            updates: 0,
            obs_dim,
            act_dim,
            low,
            high,
            device,
        })
    }

    /// Scales tanh outputs in [-1, 1] to the action bounds.
    fn scale(&self, t: Tensor<2>) -> Tensor<2> {
        let da = self.act_dim;
        let dev = t.device();
        let half: Vec<f32> = (0..da)
            .map(|j| ((self.high[j] - self.low[j]) / 2.0) as f32)
            .collect();
        let mid: Vec<f32> = (0..da)
            .map(|j| ((self.high[j] + self.low[j]) / 2.0) as f32)
            .collect();
        t * tensor2(half, 1, da, &dev) + tensor2(mid, 1, da, &dev)
    }

    fn act_tensor(&self, actor: &Mlp, obs: Tensor<2>) -> Tensor<2> {
        self.scale(actor.forward(obs).tanh())
    }

    /// A host copy of the actor for acting.
    pub fn acting(&self) -> HostMlp {
        HostMlp::new(&self.actor.valid())
    }

    /// Exploration actions for normalised observations `obs` (`[n, obs_dim]`): mu(s) plus Gaussian noise, clipped.
    pub fn explore(&self, acting: &HostMlp, obs: &[f32], noise: &mut RandomState) -> Vec<f64> {
        let raw = acting.forward(obs);
        raw.iter()
            .enumerate()
            .map(|(i, &u)| {
                let j = i % self.act_dim;
                let half = (self.high[j] - self.low[j]) / 2.0;
                let mid = (self.high[j] + self.low[j]) / 2.0;
                let a = mid + half * (u as f64).tanh() + half * self.cfg.noise_std * randn(noise);
                a.clamp(self.low[j], self.high[j])
            })
            .collect()
    }

    /// One gradient step of the critic, then the actor, then both targets.
    pub fn update(&mut self, b: &TransitionBatch) -> Result<[f64; 4], AgentError> {
        let (ds, da, dev) = (self.obs_dim, self.act_dim, self.device.clone());
        let m = b.rewards.len();
        let inner = Device::flex();
        // Targets on the plain device: y = r + gamma (1 - terminal) Q'(s', mu'(s')).
        let next = tensor2(b.next_obs.clone(), m, ds, &inner);
        let ta = self.target_actor.valid();
        let tc = self.target_critic.valid();
        let next_a = self.scale(ta.forward(next.clone()).tanh());
        let q_next = host(tc.forward(Tensor::cat(vec![next, next_a], 1)));
        let y: Vec<f32> = (0..m)
            .map(|i| {
                let boot = if b.terminal[i] {
                    0.0
                } else {
                    self.cfg.gamma as f32
                };
                b.rewards[i] + boot * q_next[i]
            })
            .collect();
        let obs = tensor2(b.obs.clone(), m, ds, &dev);
        let act = tensor2(b.actions.clone(), m, da, &dev);
        let q = self
            .critic
            .forward(Tensor::cat(vec![obs.clone(), act], 1))
            .reshape([m]);
        let critic_loss = (q.clone() - tensor1(y, &dev)).powi_scalar(2).mean();
        let cl = host(critic_loss.clone())[0] as f64;
        let q_mean = host(q.mean())[0] as f64;
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critic);
        let (critic, _) =
            self.critic_optim
                .step(self.cfg.critic_lr, self.critic.clone(), grads, None);
        self.critic = critic;
        // Actor: maximise Q(s, mu(s)) (+ lambda * smoothness).
        let mu = self.act_tensor(&self.actor, obs.clone());
        let mut actor_loss = self
            .critic
            .forward(Tensor::cat(vec![obs, mu.clone()], 1))
            .mean()
            .neg();
        let mut sl = 0.0;
        if self.cfg.smooth_coef > 0.0 {
            let rows: Vec<usize> = (0..m).filter(|&i| b.continues[i]).collect();
            if !rows.is_empty() {
                let idx = burn::tensor::Tensor::<1, burn::tensor::Int>::from_data(
                    TensorData::new(rows.iter().map(|&i| i as i64).collect(), [rows.len()]),
                    &dev,
                );
                let now = mu.select(0, idx);
                let nxt: Vec<f32> = rows
                    .iter()
                    .flat_map(|&i| b.next_obs[i * ds..(i + 1) * ds].iter().copied())
                    .collect();
                let next_mu = self.act_tensor(&self.actor, tensor2(nxt, rows.len(), ds, &dev));
                let smooth = smoothness_penalty(now, next_mu);
                sl = host(smooth.clone())[0] as f64;
                actor_loss = actor_loss + smooth * self.cfg.smooth_coef;
            }
        }
        let al = host(actor_loss.clone())[0] as f64;
        if !(cl.is_finite() && al.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "DDPG update {} produced a non-finite loss (critic {cl}, actor {al}): lower ddpg.critic_lr / ddpg.actor_lr",
                self.updates + 1
            )));
        }
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        let (actor, _) = self
            .actor_optim
            .step(self.cfg.actor_lr, self.actor.clone(), grads, None);
        self.actor = actor;
        self.target_actor = polyak(self.target_actor.clone(), &self.actor, self.cfg.tau);
        self.target_critic = polyak(self.target_critic.clone(), &self.critic, self.cfg.tau);
        self.updates += 1;
        Ok([cl, al, q_mean, sl])
    }

    /// Optimiser moments of (actor, critic), for a checkpoint.
    pub fn moments(&self) -> [Vec<Option<AdamMoments>>; 2] {
        [
            self.actor_optim.export(&self.actor),
            self.critic_optim.export(&self.critic),
        ]
    }

    /// Puts back checkpointed networks and optimiser moments.
    pub fn restore(
        &mut self,
        nets: [Mlp; 4],
        moments: [Vec<Option<AdamMoments>>; 2],
        updates: usize,
    ) -> Result<(), AgentError> {
        let [actor, critic, target_actor, target_critic] = nets;
        let [ma, mc] = moments;
        self.actor_optim.import(&actor, ma)?;
        self.critic_optim.import(&critic, mc)?;
        (
            self.actor,
            self.critic,
            self.target_actor,
            self.target_critic,
        ) = (actor, critic, target_actor, target_critic);
        self.updates = updates;
        Ok(())
    }
}
