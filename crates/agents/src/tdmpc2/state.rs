//! Weights, checkpoints and the resumable state of a run.
use super::*;

/// Everything of a [`TdMpc2`] between two iterations that weights, moments and the replay do not hold.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TdState {
    steps: usize,
    decisions: usize,
    iterations: usize,
    gradient_steps: usize,
    scale: RunningScale,
    adam_steps: Vec<u64>,
    obs: Vec<f64>,
    episode: Episode,
    ep_return: f64,
    prev_mean: Option<Vec<f32>>,
    streams: Vec<RandomState>,
    envs: (Vec<bsp_env::EnvSnapshot>, bool),
    eval_envs: (Vec<bsp_env::EnvSnapshot>, bool),
}

const STATE: &str = "tdmpc2_state.json";

impl TdMpc2 {
    /// The networks by name (`encoder`, `dynamics`, `reward`, `pi`, `q{i}`, `q{i}_target`; their tensors are
    /// `<net>.<tensor>`).
    fn nets(&self) -> Vec<(String, &dyn FlatNet)> {
        let mut v: Vec<(String, &dyn FlatNet)> = vec![
            ("encoder".to_string(), &self.model.enc),
            ("dynamics".into(), &self.model.dynamics),
            ("reward".into(), &self.model.reward),
            ("pi".into(), &self.model.pi),
        ];
        for (i, q) in self.model.qs.iter().enumerate() {
            v.push((format!("q{i}"), q));
        }
        for (i, q) in self.model.q_target.iter().enumerate() {
            v.push((format!("q{i}_target"), q));
        }
        v
    }

    /// [`TdMpc2::nets`], mutable, in the same order.
    fn nets_mut(&mut self) -> Vec<(String, &mut dyn FlatNet)> {
        let names: Vec<String> = self.nets().into_iter().map(|(n, _)| n).collect();
        let mut v: Vec<&mut dyn FlatNet> = vec![
            &mut self.model.enc,
            &mut self.model.dynamics,
            &mut self.model.reward,
            &mut self.model.pi,
        ];
        for q in self
            .model
            .qs
            .iter_mut()
            .chain(self.model.q_target.iter_mut())
        {
            v.push(q);
        }
        names.into_iter().zip(v).collect()
    }

    /// Weights (`model.safetensors`) and configuration into `dir`.
    pub fn save_weights(&self, dir: &Path) -> Result<(), AgentError> {
        std::fs::create_dir_all(dir).map_err(|e| AgentError::file(dir, e))?;
        crate::checkpoint::save(&dir.join("model.safetensors"), &self.nets())?;
        let c = dir.join("config.toml");
        bsp_core::write_atomic(&c, self.cfg.to_toml().as_bytes())
            .map_err(|e| AgentError::file(&c, e))
    }

    fn load_weights(&mut self, dir: &Path) -> Result<(), AgentError> {
        crate::checkpoint::load(&dir.join("model.safetensors"), self.nets_mut())?;
        Ok(())
    }

    fn opts(&self) -> Vec<(String, &BlockAdam)> {
        let mut v: Vec<(String, &BlockAdam)> = ["encoder", "dynamics", "reward"]
            .iter()
            .map(|s| s.to_string())
            .chain((0..self.model.dims.num_q).map(|i| format!("q{i}")))
            .zip(self.opt.iter())
            .collect();
        v.push(("pi".into(), &self.opt_pi));
        v
    }

    /// The full state into `dir`: weights, configuration, Adam moments (`optim.safetensors`), the replay's episodes
    /// (`replay.safetensors`) and [`TdState`] (`tdmpc2_state.json`).
    pub fn save_state(&self, dir: &Path) -> Result<(), AgentError> {
        self.save_weights(dir)?;
        crate::checkpoint::save_moments(dir, &self.opts())?;
        let mut rep: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (i, e) in self.buffer.episodes.iter().enumerate() {
            let n = e.len();
            rep.push((
                format!("ep{i}.obs"),
                vec![n + 1, self.model.obs_dim],
                &e.obs,
            ));
            rep.push((
                format!("ep{i}.actions"),
                vec![n, self.model.act_dim],
                &e.actions,
            ));
            rep.push((format!("ep{i}.rewards"), vec![n], &e.rewards));
        }
        bsp_nn::checkpoint::save_f32(&dir.join("replay.safetensors"), &rep)
            .map_err(bsp_nn::NnError::from)?;
        let state = TdState {
            steps: self.steps,
            decisions: self.decisions,
            iterations: self.iterations,
            gradient_steps: self.gradient_steps,
            scale: self.scale.clone(),
            adam_steps: self.opts().iter().map(|(_, o)| o.steps).collect(),
            obs: self.obs.clone(),
            episode: self.episode.clone(),
            ep_return: self.ep_return,
            prev_mean: self.prev_mean.clone(),
            streams: self.rng.to_vec(),
            envs: self.envs.snapshot()?,
            eval_envs: self.eval_envs.snapshot()?,
        };
        crate::checkpoint::write_json(&dir.join(STATE), &state)
    }

    /// Puts back what [`TdMpc2::save_state`] wrote (this agent built from the run's configuration).
    pub fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.load_weights(dir)?;
        let p = dir.join(STATE);
        let st: TdState = crate::checkpoint::read_json(&p)?;
        let names: Vec<String> = self.opts().into_iter().map(|(n, _)| n).collect();
        let mut opts: Vec<&mut BlockAdam> = self.opt.iter_mut().collect();
        opts.push(&mut self.opt_pi);
        crate::checkpoint::load_moments(
            dir,
            names.into_iter().zip(opts).collect(),
            &st.adam_steps,
            &p,
        )?;
        let bytes = std::fs::read(dir.join("replay.safetensors")).map_err(|e| {
            AgentError::file(&dir.join("replay.safetensors"), format!("cannot read: {e}"))
        })?;
        let st_rep = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            AgentError::file(
                &dir.join("replay.safetensors"),
                format!("corrupt replay ({e})"),
            )
        })?;
        let count = st_rep.names().len() / 3;
        let mut expect = Vec::new();
        for i in 0..count {
            let n = st_rep
                .tensor(&format!("ep{i}.rewards"))
                .map_err(|e| {
                    AgentError::file(
                        &dir.join("replay.safetensors"),
                        format!("corrupt replay ({e})"),
                    )
                })?
                .shape()[0];
            expect.push((format!("ep{i}.obs"), vec![n + 1, self.model.obs_dim]));
            expect.push((format!("ep{i}.actions"), vec![n, self.model.act_dim]));
            expect.push((format!("ep{i}.rewards"), vec![n]));
        }
        let r = bsp_nn::checkpoint::load_f32(&dir.join("replay.safetensors"), &expect, true)
            .map_err(bsp_nn::NnError::from)?;
        let mut it = r.into_iter();
        let mut buffer = EpisodeBuffer::new(
            self.cfg.tdmpc2.buffer_size,
            self.model.obs_dim,
            self.model.act_dim,
        );
        for _ in 0..count {
            buffer.add(Episode {
                obs: it.next().expect("obs"),
                actions: it.next().expect("actions"),
                rewards: it.next().expect("rewards"),
            });
        }
        self.buffer = buffer;
        self.rng = Streams::from_vec(st.streams)
            .ok_or_else(|| AgentError::file(&p, "the random streams do not match this version"))?;
        (
            self.steps,
            self.decisions,
            self.iterations,
            self.gradient_steps,
        ) = (st.steps, st.decisions, st.iterations, st.gradient_steps);
        self.scale = st.scale;
        self.obs = st.obs;
        self.episode = st.episode;
        self.ep_return = st.ep_return;
        self.prev_mean = st.prev_mean;
        self.envs.restore(&st.envs.0, st.envs.1)?;
        self.eval_envs.restore(&st.eval_envs.0, st.eval_envs.1)?;
        Ok(())
    }

    /// Every parameter finite, naming the tensor that is not.
    pub fn check_finite(&self) -> Result<(), AgentError> {
        crate::checkpoint::check_finite(&self.nets(), self.gradient_steps)
    }

    /// Multiply-adds of one plan and of one update at this configuration (for `bsp bench tdmpc2`).
    pub fn macs(&self) -> (f64, f64) {
        let t = &self.cfg.tdmpc2;
        let (h, n, p, b) = (
            t.horizon as f64,
            t.num_samples as f64,
            t.num_pi_trajs as f64,
            t.batch_size as f64,
        );
        let (dy, r, pi, q, e) = (
            self.model.dynamics.macs() as f64,
            self.model.reward.macs() as f64,
            self.model.pi.macs() as f64,
            self.model.qs[0].macs() as f64,
            self.model.enc.macs() as f64,
        );
        let plan = if t.plan {
            e + p * (h * pi + (h - 1.0) * dy)
                + t.iterations as f64 * n * (h * (dy + r) + pi + 2.0 * q)
        } else {
            e + pi
        };
        let nq = self.model.dims.num_q as f64;
        // Forward: targets (encoder, policy, two target Qs on H x B), rollout, heads; backward ~2x forward for the
        // trained parts; the policy step's forward and the two Qs' input-gradient backward.
        let fwd_targets = h * b * (e + pi + 2.0 * q);
        let fwd_model = b * e + h * b * (dy + r + nq * q);
        let pi_step = (h + 1.0) * b * (pi + 2.0 * q);
        let update = fwd_targets + 3.0 * fwd_model + 3.0 * pi_step;
        (plan, update)
    }
}
