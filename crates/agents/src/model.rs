//! Model reuse (issue 39, `finetune.model`): stage 1's DPT as a body model that imagines part of every SAC batch,
//! the way MBPO (Janner et al. 2019) uses its learnt ensemble. Every `finetune.model_every` collected transitions
//! (once SAC's updates have started) a generation runs:
//! 1. the model's one-step error on the newest real transitions, with their own actions, as a share of
//!    copy-last's (stage 1's measure, in the model's normalised space), and the reward model's squared error on
//!    their rewards, both before anything trains on them (logged as `model_error_ratio`, `reward_model_mse`);
//! 2. the reward model, an MLP from the normalised next state and the action to the reward, takes
//!    `model_every` Adam steps on real replay batches (the first generation [`REWARD_WARMUP`]);
//! 3. with `finetune.model_lr`, `finetune.model_updates` AdamW steps of the DPT's next-state loss on real replay
//!    windows (the model keeps learning the task's states; frozen otherwise);
//! 4. `finetune.model_rollouts` rollouts from uniformly drawn real replay states, `finetune.model_horizon` steps
//!    each: the current policy samples an action, the DPT predicts the next state from the state's real history
//!    window (`finetune.model_history` steps; its own predictions extend it after the first step), the reward
//!    model scores the transition. They go to the imagined pool, which keeps the last `finetune.model_keep`
//!    generations.
//!
//! Each SAC batch then takes `round(model_ratio B)` rows from the pool and the rest from the replay.
//!
//! Rewards come from the learnt reward model on every task: walker-walk, walker-run and cheetah-run reward the
//! centre-of-mass speed, which their observations lack (docs/environments.md, "Reward inputs"); walker-stand's
//! torso height and uprightness are in the observation, so its reward could be computed exactly, but the same
//! learnt model serves it. Imagined transitions never terminate: no task here terminates (walker, cheetah and
//! humanoid episodes end at the time limit only).
use crate::config::ModelSettings;
use crate::error::AgentError;
use crate::host_mlp::{Acts, Net};
use crate::sac::Replay;
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_nn::host::adam::BlockAdam;
use bsp_nn::host::dpt::{HostDpt, Windows, Workspace};
use std::path::Path;

/// The reward model's hidden layers (ReLU).
pub const REWARD_HIDDEN: [usize; 2] = [256, 256];
pub const REWARD_LR: f64 = 1e-3;
pub const REWARD_BATCH: usize = 256;
/// The reward model's Adam steps in the first generation (later ones take `model_every`).
pub const REWARD_WARMUP: usize = 1000;
/// Windows per DPT update (stage 1's batch) and its AdamW weight decay (stage 1's).
pub const MODEL_BATCH: usize = 64;
pub const MODEL_WEIGHT_DECAY: f64 = 1e-4;
/// Windows per model forward pass.
const CHUNK: usize = 256;

/// Actions in [-1, 1] sampled for rows of SAC-normalised states with standard normal noise `[B, A]`.
pub type Policy<'a> = &'a dyn Fn(&[f32], &[f32]) -> Vec<f32>;

/// What the last generation measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelStats {
    /// The model's one-step squared error on the newest real transitions over copy-last's (model-normalised
    /// space; 1 = no better than predicting no change).
    pub error_ratio: f64,
    /// The reward model's mean squared error on those transitions' rewards.
    pub reward_mse: f64,
    /// Mean next-state loss of the generation's DPT updates (0 when the model is frozen).
    pub dpt_loss: f64,
}

/// Everything of a [`BodyModel`] a checkpoint keeps beside its tensors.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelState {
    pub generations: usize,
    pub last_at: usize,
    pub stats: ModelStats,
    pub rng: RandomState,
    pub pool: (usize, usize),
    pub reward_adam_steps: u64,
    pub dpt_adam_steps: Option<u64>,
}

pub struct BodyModel {
    pub set: ModelSettings,
    pub net: HostDpt,
    ws: Workspace,
    /// Stage 1's normaliser, frozen: the space the DPT reads and predicts in.
    pub normalizer: ObsNormalizer,
    pub reward: Net,
    reward_opt: BlockAdam,
    dpt_opt: Option<BlockAdam>,
    /// The imagined transitions (raw observations, actions in [-1, 1], as the replay keeps them).
    pub pool: Replay,
    pub rng: RandomState,
    pub generations: usize,
    /// Collected transitions when the last generation ran.
    pub last_at: usize,
    pub stats: ModelStats,
    obs_dim: usize,
    act_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
}

/// A batch of model windows, `[B, L, ...]` left-padded, each window's newest action still to be written.
struct ModelWindows {
    len: usize,
    states: Vec<f32>,
    actions: Vec<f32>,
    valid: Vec<usize>,
}

impl ModelWindows {
    /// The host engine's view: every token unmasked (the newest action given).
    fn view(&self) -> Windows<'_> {
        Windows {
            len: self.len,
            states: &self.states,
            actions: &self.actions,
            valid: &self.valid,
            mask: None,
        }
    }
}

impl BodyModel {
    /// The model of `set.run`'s `dpt/` (its weights, or with `set.random` the same architecture's drawn from
    /// `seed`), its normaliser, a fresh reward model and an empty pool. Refuses a run of another body by name.
    pub fn load(
        set: ModelSettings,
        seed: u64,
        (obs_dim, act_dim): (usize, usize),
        (low, high): (&[f64], &[f64]),
        threads: usize,
    ) -> Result<Self, AgentError> {
        let dir = Path::new(&set.run).join("dpt");
        let pre = HostDpt::load(&dir).map_err(|e| {
            AgentError::RunDir(format!(
                "finetune.model = {:?}: {e}; name a finished `bsp pretrain` run directory",
                set.run
            ))
        })?;
        if pre.cfg.obs_dim != obs_dim || pre.cfg.act_dim != act_dim {
            return Err(AgentError::Config(format!(
                "finetune.model = {:?}: its DPT reads {}-wide states and {}-wide actions, this task's are {obs_dim} \
                 and {act_dim}: give a pretraining run of this task's body",
                set.run, pre.cfg.obs_dim, pre.cfg.act_dim
            )));
        }
        let normalizer = ObsNormalizer::load(&dir.join("normalizer.json"), obs_dim)?;
        let net = if set.random {
            let dpt = pre.cfg.init(
                derive_seed(seed, "sac-model-dpt", 0) as u64,
                &burn::tensor::Device::flex(),
            )?;
            HostDpt::from_burn(&dpt, &pre.cfg, true)?
        } else {
            pre
        };
        let mut init = RandomState::new(derive_seed(seed, "sac-model-reward", 0));
        let reward = Net::new(obs_dim + act_dim, &REWARD_HIDDEN, 1, false, &mut init);
        let reward_opt = BlockAdam::new(reward.params.len(), 1e-8, 0.0);
        let dpt_opt = set
            .lr
            .map(|_| BlockAdam::new(net.params.len(), 1e-8, MODEL_WEIGHT_DECAY));
        let cap = set.rollouts * set.horizon * set.keep;
        Ok(Self {
            pool: Replay::new(cap, obs_dim, act_dim, 0),
            set,
            net,
            ws: Workspace::new(threads),
            normalizer,
            reward,
            reward_opt,
            dpt_opt,
            rng: RandomState::new(derive_seed(seed, "sac-model", 0)),
            generations: 0,
            last_at: 0,
            stats: ModelStats::default(),
            obs_dim,
            act_dim,
            low: low.to_vec(),
            high: high.to_vec(),
        })
    }

    /// Whether a generation is due with `transitions` collected.
    pub fn due(&self, transitions: usize) -> bool {
        self.generations == 0 || transitions >= self.last_at + self.set.every
    }

    /// `x` (raw, f32) in the model's normalised space.
    fn model_norm(&self, raw: &[f32]) -> Vec<f32> {
        let mut x: Vec<f64> = raw.iter().map(|&v| v as f64).collect();
        for row in x.chunks_mut(self.obs_dim) {
            self.normalizer.normalize(row);
        }
        x.into_iter().map(|v| v as f32).collect()
    }

    /// The windows of the history that ends in replay slot `i` for each `i` of `slots`: up to `len - 1` earlier
    /// (state, action) pairs of the same episode and the slot's state, model-normalised, actions in the env's
    /// bounds; each window's newest action is left zero.
    fn replay_windows(&self, rb: &Replay, slots: &[usize]) -> ModelWindows {
        let (l, ds, da) = (self.set.history, self.obs_dim, self.act_dim);
        let mut w = ModelWindows {
            len: l,
            states: vec![0.0; slots.len() * l * ds],
            actions: vec![0.0; slots.len() * l * da],
            valid: Vec::with_capacity(slots.len()),
        };
        for (b, &i) in slots.iter().enumerate() {
            let mut chain = vec![i];
            while chain.len() < l {
                match rb.prev(*chain.last().expect("chain")) {
                    Some(p) => chain.push(p),
                    None => break,
                }
            }
            let v = chain.len();
            for (k, &slot) in chain.iter().rev().enumerate() {
                let t = b * l + l - v + k;
                let s = self.model_norm(&rb.obs[slot * ds..(slot + 1) * ds]);
                w.states[t * ds..(t + 1) * ds].copy_from_slice(&s);
                if k + 1 < v {
                    let a = crate::policy::to_bounds(
                        &rb.actions[slot * da..(slot + 1) * da],
                        &self.low,
                        &self.high,
                    );
                    for (dst, src) in w.actions[t * da..(t + 1) * da].iter_mut().zip(a) {
                        *dst = src as f32;
                    }
                }
            }
            w.valid.push(v);
        }
        w
    }

    /// Writes `actions` (`[B, A]` in [-1, 1]) as each window's newest action (in the env's bounds).
    fn set_newest(&self, w: &mut ModelWindows, actions: &[f32]) {
        let (l, da) = (w.len, self.act_dim);
        for (b, a) in actions.chunks_exact(da).enumerate() {
            let env = crate::policy::to_bounds(a, &self.low, &self.high);
            let t = b * l + l - 1;
            for (dst, src) in w.actions[t * da..(t + 1) * da].iter_mut().zip(env) {
                *dst = src as f32;
            }
        }
    }

    /// `[B, obs_dim]` model-normalised next-state predictions (kept inside the normaliser's clip).
    fn predict(&mut self, w: &ModelWindows) -> Vec<f32> {
        let mut p = self.net.next_state_prediction(&mut self.ws, &w.view());
        if let Some(c) = self.normalizer.clip {
            let c = c as f32;
            p.iter_mut().for_each(|v| *v = v.clamp(-c, c));
        }
        p
    }

    /// Raw observations of model-normalised rows.
    fn model_denorm(&self, z: &[f32]) -> Vec<f32> {
        let mut x: Vec<f64> = z.iter().map(|&v| v as f64).collect();
        for row in x.chunks_mut(self.obs_dim) {
            self.normalizer.denormalize(row);
        }
        x.into_iter().map(|v| v as f32).collect()
    }

    /// The reward model's input rows `[next state (SAC-normalised), action]`.
    fn reward_input(&self, next_norm: &[f32], actions: &[f32]) -> Vec<f32> {
        crate::sac::concat_rows(next_norm, self.obs_dim, actions, self.act_dim)
    }

    /// One generation (see the module's description) from the real transitions of `rb` with `transitions`
    /// collected so far. `norm` maps raw observation rows into SAC's normalised space; `policy` is the current
    /// actor's sampler.
    pub fn generate(
        &mut self,
        rb: &Replay,
        transitions: usize,
        norm: &dyn Fn(&[f32]) -> Vec<f32>,
        policy: Policy,
    ) -> Result<(), AgentError> {
        let (ds, da) = (self.obs_dim, self.act_dim);
        if rb.len == 0 {
            return Ok(());
        }
        // 1. Errors on the newest real transitions, before anything trains on them.
        let newest: Vec<usize> = (0..self.set.every.min(rb.len))
            .map(|k| (rb.pos + rb.cap - 1 - k) % rb.cap)
            .collect();
        let (mut err, mut copy, mut rse) = (0.0f64, 0.0f64, 0.0f64);
        for chunk in newest.chunks(CHUNK) {
            let mut w = self.replay_windows(rb, chunk);
            let acts = rows(&rb.actions, da, chunk);
            self.set_newest(&mut w, &acts);
            let pred = self.predict(&w);
            let next = self.model_norm(&rows(&rb.next_obs, ds, chunk));
            let now = self.model_norm(&rows(&rb.obs, ds, chunk));
            for ((p, n), s) in pred.iter().zip(&next).zip(&now) {
                err += ((p - n) as f64).powi(2);
                copy += ((s - n) as f64).powi(2);
            }
            let r = self
                .reward
                .output(&self.reward_input(&norm(&rows(&rb.next_obs, ds, chunk)), &acts));
            for (&i, r) in chunk.iter().zip(r) {
                rse += ((r - rb.rewards[i]) as f64).powi(2);
            }
        }
        self.stats.error_ratio = err / copy.max(f64::MIN_POSITIVE);
        self.stats.reward_mse = rse / newest.len() as f64;
        // 2. The reward model.
        let steps = if self.generations == 0 {
            REWARD_WARMUP
        } else {
            self.set.every
        };
        for _ in 0..steps {
            let idx = rb.sample(REWARD_BATCH, &mut self.rng);
            let x = self.reward_input(
                &norm(&rows(&rb.next_obs, ds, &idx)),
                &rows(&rb.actions, da, &idx),
            );
            let mut a = Acts::default();
            self.reward.forward(&x, &mut a);
            let n = idx.len() as f32;
            let dy: Vec<f32> = a
                .out
                .iter()
                .zip(&idx)
                .map(|(&p, &i)| 2.0 * (p - rb.rewards[i]) / n)
                .collect();
            let mut g = vec![0.0f32; self.reward.params.len()];
            self.reward.backward(&x, &a, &dy, Some(&mut g), false);
            self.reward_opt
                .step(&mut self.reward.params, &g, REWARD_LR, None);
        }
        // 3. The DPT's next-state loss on real windows.
        self.stats.dpt_loss = 0.0;
        if let (Some(lr), Some(mut opt)) = (self.set.lr, self.dpt_opt.take()) {
            let mut sum = 0.0;
            for _ in 0..self.set.updates {
                let idx = rb.sample(MODEL_BATCH, &mut self.rng);
                let mut w = self.replay_windows(rb, &idx);
                self.set_newest(&mut w, &rows(&rb.actions, da, &idx));
                let next = self.model_norm(&rows(&rb.next_obs, ds, &idx));
                // Stage 1's weighting: the mean over dimensions.
                let loss =
                    self.net
                        .next_state_grads(&mut self.ws, &w.view(), &next, 1.0 / ds as f64);
                if !loss.is_finite() || !self.ws.grad.iter().all(|g| g.is_finite()) {
                    return Err(AgentError::NonFinite(format!(
                        "loss: the body model's next-state loss is {loss} at its update {} (finetune.model_lr = \
                         {lr}: lower it)",
                        opt.steps + 1
                    )));
                }
                opt.step(&mut self.net.params, &self.ws.grad, lr, None);
                sum += loss / ds as f64;
            }
            self.stats.dpt_loss = sum / self.set.updates as f64;
            self.dpt_opt = Some(opt);
        }
        // 4. Rollouts under the current policy.
        let starts: Vec<usize> = (0..self.set.rollouts)
            .map(|_| self.rng.below(rb.len))
            .collect();
        for chunk in starts.chunks(CHUNK) {
            let mut w = self.replay_windows(rb, chunk);
            let mut raw = rows(&rb.obs, ds, chunk);
            for step in 0..self.set.horizon {
                let b = chunk.len();
                let eps: Vec<f32> = (0..b * da).map(|_| self.rng.normal() as f32).collect();
                let actions = policy(&norm(&raw), &eps);
                self.set_newest(&mut w, &actions);
                let pred = self.predict(&w);
                let next_raw = self.model_denorm(&pred);
                let r = self
                    .reward
                    .output(&self.reward_input(&norm(&next_raw), &actions));
                for k in 0..b {
                    self.pool.push(
                        &raw[k * ds..(k + 1) * ds],
                        &actions[k * da..(k + 1) * da],
                        r[k],
                        false,
                        &next_raw[k * ds..(k + 1) * ds],
                        &[],
                        &[],
                        0,
                    );
                }
                if step + 1 < self.set.horizon {
                    shift(&mut w, &pred, ds, da);
                }
                raw = next_raw;
            }
        }
        self.generations += 1;
        self.last_at = transitions;
        Ok(())
    }

    /// The tensors a checkpoint keeps: the pool, the reward model and its Adam moments, and the DPT with its
    /// moments when it trains.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let p = &self.pool;
        let (ds, da) = (self.obs_dim, self.act_dim);
        let n = p.obs.len() / ds;
        let mut t: Vec<(String, Vec<usize>, &[f32])> = vec![
            ("pool.obs".into(), vec![n, ds], &p.obs),
            ("pool.next_obs".into(), vec![n, ds], &p.next_obs),
            ("pool.actions".into(), vec![n, da], &p.actions),
            ("pool.rewards".into(), vec![n], &p.rewards),
            (
                "reward.params".into(),
                vec![self.reward.params.len()],
                &self.reward.params,
            ),
            (
                "reward.m".into(),
                vec![self.reward_opt.m.len()],
                &self.reward_opt.m,
            ),
            (
                "reward.v".into(),
                vec![self.reward_opt.v.len()],
                &self.reward_opt.v,
            ),
        ];
        if let Some(o) = &self.dpt_opt {
            t.push((
                "dpt.params".into(),
                vec![self.net.params.len()],
                &self.net.params,
            ));
            t.push(("dpt.m".into(), vec![o.m.len()], &o.m));
            t.push(("dpt.v".into(), vec![o.v.len()], &o.v));
        }
        t
    }

    /// The shapes [`BodyModel::tensors`] writes for a pool of `n` transitions.
    pub fn expect(&self, n: usize) -> Vec<(String, Vec<usize>)> {
        let (ds, da) = (self.obs_dim, self.act_dim);
        let r = self.reward.params.len();
        let mut t = vec![
            ("pool.obs".to_string(), vec![n, ds]),
            ("pool.next_obs".into(), vec![n, ds]),
            ("pool.actions".into(), vec![n, da]),
            ("pool.rewards".into(), vec![n]),
            ("reward.params".into(), vec![r]),
            ("reward.m".into(), vec![r]),
            ("reward.v".into(), vec![r]),
        ];
        if self.dpt_opt.is_some() {
            let d = self.net.params.len();
            t.push(("dpt.params".into(), vec![d]));
            t.push(("dpt.m".into(), vec![d]));
            t.push(("dpt.v".into(), vec![d]));
        }
        t
    }

    pub fn state(&self) -> ModelState {
        ModelState {
            generations: self.generations,
            last_at: self.last_at,
            stats: self.stats,
            rng: self.rng.clone(),
            pool: (self.pool.pos, self.pool.len),
            reward_adam_steps: self.reward_opt.steps,
            dpt_adam_steps: self.dpt_opt.as_ref().map(|o| o.steps),
        }
    }

    /// Puts back a checkpoint's state and tensors (in [`BodyModel::expect`]'s order); `what` names the file for
    /// errors.
    pub fn restore(
        &mut self,
        st: ModelState,
        tensors: Vec<Vec<f32>>,
        what: &Path,
    ) -> Result<(), AgentError> {
        if st.pool.1 > self.pool.cap
            || st.pool.0 >= self.pool.cap.max(1)
            || st.dpt_adam_steps.is_some() != self.dpt_opt.is_some()
        {
            return Err(AgentError::file(
                what,
                "the body model's state does not fit finetune.model_* (pool size, model_lr)",
            ));
        }
        let mut it = tensors.into_iter();
        let p = &mut self.pool;
        p.obs = it.next().expect("pool.obs");
        p.next_obs = it.next().expect("pool.next_obs");
        p.actions = it.next().expect("pool.actions");
        p.rewards = it.next().expect("pool.rewards");
        p.terminal = vec![0.0; p.rewards.len()];
        (p.pos, p.len) = st.pool;
        self.reward.params = it.next().expect("reward.params");
        self.reward_opt.m = it.next().expect("reward.m");
        self.reward_opt.v = it.next().expect("reward.v");
        self.reward_opt.steps = st.reward_adam_steps;
        if let Some(o) = &mut self.dpt_opt {
            self.net.params = it.next().expect("dpt.params");
            o.m = it.next().expect("dpt.m");
            o.v = it.next().expect("dpt.v");
            o.steps = st.dpt_adam_steps.expect("checked");
        }
        (self.generations, self.last_at, self.stats, self.rng) =
            (st.generations, st.last_at, st.stats, st.rng);
        Ok(())
    }
}

/// Rows `idx` of a row-major array of width `w`.
fn rows(v: &[f32], w: usize, idx: &[usize]) -> Vec<f32> {
    idx.iter()
        .flat_map(|&i| v[i * w..(i + 1) * w].iter().copied())
        .collect()
}

/// Moves every window one step on: the oldest step drops out when the window is full, the newest state (whose
/// action was just taken) stays with it, and `next` (model-normalised) becomes the newest state, its action zero.
fn shift(w: &mut ModelWindows, next: &[f32], ds: usize, da: usize) {
    let l = w.len;
    for b in 0..w.valid.len() {
        let s = &mut w.states[b * l * ds..(b + 1) * l * ds];
        s.copy_within(ds.., 0);
        s[(l - 1) * ds..].copy_from_slice(&next[b * ds..(b + 1) * ds]);
        let a = &mut w.actions[b * l * da..(b + 1) * l * da];
        a.copy_within(da.., 0);
        a[(l - 1) * da..].iter_mut().for_each(|x| *x = 0.0);
        w.valid[b] = (w.valid[b] + 1).min(l);
    }
}
