//! One update: the TD targets, the world model's joint loss and its gradients, the policy prior's step, the
//! Polyak step.
use super::*;

/// [`TdMpc2::world_model_grads`]: the loss terms (each already averaged over the horizon and, for the value, the
/// ensemble), their weighted sum, the gradients (encoder, dynamics, reward, each Q) and the rollout's latents
/// `[H + 1, B, L]`.
pub struct WorldModelGrads {
    pub consistency: f64,
    pub reward: f64,
    pub value: f64,
    pub total: f64,
    pub grads: Vec<Vec<f32>>,
    pub zs: Vec<f32>,
}

/// Scales every gradient by `min(1, max_norm / (norm + 1e-6))` (PyTorch's `clip_grad_norm_` over all of them);
/// returns the norm before clipping.
pub(super) fn clip_all(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let sq: f64 = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&v| (v as f64) * (v as f64))
        .sum();
    let norm = sq.sqrt();
    let c = max_norm / (norm + 1e-6);
    if c < 1.0 {
        let c = c as f32;
        grads
            .iter_mut()
            .for_each(|g| g.iter_mut().for_each(|v| *v *= c));
    }
    norm
}

impl TdMpc2 {
    /// One update on a batch from the replay (the authors' `_update`, then `update_pi`, then the Polyak step).
    pub fn update(&mut self) -> Result<UpdateInfo, AgentError> {
        let t = self.cfg.tdmpc2.clone();
        let s = self
            .buffer
            .sample(t.batch_size, t.horizon, &mut self.rng.sample);
        let (td, next_z) = self.td_targets(&s);
        let mut w = self.world_model_grads(&s, &td, &next_z, true);
        if !w.total.is_finite() {
            return Err(AgentError::NonFinite(format!(
                "loss: update {} had a non-finite world-model loss (consistency {}, reward {}, value {})",
                self.gradient_steps + 1,
                w.consistency,
                w.reward,
                w.value
            )));
        }
        let grad_norm = clip_all(&mut w.grads, t.grad_clip_norm);
        {
            let mut nets: Vec<&mut Net> = vec![&mut self.enc, &mut self.dynamics, &mut self.reward];
            nets.extend(self.qs.iter_mut());
            for (k, ((net, g), opt)) in nets
                .into_iter()
                .zip(&w.grads)
                .zip(&mut self.opt)
                .enumerate()
            {
                let lr = if k == 0 { t.lr * t.enc_lr_scale } else { t.lr };
                opt.step(&mut net.params, g, lr, None);
            }
        }
        // The policy on the detached latents.
        let (pi_loss, pi_grad_norm, pi_entropy) =
            self.update_pi(&w.zs, t.horizon + 1, t.batch_size)?;
        for (tg, q) in self.q_target.iter_mut().zip(&self.qs) {
            polyak(&mut tg.params, &q.params, t.tau as f32);
        }
        self.gradient_steps += 1;
        Ok(UpdateInfo {
            consistency_loss: w.consistency,
            reward_loss: w.reward,
            value_loss: w.value,
            total_loss: w.total,
            grad_norm,
            pi_loss,
            pi_grad_norm,
            pi_entropy,
        })
    }

    /// TD targets of sub-trajectories `s` (`[H, B]`): `r + gamma min(Q_target(z', a'))` over two random target
    /// members, `z'` the encoded next observation, `a'` the policy prior's sample there; and `z'` (`[H, B, L]`),
    /// the consistency targets.
    pub fn td_targets(&mut self, s: &Slices) -> (Vec<f32>, Vec<f32>) {
        let (ds, da, l) = (self.obs_dim, self.act_dim, self.dims.latent_dim);
        let b = s.rewards.len() / self.cfg.tdmpc2.horizon;
        let next_z = self.enc.output(&s.obs[b * ds..]);
        let mut acts = Acts::default();
        let mut noise = std::mem::replace(&mut self.rng.noise, RandomState::new(0));
        let next_a = self.pi_forward(&next_z, &mut acts, Some(&mut noise)).action;
        self.rng.noise = noise;
        let which = two_of(self.dims.num_q, &mut self.rng.pick);
        let tq = self.q_pair(
            &self.q_target,
            which,
            &concat_rows(&next_z, l, &next_a, da),
            true,
        );
        let td = s
            .rewards
            .iter()
            .zip(&tq)
            .map(|(r, q)| r + self.discount * q)
            .collect();
        (td, next_z)
    }

    /// The joint world-model loss on sub-trajectories `s` with TD targets `td` and consistency targets `next_z`
    /// (both held fixed, as the authors' `no_grad` targets), and its gradient per network (encoder, dynamics,
    /// reward, each Q), unclipped; dropout in the Q functions when `dropout`.
    pub fn world_model_grads(
        &mut self,
        s: &Slices,
        td: &[f32],
        next_z: &[f32],
        dropout: bool,
    ) -> WorldModelGrads {
        let t = self.cfg.tdmpc2.clone();
        let (h, ds, da, l) = (t.horizon, self.obs_dim, self.act_dim, self.dims.latent_dim);
        let b = s.rewards.len() / h;
        let nb = self.support.len();
        let nq = self.dims.num_q;
        // Latent rollout.
        let obs0 = &s.obs[..b * ds];
        let mut enc_acts = Acts::default();
        self.enc.forward(obs0, &mut enc_acts);
        let mut zs: Vec<Vec<f32>> = vec![enc_acts.out.clone()];
        let mut xins: Vec<Vec<f32>> = Vec::with_capacity(h);
        let mut dyn_acts: Vec<Acts> = Vec::with_capacity(h);
        let mut consistency = 0.0f64;
        let mut dz: Vec<Vec<f32>> = vec![vec![0.0f32; b * l]; h + 1];
        for k in 0..h {
            let x = concat_rows(&zs[k], l, &s.actions[k * b * da..(k + 1) * b * da], da);
            let mut a = Acts::default();
            self.dynamics.forward(&x, &mut a);
            let w = t.rho.powi(k as i32);
            let target = &next_z[k * b * l..(k + 1) * b * l];
            let mut se = 0.0f64;
            let cg = (t.consistency_coef * w / h as f64 * 2.0 / (b * l) as f64) as f32;
            for ((g, &zv), &tv) in dz[k + 1].iter_mut().zip(&a.out).zip(target) {
                let e = zv - tv;
                se += (e as f64) * (e as f64);
                *g += cg * e;
            }
            consistency += w * se / (b * l) as f64;
            zs.push(a.out.clone());
            xins.push(x);
            dyn_acts.push(a);
        }
        let xall: Vec<f32> = xins.concat();
        // Reward and value heads on every step's latent.
        let mut rew_acts = Acts::default();
        self.reward.forward(&xall, &mut rew_acts);
        let mut d_rew = vec![0.0f32; h * b * nb];
        let mut reward_loss = 0.0f64;
        for k in 0..h {
            let w = t.rho.powi(k as i32);
            let gscale = (t.reward_coef * w / (h * b) as f64) as f32;
            for i in k * b..(k + 1) * b {
                let dl = &mut d_rew[i * nb..(i + 1) * nb];
                let ce =
                    self.support
                        .soft_ce(&rew_acts.out[i * nb..(i + 1) * nb], s.rewards[i], dl);
                dl.iter_mut().for_each(|v| *v *= gscale);
                reward_loss += w * ce as f64 / b as f64;
            }
        }
        let mut grads: Vec<Vec<f32>> = [&self.enc, &self.dynamics, &self.reward]
            .into_iter()
            .chain(self.qs.iter())
            .map(|n| vec![0.0f32; n.params.len()])
            .collect();
        let mut dx = self
            .reward
            .backward(&xall, &rew_acts, &d_rew, Some(&mut grads[2]), true)
            .expect("input gradient");
        let mut value_loss = 0.0f64;
        for q in 0..nq {
            let mut qa = Acts::default();
            self.qs[q].forward_dropout(&xall, &mut qa, dropout.then_some(&mut self.rng.dropout));
            let mut dq = vec![0.0f32; h * b * nb];
            for k in 0..h {
                let w = t.rho.powi(k as i32);
                let gscale = (t.value_coef * w / (h * nq * b) as f64) as f32;
                for i in k * b..(k + 1) * b {
                    let dl = &mut dq[i * nb..(i + 1) * nb];
                    let ce = self
                        .support
                        .soft_ce(&qa.out[i * nb..(i + 1) * nb], td[i], dl);
                    dl.iter_mut().for_each(|v| *v *= gscale);
                    value_loss += w * ce as f64 / b as f64;
                }
            }
            let dxi = self.qs[q]
                .backward(&xall, &qa, &dq, Some(&mut grads[3 + q]), true)
                .expect("input gradient");
            dx.iter_mut().zip(&dxi).for_each(|(a, b)| *a += b);
        }
        for k in 0..h {
            for r in 0..b {
                let row = (k * b + r) * (l + da);
                dz[k][r * l..(r + 1) * l]
                    .iter_mut()
                    .zip(&dx[row..row + l])
                    .for_each(|(a, b)| *a += b);
            }
        }
        // Back through the rollout, then the encoder.
        for k in (0..h).rev() {
            let gk1 = std::mem::take(&mut dz[k + 1]);
            let di = self
                .dynamics
                .backward(&xins[k], &dyn_acts[k], &gk1, Some(&mut grads[1]), true)
                .expect("input gradient");
            for r in 0..b {
                dz[k][r * l..(r + 1) * l]
                    .iter_mut()
                    .zip(&di[r * (l + da)..r * (l + da) + l])
                    .for_each(|(a, b)| *a += b);
            }
        }
        self.enc
            .backward(obs0, &enc_acts, &dz[0], Some(&mut grads[0]), false);
        let consistency = consistency / h as f64;
        let reward = reward_loss / h as f64;
        let value = value_loss / (h * nq) as f64;
        WorldModelGrads {
            consistency,
            reward,
            value,
            total: t.consistency_coef * consistency + t.reward_coef * reward + t.value_coef * value,
            grads,
            zs: zs.concat(),
        }
    }

    /// The policy step on latents `zp` (`[T, B, L]`): loss `mean_t rho^t mean_b -(entropy_coef * scaled entropy +
    /// Q / scale)` with Q the mean of two random members (training mode: dropout) whose parameters stay fixed.
    fn update_pi(
        &mut self,
        zp: &[f32],
        steps: usize,
        b: usize,
    ) -> Result<(f64, f64, f64), AgentError> {
        let t = self.cfg.tdmpc2.clone();
        let (da, l, nb) = (self.act_dim, self.dims.latent_dim, self.support.len());
        let rows = steps * b;
        let mut acts = Acts::default();
        let mut noise = std::mem::replace(&mut self.rng.noise, RandomState::new(0));
        let o = self.pi_forward(zp, &mut acts, Some(&mut noise));
        self.rng.noise = noise;
        let x = concat_rows(zp, l, &o.action, da);
        let which = two_of(self.dims.num_q, &mut self.rng.pick);
        let mut qacts = [Acts::default(), Acts::default()];
        let mut q = vec![0.0f32; rows];
        let mut probs = [vec![0.0f32; rows * nb], vec![0.0f32; rows * nb]];
        for (m, &w) in which.iter().enumerate() {
            self.qs[w].forward_dropout(&x, &mut qacts[m], Some(&mut self.rng.dropout));
            for r in 0..rows {
                let v = self.support.decode(
                    &qacts[m].out[r * nb..(r + 1) * nb],
                    &mut probs[m][r * nb..(r + 1) * nb],
                );
                q[r] += 0.5 * v;
            }
        }
        self.scale.update(&q[..b], t.tau as f32);
        let sc = self.scale.value;
        let a_dim = da as f32;
        let mut loss = 0.0f64;
        let mut entropy = 0.0f64;
        let mut dlogits = [vec![0.0f32; rows * nb], vec![0.0f32; rows * nb]];
        let mut dq = vec![0.0f32; rows];
        for k in 0..steps {
            let w = t.rho.powi(k as i32) / (steps * b) as f64;
            for r in k * b..(k + 1) * b {
                let ent = -a_dim * o.log_prob[r];
                loss += w * -(t.entropy_coef * ent as f64 + (q[r] / sc) as f64);
                entropy += ent as f64 / rows as f64;
                dq[r] = (-w / sc as f64) as f32;
            }
        }
        for m in 0..2 {
            for r in 0..rows {
                self.support.decode_grad(
                    &probs[m][r * nb..(r + 1) * nb],
                    0.5 * dq[r],
                    &mut dlogits[m][r * nb..(r + 1) * nb],
                );
            }
        }
        let mut da_grad = vec![0.0f32; rows * da];
        for m in 0..2 {
            let dxi = self.qs[which[m]]
                .backward(&x, &qacts[m], &dlogits[m], None, true)
                .expect("input gradient");
            for r in 0..rows {
                for j in 0..da {
                    da_grad[r * da + j] += dxi[r * (l + da) + l + j];
                }
            }
        }
        let (lo, hi) = (t.log_std_min as f32, t.log_std_max as f32);
        let half_dif = 0.5 * (hi - lo);
        let mut dout = vec![0.0f32; rows * 2 * da];
        for k in 0..steps {
            let w = (t.rho.powi(k as i32) / (steps * b) as f64) as f32;
            let dent = -(t.entropy_coef as f32) * w * a_dim;
            for r in k * b..(k + 1) * b {
                for j in 0..da {
                    let i = r * da + j;
                    let a = o.action[i];
                    let du = da_grad[i] * (1.0 - a * a);
                    let dls = du * o.eps[i] * o.std[i] + dent;
                    dout[r * 2 * da + j] = du;
                    dout[r * 2 * da + da + j] = dls * half_dif * (1.0 - o.th[i] * o.th[i]);
                }
            }
        }
        if !loss.is_finite() {
            return Err(AgentError::NonFinite(format!(
                "loss: update {} had a non-finite policy loss",
                self.gradient_steps + 1
            )));
        }
        let mut g = vec![0.0f32; self.pi.params.len()];
        self.pi.backward(zp, &acts, &dout, Some(&mut g), false);
        let mut gs = vec![g];
        let norm = clip_all(&mut gs, t.grad_clip_norm);
        self.opt_pi.step(&mut self.pi.params, &gs[0], t.lr, None);
        Ok((loss, norm, entropy))
    }
}
