//! TD-MPC2's world model, as the authors' `common/world_model.py` holds it: the encoder, the latent dynamics, the
//! reward head, the policy prior, the Q ensemble and its target copies (all [`Net`]s), with the two-hot support and
//! the discount; what it computes: the policy prior's samples, decoded rewards and Q values, the planner's value
//! estimate, the TD targets, the joint world-model loss and its gradients, the policy prior's loss and gradient.
//! The agent ([`TdMpc2`]) owns the optimisers, the replay, the planner's loop and the streams it passes in.
use super::*;

pub struct WorldModel {
    /// The `[tdmpc2]` table of the run's configuration.
    pub cfg: TdConfig,
    pub dims: Dims,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub enc: Net,
    pub dynamics: Net,
    pub reward: Net,
    pub pi: Net,
    pub qs: Vec<Net>,
    pub q_target: Vec<Net>,
    pub support: Support,
    pub discount: f32,
}

/// [`WorldModel::world_model_grads`]: the loss terms (each already averaged over the horizon and, for the value, the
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

/// [`WorldModel::pi_grads`]: the policy prior's loss, its scaled entropy and its gradient (unclipped).
pub struct PiGrads {
    pub loss: f64,
    pub entropy: f64,
    pub grad: Vec<f32>,
}

impl WorldModel {
    /// The authors' networks for observation and action widths `ds`, `da` and episodes of `episode_len` steps,
    /// drawn from `init` (encoder, dynamics, reward, policy, then each Q; the targets copy the Qs).
    pub fn new(
        cfg: &TdRunConfig,
        ds: usize,
        da: usize,
        episode_len: usize,
        init: &mut RandomState,
    ) -> Self {
        let t = &cfg.tdmpc2;
        let d = cfg.dims();
        let (l, m) = (d.latent_dim, d.mlp_dim);
        let sn = Some(t.simnorm_dim);
        let enc_hidden = vec![d.enc_dim; d.num_enc_layers.saturating_sub(1).max(1)];
        let enc = Net::tdmpc2(ds, &enc_hidden, l, sn, 0.0, false, init);
        let dynamics = Net::tdmpc2(l + da, &[m, m], l, sn, 0.0, false, init);
        let reward = Net::tdmpc2(l + da, &[m, m], t.num_bins, None, 0.0, true, init);
        let pi = Net::tdmpc2(l, &[m, m], 2 * da, None, 0.0, false, init);
        let qs: Vec<Net> = (0..d.num_q)
            .map(|_| {
                Net::tdmpc2(
                    l + da,
                    &[m, m],
                    t.num_bins,
                    None,
                    t.dropout as f32,
                    true,
                    init,
                )
            })
            .collect();
        let discount = t.discount.unwrap_or_else(|| {
            let frac = episode_len as f64 / 5.0;
            ((frac - 1.0) / frac).clamp(0.95, 0.995)
        }) as f32;
        Self {
            cfg: t.clone(),
            dims: d,
            obs_dim: ds,
            act_dim: da,
            q_target: qs.clone(),
            qs,
            enc,
            dynamics,
            reward,
            pi,
            support: Support::new(t.num_bins, t.vmin as f32, t.vmax as f32),
            discount,
        }
    }

    /// The policy prior on latents `z` (`[rows, L]`), sampled with noise from `rng` (None: noise 0).
    pub(super) fn pi_forward(
        &self,
        z: &[f32],
        acts: &mut Acts,
        rng: Option<&mut RandomState>,
    ) -> PiOut {
        self.pi.forward(z, acts);
        let da = self.act_dim;
        let rows = acts.rows;
        let (lo, hi) = (self.cfg.log_std_min as f32, self.cfg.log_std_max as f32);
        let dif = hi - lo;
        let eps: Vec<f32> = match rng {
            Some(r) => (0..rows * da).map(|_| r.normal() as f32).collect(),
            None => vec![0.0; rows * da],
        };
        let mut o = PiOut {
            action: vec![0.0; rows * da],
            mean: vec![0.0; rows * da],
            std: vec![0.0; rows * da],
            th: vec![0.0; rows * da],
            log_prob: vec![0.0; rows],
            eps,
        };
        for r in 0..rows {
            let row = &acts.out[r * 2 * da..(r + 1) * 2 * da];
            let mut lp = 0.0f32;
            for j in 0..da {
                let i = r * da + j;
                let th = row[da + j].tanh();
                let log_std = lo + 0.5 * dif * (th + 1.0);
                let std = log_std.exp();
                let e = o.eps[i];
                lp += -0.5 * e * e - log_std - HALF_LOG_2PI;
                o.th[i] = th;
                o.std[i] = std;
                o.mean[i] = row[j].tanh();
                o.action[i] = (row[j] + e * std).tanh();
            }
            o.log_prob[r] = lp;
        }
        o
    }

    /// Q values (decoded) of members `which` on `[z, a]` rows, in evaluation mode; their mean or minimum.
    pub(super) fn q_pair(&self, nets: &[Net], which: [usize; 2], x: &[f32], min: bool) -> Vec<f32> {
        let nb = self.support.len();
        let mut p = vec![0.0f32; nb];
        let a = nets[which[0]].output(x);
        let b = nets[which[1]].output(x);
        a.chunks_exact(nb)
            .zip(b.chunks_exact(nb))
            .map(|(la, lb)| {
                let v = [
                    self.support.decode(la, &mut p),
                    self.support.decode(lb, &mut p),
                ];
                reduce_pair(&v, [0, 1], min)
            })
            .collect()
    }

    /// Decoded reward predictions of `[z, a]` rows.
    pub(super) fn reward_of(&self, x: &[f32]) -> Vec<f32> {
        let nb = self.support.len();
        let mut p = vec![0.0f32; nb];
        self.reward
            .output(x)
            .chunks_exact(nb)
            .map(|l| self.support.decode(l, &mut p))
            .collect()
    }

    /// The value of action sequences `[H, N, A]` from latent `z` (`[L]`): discounted predicted rewards plus the
    /// discounted Q of the policy's action at the end (the authors' `_estimate_value`).
    pub(super) fn estimate_value(
        &self,
        z: &[f32],
        actions: &[f32],
        rng: &mut RandomState,
    ) -> Vec<f32> {
        let (h, da, l) = (self.cfg.horizon, self.act_dim, self.dims.latent_dim);
        let n = actions.len() / (h * da);
        let mut zs: Vec<f32> = z.repeat(n);
        let mut g = vec![0.0f32; n];
        let mut disc = 1.0f32;
        for t in 0..h {
            let x = concat_rows(&zs, l, &actions[t * n * da..(t + 1) * n * da], da);
            let r = self.reward_of(&x);
            zs = self.dynamics.output(&x);
            g.iter_mut().zip(&r).for_each(|(gi, ri)| *gi += disc * ri);
            disc *= self.discount;
        }
        let mut acts = Acts::default();
        let a = self.pi_forward(&zs, &mut acts, Some(rng)).action;
        let which = two_of(self.dims.num_q, rng);
        let q = self.q_pair(&self.qs, which, &concat_rows(&zs, l, &a, da), false);
        g.iter_mut().zip(&q).for_each(|(gi, qi)| *gi += disc * qi);
        g
    }

    /// TD targets of sub-trajectories `s` (`[H, B]`): `r + gamma min(Q_target(z', a'))` over two random target
    /// members, `z'` the encoded next observation, `a'` the policy prior's sample there; and `z'` (`[H, B, L]`),
    /// the consistency targets.
    pub fn td_targets(&self, s: &Slices, rng: &mut Streams) -> (Vec<f32>, Vec<f32>) {
        let (ds, da, l) = (self.obs_dim, self.act_dim, self.dims.latent_dim);
        let b = s.rewards.len() / self.cfg.horizon;
        let next_z = self.enc.output(&s.obs[b * ds..]);
        let mut acts = Acts::default();
        let next_a = self
            .pi_forward(&next_z, &mut acts, Some(&mut rng.noise))
            .action;
        let which = two_of(self.dims.num_q, &mut rng.pick);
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
        &self,
        s: &Slices,
        td: &[f32],
        next_z: &[f32],
        dropout: bool,
        rng: &mut Streams,
    ) -> WorldModelGrads {
        let t = &self.cfg;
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
            self.qs[q].forward_dropout(&xall, &mut qa, dropout.then_some(&mut rng.dropout));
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

    /// The policy prior's loss on latents `zp` (`[T, B, L]`) and its gradient (zero when the loss is not finite;
    /// `scale` takes the batch's Q first, as the authors' `update_pi`): loss `mean_t rho^t mean_b -(entropy_coef * scaled entropy +
    /// Q / scale)` with Q the mean of two random members (training mode: dropout) whose parameters stay fixed.
    pub(super) fn pi_grads(
        &self,
        zp: &[f32],
        steps: usize,
        b: usize,
        rng: &mut Streams,
        scale: &mut RunningScale,
    ) -> PiGrads {
        let t = &self.cfg;
        let (da, l, nb) = (self.act_dim, self.dims.latent_dim, self.support.len());
        let rows = steps * b;
        let mut acts = Acts::default();
        let o = self.pi_forward(zp, &mut acts, Some(&mut rng.noise));
        let x = concat_rows(zp, l, &o.action, da);
        let which = two_of(self.dims.num_q, &mut rng.pick);
        let mut qacts = [Acts::default(), Acts::default()];
        let mut q = vec![0.0f32; rows];
        let mut probs = [vec![0.0f32; rows * nb], vec![0.0f32; rows * nb]];
        for (m, &w) in which.iter().enumerate() {
            self.qs[w].forward_dropout(&x, &mut qacts[m], Some(&mut rng.dropout));
            for r in 0..rows {
                let v = self.support.decode(
                    &qacts[m].out[r * nb..(r + 1) * nb],
                    &mut probs[m][r * nb..(r + 1) * nb],
                );
                q[r] += 0.5 * v;
            }
        }
        scale.update(&q[..b], t.tau as f32);
        let sc = scale.value;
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
        let mut grad = vec![0.0f32; self.pi.params.len()];
        if loss.is_finite() {
            self.pi.backward(zp, &acts, &dout, Some(&mut grad), false);
        }
        PiGrads {
            loss,
            entropy,
            grad,
        }
    }
}
