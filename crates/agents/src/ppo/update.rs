//! One PPO iteration: the rollout's actor inputs, then epochs x minibatches of updates on the clipped surrogate.
use super::*;

impl Ppo {
    /// The actor's means for rollout rows `rows`, whose normalised observations are `obs` (gathered by the caller),
    /// for the tensor engine's loss: a node of the graph (the MLP actor on the observations, the burn DPT on the
    /// history windows), or computed by the DPT host engine (`dpt`, in its workspace `slot`).
    fn actor_means(
        &self,
        r: &Rollout,
        rows: &[usize],
        obs: &[f32],
        device: &Device,
        dpt: Option<(&mut HostDptActor, usize)>,
    ) -> Means {
        let input = match &r.windows {
            None => ActorInput::Obs(tensor2(obs.to_vec(), rows.len(), self.obs_dim, device)),
            Some(w) => {
                let mut b = WindowBatchHost::new(w.horizon, w.obs_dim, w.act_dim);
                for &i in rows {
                    b.push_from(w, i);
                }
                match dpt {
                    Some((d, slot)) => return Means::Host(d.means(&b, slot)),
                    None => ActorInput::Window(b.input(device)),
                }
            }
        };
        Means::Graph(self.model.actor.forward(&input))
    }

    /// The DPT actor's host engine copy when `actor.engine = "host"`.
    pub(super) fn host_dpt(&self) -> Result<Option<HostDptActor>, AgentError> {
        match (&self.model.actor, self.cfg.actor.engine) {
            (ActorNet::Dpt(a), bsp_nn::Engine::Host) => Ok(Some(HostDptActor::of(
                a,
                &self.cfg.actor.dpt.with_dims(self.obs_dim, self.act_dim),
                self.cfg.ppo.threads,
            )?)),
            _ => Ok(None),
        }
    }

    /// One PPO iteration: collect a rollout, then epochs x minibatches of updates.
    pub fn iterate(&mut self) -> Result<UpdateStats, AgentError> {
        self.iterate_with(|_, _| Ok::<_, AgentError>(None))
    }

    /// One iteration whose rewards `relabel` may replace: it receives the rollout's [`Segment`]s (empty unless
    /// `record` is on) and the observation normaliser (updated with the rollout), and returns either `None` (keep the env rewards) or one reward per rollout row
    /// (`row = t * n_envs + env`). Time spent in `relabel` counts as neither collection nor update.
    pub fn iterate_with<E: From<AgentError>>(
        &mut self,
        relabel: impl FnOnce(Vec<Segment>, &ObsNormalizer) -> Result<Option<Vec<f32>>, E>,
    ) -> Result<UpdateStats, E> {
        let start = Instant::now();
        let mut finished = Vec::new();
        let mut segments = Vec::new();
        let lr = self.learning_rate();
        let mut r = self.collect(&mut finished, &mut segments)?;
        let collect_seconds = start.elapsed().as_secs_f64();
        let t_relabel = Instant::now();
        if let Some(rewards) = relabel(segments, &self.normalizer)? {
            if rewards.len() != r.rewards.len() {
                return Err(AgentError::Config(format!(
                    "relabelled {} rewards for a rollout of {}",
                    rewards.len(),
                    r.rewards.len()
                ))
                .into());
            }
            r.rewards = rewards;
        }
        let relabel_seconds = t_relabel.elapsed().as_secs_f64();
        let start = start + std::time::Duration::from_secs_f64(relabel_seconds);
        let p = self.cfg.ppo.clone();
        let (n, da) = (p.n_envs, self.act_dim);
        let (adv, ret) = gae(&GaeInput {
            rewards: &r.rewards,
            values: &r.values,
            next_values: &r.next_values,
            terminated: &r.terminated,
            done: &r.done,
            n_envs: n,
            gamma: p.gamma as f32,
            lambda: p.gae_lambda as f32,
        });
        let total = r.rewards.len();
        let next_of: Vec<Option<usize>> = {
            let mut v = vec![None; total];
            for (i, j) in crate::policy::consecutive_pairs(&r.done, n) {
                v[i] = Some(j);
            }
            v
        };
        let dev = self.device.clone();
        let mut sums = [0.0f64; 6];
        let (mut count, mut grad_norm) = (0usize, 0.0);
        // The host engine trains a host copy of the networks, written back after the epochs.
        let mut host_ac = match p.engine {
            Engine::Host => Some(HostActorCritic::of(&self.model).ok_or(AgentError::Config(
                "ppo.engine = \"host\" needs the MLP actor".into(),
            ))?),
            Engine::Tensor => None,
        };
        let mut dpt_host = self.host_dpt()?;
        let coefs = LossCoefs::of(&p);
        let updates = self.updates;
        // Non-finite statistics are an error; Ok(true): the target-KL stop.
        let check = |stats: &[f32]| -> Result<bool, AgentError> {
            if !stats.iter().all(|v| v.is_finite()) {
                return Err(AgentError::NonFinite(format!(
                    "PPO update {} produced a non-finite loss ({stats:?}): lower ppo.lr or raise ppo.max_grad_norm's strictness",
                    updates + 1
                )));
            }
            Ok(matches!(p.target_kl, Some(target) if stats[4] as f64 > 1.5 * target))
        };
        let ds = self.obs_dim;
        'epochs: for _ in 0..p.epochs {
            let mut perm: Vec<usize> = (0..total).collect();
            for i in (1..total).rev() {
                perm.swap(i, self.shuffle.below(i + 1));
            }
            for rows in perm.chunks(p.minibatch_size) {
                // the minibatch
                let m = rows.len();
                let mut a: Vec<f32> = rows.iter().map(|&i| adv[i]).collect();
                if p.normalize_advantage && m > 1 {
                    let mean = a.iter().map(|&v| v as f64).sum::<f64>() / m as f64;
                    let var =
                        a.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (m - 1) as f64;
                    let sd = var.sqrt() + 1e-8;
                    a.iter_mut()
                        .for_each(|v| *v = ((*v as f64 - mean) / sd) as f32);
                }
                // Smoothness pairs: (row k of the minibatch, rollout row of the step after it in its episode).
                let pairs: Vec<(usize, usize)> = if p.smooth_coef > 0.0 {
                    rows.iter()
                        .enumerate()
                        .filter_map(|(k, &i)| next_of[i].map(|j| (k, j)))
                        .collect()
                } else {
                    Vec::new()
                };
                let successors: Vec<(usize, Vec<f32>)> = match &host_ac {
                    Some(_) => pairs
                        .iter()
                        .map(|&(k, j)| (k, r.obs[j * ds..(j + 1) * ds].to_vec()))
                        .collect(),
                    None => Vec::new(),
                };
                let (obs, actions) = (
                    gather_rows(&r.obs, rows, ds),
                    gather_rows(&r.actions, rows, da),
                );
                let (old_logp, old_values, returns) = (
                    gather_rows(&r.logp, rows, 1),
                    gather_rows(&r.values, rows, 1),
                    gather_rows(&ret, rows, 1),
                );
                let mb = Minibatch {
                    obs: &obs,
                    actions: &actions,
                    old_logp: &old_logp,
                    adv: &a,
                    old_values: &old_values,
                    returns: &returns,
                    successors: &successors,
                };
                // the loss, by the engine
                let (stats, step) = match &host_ac {
                    Some(h) => {
                        let (stats, grads) = h.loss(&mb, &coefs, p.threads);
                        (stats, Step::Host(grads))
                    }
                    None => {
                        let mean = self.actor_means(
                            &r,
                            rows,
                            &obs,
                            &dev,
                            dpt_host.as_mut().map(|d| (d, 0)),
                        );
                        let ks: Vec<usize> = pairs.iter().map(|&(k, _)| k).collect();
                        let next = (!pairs.is_empty()).then(|| {
                            let js: Vec<usize> = pairs.iter().map(|&(_, j)| j).collect();
                            self.actor_means(
                                &r,
                                &js,
                                &gather_rows(&r.obs, &js, ds),
                                &dev,
                                dpt_host.as_mut().map(|d| (d, 1)),
                            )
                        });
                        let (surrogate, stats, carried) = tensor_step(
                            &self.model,
                            &mb,
                            &coefs,
                            mean,
                            next.map(|n| (ks.as_slice(), n)),
                            &dev,
                        );
                        (stats, Step::Tensor(surrogate, carried))
                    }
                };
                if check(&stats)? {
                    break 'epochs;
                }
                // the optimiser step (global gradient-norm clip, Adam)
                grad_norm = match step {
                    Step::Host(grads) => {
                        let h = host_ac.as_mut().expect("host engine");
                        self.optim
                            .step_host(lr, h.params_mut(), &grads, Some(p.max_grad_norm))
                    }
                    Step::Tensor(surrogate, [a, b]) => {
                        let mut grads =
                            GradientsParams::from_grads(surrogate.backward(), &self.model);
                        // The DPT host engine's means: the loss's gradient, carried through the DPT on the host.
                        if let Some(d) = dpt_host.as_mut() {
                            d.register(&mut grads, [a.as_deref(), b.as_deref()]);
                        }
                        if self.updates < self.cfg.finetune.freeze_backbone_updates {
                            bsp_nn::optim::drop_grads(&mut grads, &self.backbone_params);
                        }
                        let (model, norm) =
                            self.optim
                                .step(lr, self.model.clone(), grads, Some(p.max_grad_norm));
                        self.model = model;
                        if let (Some(d), ActorNet::Dpt(a)) = (dpt_host.as_mut(), &self.model.actor)
                        {
                            d.refresh(a)?;
                        }
                        norm
                    }
                };
                for (s, v) in sums.iter_mut().zip(&stats) {
                    *s += *v as f64;
                }
                count += 1;
            }
        }
        if let Some(h) = host_ac {
            self.model = h.write_back(self.model.clone());
        }
        self.updates += 1;
        let c = count.max(1) as f64;
        let log_std: Vec<f64> = host(self.log_std(&self.model))
            .iter()
            .map(|&v| v as f64)
            .collect();
        let ep = finished.len();
        Ok(UpdateStats {
            update: self.updates,
            step: self.steps,
            episodic_return: (ep > 0)
                .then(|| finished.iter().map(|f| f.0).sum::<f64>() / ep as f64),
            episodic_length: (ep > 0)
                .then(|| finished.iter().map(|f| f.1 as f64).sum::<f64>() / ep as f64),
            episodes: ep,
            sps: (total * self.cfg.env.action_repeat) as f64 / start.elapsed().as_secs_f64(),
            policy_loss: sums[0] / c,
            value_loss: sums[1] / c,
            entropy_loss: sums[2] / c,
            smoothness_loss: sums[3] / c,
            approx_kl: sums[4] / c,
            clip_fraction: sums[5] / c,
            explained_variance: explained_variance(&r.values, &ret),
            log_std_mean: log_std.iter().sum::<f64>() / log_std.len() as f64,
            action_saturation: saturation_fraction(&r.env_actions),
            grad_norm,
            learning_rate: lr,
            minibatches: count,
            collect_seconds,
            update_seconds: start.elapsed().as_secs_f64() - collect_seconds,
        })
    }
}
