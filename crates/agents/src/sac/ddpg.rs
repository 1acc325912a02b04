//! One DDPG gradient step on SAC's networks and replay (`algo = "ddpg"`, [`SacAlgo::Ddpg`]).
use super::*;

impl Sac {
    /// One DDPG gradient step on `b` (`algo = "ddpg"`; see [`SacAlgo::Ddpg`]): the critic on the target
    /// `r + gamma (1 - terminal) Q'(s', tanh(mu'(s')))`, then the actor on `-mean Q(s, tanh(mu(s)))` through the
    /// updated critic, then the target critic and actor by `tau`.
    pub fn update_ddpg(&mut self, b: &Batch) -> Result<StepInfo, AgentError> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let s = self.cfg.sac.clone();
        let target = self
            .actor_target
            .as_ref()
            .expect("a DDPG agent has a target actor");
        let next_a: Vec<f32> = target
            .output(&b.next_actor_in)
            .iter()
            .map(|v| v.tanh())
            .collect();
        let qn = self.q_target[0].output(&concat_rows(&b.next_obs, ds, &next_a, da));
        let g = s.gamma as f32;
        let y: Vec<f32> = (0..bsz)
            .map(|i| b.rewards[i] + (1.0 - b.terminal[i]) * g * qn[i])
            .collect();
        // The critic: mean((Q - y)^2) (SB3's F.mse_loss).
        let xq = concat_rows(&b.obs, ds, &b.actions, da);
        let mut a = Acts::default();
        self.q[0].forward(&xq, &mut a);
        let dq: Vec<f32> = a
            .out
            .iter()
            .zip(&y)
            .map(|(&q, &t)| 2.0 * (q - t) / bsz as f32)
            .collect();
        let critic_loss = a
            .out
            .iter()
            .zip(&y)
            .map(|(&q, &t)| ((q - t) as f64).powi(2))
            .sum::<f64>()
            / bsz as f64;
        let q_mean = a.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let mut gq = vec![0.0f32; self.q[0].params.len()];
        self.q[0].backward(&xq, &a, &dq, Some(&mut gq), false);
        self.opt_q[0].step(&mut self.q[0].params, &gq, s.critic_lr, None);
        // The actor through the updated critic.
        let (actor_loss, ga, mu) = self.ddpg_actor_grad(b);
        let actor_grad_norm = l2_norm(&ga);
        self.opt_actor
            .step(&mut self.actor.params, &ga, s.actor_lr, None);
        self.q_target[0].polyak_from(&self.q[0], s.tau);
        if let Some(t) = &mut self.actor_target {
            t.polyak_from(&self.actor, s.tau);
        }
        self.gradient_steps += 1;
        let info = StepInfo {
            critic_loss,
            actor_loss,
            q_mean,
            action_saturation: saturation(&mu),
            actor_grad_norm,
            ..StepInfo::default()
        };
        if !(critic_loss.is_finite() && actor_loss.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "loss: DDPG gradient step {} gave critic loss {critic_loss}, actor loss {actor_loss}",
                self.gradient_steps
            )));
        }
        Ok(info)
    }

    /// DDPG's actor loss `-mean Q_0(s, tanh(mu(s)))` on `b`, its gradient in the actor's parameters, and the
    /// actions `tanh(mu(s))`.
    pub fn ddpg_actor_grad(&self, b: &Batch) -> (f64, Vec<f32>, Vec<f32>) {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let mut acts = Acts::default();
        self.actor.forward(&b.actor_in, &mut acts);
        let mu: Vec<f32> = acts.out.iter().map(|v| v.tanh()).collect();
        let xpi = concat_rows(&b.obs, ds, &mu, da);
        let mut aq = Acts::default();
        self.q[0].forward(&xpi, &mut aq);
        let loss = -aq.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let dy = vec![-1.0 / bsz as f32; bsz];
        let gx = self.q[0]
            .backward(&xpi, &aq, &dy, None, true)
            .expect("input gradient");
        let w = ds + da;
        let mut dout = vec![0.0f32; bsz * da];
        for r in 0..bsz {
            for j in 0..da {
                let m = mu[r * da + j];
                dout[r * da + j] = gx[r * w + ds + j] * (1.0 - m * m);
            }
        }
        let mut g = vec![0.0f32; self.actor.params.len()];
        self.actor
            .backward(&b.actor_in, &acts, &dout, Some(&mut g), false);
        (loss, g, mu)
    }
}
