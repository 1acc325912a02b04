//! One update: the TD targets, the world model's joint loss and its gradients ([`WorldModel`]), the optimisers'
//! steps, the policy prior's step, the Polyak step.
use super::*;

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
            let mut nets: Vec<&mut Net> = vec![
                &mut self.model.enc,
                &mut self.model.dynamics,
                &mut self.model.reward,
            ];
            nets.extend(self.model.qs.iter_mut());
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
        for (tg, q) in self.model.q_target.iter_mut().zip(&self.model.qs) {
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

    /// [`WorldModel::td_targets`] with this agent's streams.
    pub fn td_targets(&mut self, s: &Slices) -> (Vec<f32>, Vec<f32>) {
        self.model.td_targets(s, &mut self.rng)
    }

    /// [`WorldModel::world_model_grads`] with this agent's streams.
    pub fn world_model_grads(
        &mut self,
        s: &Slices,
        td: &[f32],
        next_z: &[f32],
        dropout: bool,
    ) -> WorldModelGrads {
        self.model
            .world_model_grads(s, td, next_z, dropout, &mut self.rng)
    }

    /// The policy step on latents `zp` (`[T, B, L]`) ([`WorldModel::pi_grads`], clipped, one Adam step).
    fn update_pi(
        &mut self,
        zp: &[f32],
        steps: usize,
        b: usize,
    ) -> Result<(f64, f64, f64), AgentError> {
        let t = &self.cfg.tdmpc2;
        let p = self
            .model
            .pi_grads(zp, steps, b, &mut self.rng, &mut self.scale);
        if !p.loss.is_finite() {
            return Err(AgentError::NonFinite(format!(
                "loss: update {} had a non-finite policy loss",
                self.gradient_steps + 1
            )));
        }
        let mut gs = vec![p.grad];
        let norm = clip_all(&mut gs, t.grad_clip_norm);
        self.opt_pi
            .step(&mut self.model.pi.params, &gs[0], t.lr, None);
        Ok((p.loss, norm, p.entropy))
    }
}
