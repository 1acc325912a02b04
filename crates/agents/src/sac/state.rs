//! Weights, checkpoints and the resumable state of a run; a finished run loaded back and its policy recorded.
use super::*;

/// Everything of a [`Sac`] between two iterations that the weights, moments, normaliser and replay buffer do not
/// hold; with them it resumes the run bit for bit.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacState {
    pub steps: usize,
    pub transitions: usize,
    pub iterations: usize,
    pub gradient_steps: usize,
    log_alpha: f32,
    alpha_adam: (f32, f32, u64),
    adam_steps: [u64; 3],
    replay: (usize, usize),
    obs: Vec<f64>,
    ep_return: Vec<f64>,
    ep_len: Vec<usize>,
    explore: RandomState,
    noise: RandomState,
    sample: RandomState,
    history: Option<Vec<Vec<(Vec<f32>, Vec<f32>)>>>,
    /// The body model's counters and stream (`finetune.model`; its tensors are in `body_model.safetensors`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<crate::model::ModelState>,
    envs: (Vec<bsp_env::EnvSnapshot>, bool),
    eval_envs: (Vec<bsp_env::EnvSnapshot>, bool),
}

/// The state file of a step checkpoint.
const STATE: &str = "sac_state.json";

impl Sac {
    /// A finished run (`bsp train --algo sac`) built from its `checkpoints/final/`: configuration, weights and
    /// normaliser.
    pub fn load_run(run: &Path) -> Result<Self, AgentError> {
        let fin = run.join("checkpoints").join("final");
        let cfg_path = fin.join("config.toml");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
            AgentError::RunDir(format!(
                "{}: cannot read ({e}); is {} a finished SAC run (bsp train --algo sac)?",
                cfg_path.display(),
                run.display()
            ))
        })?;
        if !is_sac(&text) {
            return Err(AgentError::RunDir(format!(
                "{}: not a SAC run's configuration",
                cfg_path.display()
            )));
        }
        let mut sac = Self::new(SacRunConfig::parse(&text, &[])?, None)?;
        sac.load_weights(&fin)?;
        Ok(sac)
    }

    /// `episodes` whole episodes of this agent's MLP policy on its task, as a dataset with every transition's
    /// reward inputs: the env's stream is `("record-env", 0)` of `seed` and, with `stochastic`, the actions are
    /// sampled from the squashed Gaussian on the stream `("record-policy", 0)` (else the mean action). Refuses the
    /// DPT actor (its features need the backbone's history, which this recorder does not keep).
    pub fn record(
        &mut self,
        episodes: usize,
        seed: u64,
        stochastic: bool,
    ) -> Result<bsp_data::Dataset, AgentError> {
        if self.features.is_some() {
            return Err(AgentError::Config(
                "recording a policy needs the MLP actor (actor.kind = \"mlp\"); this run's is the DPT actor".into(),
            ));
        }
        let (body, _) = self.cfg.env.tasks()?;
        let mut env = self.cfg.env.build(
            bsp_env::load_model(body, &bsp_env::model_dir())?,
            derive_seed(seed, "record-env", 0),
        )?;
        let mut noise = RandomState::new(derive_seed(seed, "record-policy", 0));
        let spec = env.spec().clone();
        let policy = if stochastic { "sac" } else { "sac-mean" };
        let meta = bsp_data::record::DatasetMeta::new(&self.cfg.env.task, policy, seed, &spec);
        let mut out = Vec::with_capacity(episodes);
        for _ in 0..episodes {
            let r = env.reset(None)?;
            let mut ep = bsp_data::Episode::new(r.info.task, &r.obs, spec.act_dim);
            let mut obs = r.obs;
            loop {
                let x = self.normalise(&obs);
                let o = self.actor.output(&x);
                let a = if stochastic {
                    let eps: Vec<f32> = (0..self.act_dim).map(|_| noise.normal() as f32).collect();
                    squash(&o, Some(&eps), self.act_dim, self.bounds()).actions
                } else {
                    self.mean_action(&o)
                };
                let act = self.env_action(&a);
                let t = env.step(&act)?;
                ep.push(&act, t.reward, &t.obs);
                ep.push_reward_inputs(&t.reward_inputs);
                if t.done() {
                    ep.end = t.info.end;
                    break;
                }
                obs = t.obs;
            }
            out.push(ep);
        }
        Ok(bsp_data::Dataset::of(meta, out))
    }

    /// The networks by name (SAC: `actor`, `q0`, `q1`, `q0_target`, `q1_target`; DDPG: `actor`, `actor_target`,
    /// `q0`, `q0_target`; their tensors are `<net>.<tensor>`).
    fn nets(&self) -> Vec<(String, &dyn FlatNet)> {
        match &self.actor_target {
            None => vec![
                ("actor".into(), &self.actor as &dyn FlatNet),
                ("q0".into(), &self.q[0]),
                ("q1".into(), &self.q[1]),
                ("q0_target".into(), &self.q_target[0]),
                ("q1_target".into(), &self.q_target[1]),
            ],
            Some(t) => vec![
                ("actor".into(), &self.actor as &dyn FlatNet),
                ("actor_target".into(), t),
                ("q0".into(), &self.q[0]),
                ("q0_target".into(), &self.q_target[0]),
            ],
        }
    }

    /// [`Sac::nets`], mutable, in the same order.
    fn nets_mut(&mut self) -> Vec<(String, &mut dyn FlatNet)> {
        let names: Vec<String> = self.nets().into_iter().map(|(n, _)| n).collect();
        let [q0, q1] = &mut self.q;
        let [t0, t1] = &mut self.q_target;
        let nets: Vec<&mut dyn FlatNet> = match &mut self.actor_target {
            None => vec![&mut self.actor, q0, q1, t0, t1],
            Some(at) => vec![&mut self.actor, at, q0, t0],
        };
        names.into_iter().zip(nets).collect()
    }

    /// The optimisers with moments by name (DDPG trains one critic).
    fn optimisers(&self) -> Vec<(String, &BlockAdam)> {
        let mut v = vec![
            ("actor".into(), &self.opt_actor),
            ("q0".into(), &self.opt_q[0]),
        ];
        if !self.cfg.is_ddpg() {
            v.push(("q1".into(), &self.opt_q[1]));
        }
        v
    }

    /// [`Sac::optimisers`], mutable, in the same order.
    fn optimisers_mut(&mut self) -> Vec<(String, &mut BlockAdam)> {
        let names: Vec<String> = self.optimisers().into_iter().map(|(n, _)| n).collect();
        let [q0, q1] = &mut self.opt_q;
        let opts = [&mut self.opt_actor, q0, q1];
        names.into_iter().zip(opts).collect()
    }

    /// Weights (`model.safetensors`), normaliser and configuration into `dir`: what `checkpoints/final/` holds.
    pub fn save_weights(&self, dir: &Path) -> Result<(), AgentError> {
        std::fs::create_dir_all(dir).map_err(|e| AgentError::file(dir, e))?;
        crate::checkpoint::save(&dir.join("model.safetensors"), &self.nets())?;
        self.normalizer.save(&dir.join("normalizer.json"))?;
        let c = dir.join("config.toml");
        bsp_core::write_atomic(&c, self.cfg.to_toml().as_bytes())
            .map_err(|e| AgentError::file(&c, e))
    }

    /// Loads what [`Sac::save_weights`] wrote (a run's `checkpoints/final/`): the networks and the normaliser.
    pub fn load_weights(&mut self, dir: &Path) -> Result<(), AgentError> {
        crate::checkpoint::load(&dir.join("model.safetensors"), self.nets_mut())?;
        self.normalizer = ObsNormalizer::load(&dir.join("normalizer.json"), self.obs_dim)?;
        Ok(())
    }

    /// The full state into `dir` (a step checkpoint): weights, normaliser, configuration, Adam moments
    /// (`optim.safetensors`), the replay buffer (`replay.safetensors`) and [`SacState`] (`sac_state.json`).
    pub fn save_state(&self, dir: &Path) -> Result<(), AgentError> {
        self.save_weights(dir)?;
        crate::checkpoint::save_moments(dir, &self.optimisers())?;
        bsp_nn::checkpoint::save_f32(&dir.join("replay.safetensors"), &self.replay.tensors())
            .map_err(bsp_nn::NnError::from)?;
        if let Some(m) = &self.model {
            bsp_nn::checkpoint::save_f32(&dir.join("body_model.safetensors"), &m.tensors())
                .map_err(bsp_nn::NnError::from)?;
        }
        let state = SacState {
            steps: self.steps,
            transitions: self.transitions,
            iterations: self.iterations,
            gradient_steps: self.gradient_steps,
            log_alpha: self.log_alpha,
            alpha_adam: (
                self.opt_alpha.m[0],
                self.opt_alpha.v[0],
                self.opt_alpha.steps,
            ),
            adam_steps: [
                self.opt_actor.steps,
                self.opt_q[0].steps,
                self.opt_q[1].steps,
            ],
            replay: (self.replay.pos, self.replay.len),
            obs: self.obs.clone(),
            ep_return: self.ep_return.clone(),
            ep_len: self.ep_len.clone(),
            explore: self.explore.clone(),
            noise: self.noise.clone(),
            sample: self.sample.clone(),
            history: self.history.as_ref().map(History::pairs),
            model: self.model.as_ref().map(crate::model::BodyModel::state),
            envs: self.envs.snapshot()?,
            eval_envs: self.eval_envs.snapshot()?,
        };
        crate::checkpoint::write_json(&dir.join(STATE), &state)
    }

    /// Puts back the state [`Sac::save_state`] wrote into `dir` (this agent built from the run's configuration).
    pub fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.load_weights(dir)?;
        let p = dir.join(STATE);
        let st: SacState = crate::checkpoint::read_json(&p)?;
        let opts = self.optimisers_mut();
        let n = opts.len();
        crate::checkpoint::load_moments(dir, opts, &st.adam_steps[..n], &p)?;
        // The arrays grow to the capacity, then are overwritten in place: they hold `len` rows.
        if st.replay.1 > self.replay.cap || st.replay.0 >= self.replay.cap {
            return Err(AgentError::file(
                &p,
                "the replay position does not fit sac.buffer_size",
            ));
        }
        let r = bsp_nn::checkpoint::load_f32(
            &dir.join("replay.safetensors"),
            &self.replay.expect(st.replay.1),
            false,
        )
        .map_err(bsp_nn::NnError::from)?;
        let mut it = r.into_iter();
        let rb = &mut self.replay;
        rb.obs = it.next().expect("obs");
        rb.next_obs = it.next().expect("next_obs");
        rb.actions = it.next().expect("actions");
        rb.rewards = it.next().expect("rewards");
        rb.terminal = it.next().expect("terminal");
        if self.feat_dim > 0 {
            rb.feat = it.next().expect("feat");
            rb.next_feat = it.next().expect("next_feat");
        }
        if rb.linked {
            rb.gap = it.next().expect("gap");
        }
        (rb.pos, rb.len) = st.replay;
        self.opt_alpha.m[0] = st.alpha_adam.0;
        self.opt_alpha.v[0] = st.alpha_adam.1;
        self.opt_alpha.steps = st.alpha_adam.2;
        self.log_alpha = st.log_alpha;
        (
            self.steps,
            self.transitions,
            self.iterations,
            self.gradient_steps,
        ) = (st.steps, st.transitions, st.iterations, st.gradient_steps);
        let n = self.cfg.sac.n_envs;
        if !(st.obs.is_empty() || st.obs.len() == n * self.obs_dim)
            || st.ep_return.len() != n
            || st.ep_len.len() != n
        {
            return Err(AgentError::file(
                &p,
                "the state's env count does not match sac.n_envs",
            ));
        }
        self.obs = st.obs;
        self.ep_return = st.ep_return;
        self.ep_len = st.ep_len;
        (self.explore, self.noise, self.sample) = (st.explore, st.noise, st.sample);
        match (&mut self.history, st.history) {
            (Some(h), Some(pairs)) => h.set_pairs(pairs).map_err(|e| {
                AgentError::file(&p, format!("DPT {e} do not match the configuration"))
            })?,
            (None, None) => {}
            _ => {
                return Err(AgentError::file(
                    &p,
                    "the DPT history does not match actor.kind",
                ));
            }
        }
        match (&mut self.model, st.model) {
            (Some(m), Some(ms)) => {
                let file = dir.join("body_model.safetensors");
                let t = bsp_nn::checkpoint::load_f32(&file, &m.expect(ms.pool.1), true)
                    .map_err(bsp_nn::NnError::from)?;
                m.restore(ms, t, &file)?;
            }
            (None, None) => {}
            _ => {
                return Err(AgentError::file(
                    &p,
                    "the checkpoint's body model does not match finetune.model (resume with the run's own \
                     configuration)",
                ));
            }
        }
        self.envs.restore(&st.envs.0, st.envs.1)?;
        self.eval_envs.restore(&st.eval_envs.0, st.eval_envs.1)?;
        Ok(())
    }

    /// Every parameter finite (the divergence guard after an iteration), naming the tensor that is not.
    pub fn check_finite(&self) -> Result<(), AgentError> {
        crate::checkpoint::check_finite(&self.nets(), self.gradient_steps)?;
        if let Some(i) = self.obs.iter().position(|v| !v.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "observation: env {} observation component {} is non-finite",
                i / self.obs_dim,
                i % self.obs_dim
            )));
        }
        Ok(())
    }
}
