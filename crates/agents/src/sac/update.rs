//! One SAC gradient step: the squashed Gaussian, the bootstrap targets, the critics' and the actor's steps.
use super::*;

/// The squashed sample of actor outputs `out` (`[B, 2A]`: means, then raw log-stds) with noise `eps`: actions
/// `tanh(mu + std eps)`, their log-probs, and what the backward needs (`std`, whether each log-std was clamped, the
/// derivative of the clipped log-std in the raw output).
pub struct Squashed {
    pub actions: Vec<f32>,
    pub log_prob: Vec<f32>,
    pub std: Vec<f32>,
    pub clamped: Vec<bool>,
    /// `d log_std / d raw`: 1 for the hard clamp (0 where `clamped`), the soft clip's `(max - min) (1 - tanh^2) / 2`.
    pub dls: Vec<f32>,
    pub log_std_mean: f64,
}

/// [`Squashed`] for `out` `[B, 2A]` and noise `eps` `[B, A]` (None: the mean action, log-probs 0), the log-std
/// kept in `bounds` by its clip.
pub fn squash(out: &[f32], eps: Option<&[f32]>, da: usize, bounds: LogStdBounds) -> Squashed {
    let b = out.len() / (2 * da);
    let mut s = Squashed {
        actions: vec![0.0; b * da],
        log_prob: vec![0.0; b],
        std: vec![0.0; b * da],
        clamped: vec![false; b * da],
        dls: vec![1.0; b * da],
        log_std_mean: 0.0,
    };
    let (lo, hi) = (bounds.min, bounds.max);
    let mut ls_sum = 0.0;
    for r in 0..b {
        let mut lp = 0.0f64;
        for j in 0..da {
            let mu = out[r * 2 * da + j];
            let raw = out[r * 2 * da + da + j] as f64;
            let ls = match bounds.clip {
                Clip::Hard => {
                    s.clamped[r * da + j] = raw < lo || raw > hi;
                    raw.clamp(lo, hi)
                }
                Clip::Soft => {
                    let t = raw.tanh();
                    s.dls[r * da + j] = (0.5 * (hi - lo) * (1.0 - t * t)) as f32;
                    bounds.soft_clip(raw)
                }
            };
            ls_sum += ls;
            let std = ls.exp() as f32;
            s.std[r * da + j] = std;
            let (u, e) = match eps {
                Some(e) => {
                    let e = e[r * da + j];
                    (mu + std * e, e as f64)
                }
                None => (mu, 0.0),
            };
            let a = u.tanh();
            s.actions[r * da + j] = a;
            lp += -0.5 * e * e - ls - 0.5 * LOG_2PI - ((1.0 - a * a + SQUASH_EPS) as f64).ln();
        }
        s.log_prob[r] = lp as f32;
    }
    s.log_std_mean = ls_sum / (b * da).max(1) as f64;
    s
}

/// L2 norm of `g`.
pub(super) fn l2_norm(g: &[f32]) -> f64 {
    g.iter()
        .map(|&v| (v as f64) * (v as f64))
        .sum::<f64>()
        .sqrt()
}

/// [`crate::policy::saturation_fraction`] of f32 actions.
pub(super) fn saturation(a: &[f32]) -> f64 {
    let a: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    crate::policy::saturation_fraction(&a)
}

/// Runs `a` and `b` on two threads when `parallel`, else one after the other.
pub(super) fn both<A: Send, B: Send>(
    parallel: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if !parallel {
        return (a(), b());
    }
    std::thread::scope(|s| {
        let h = s.spawn(b);
        let ra = a();
        (ra, h.join().expect("SAC worker panicked"))
    })
}

impl Sac {
    /// The bootstrap targets `r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s'))` of a batch whose
    /// next actions and log-probs are given.
    pub fn targets(
        &self,
        b: &Batch,
        next_actions: &[f32],
        next_log_prob: &[f32],
        alpha: f32,
    ) -> Vec<f32> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let xn = concat_rows(&b.next_obs, ds, next_actions, da);
        let par = self.cfg.sac.threads > 1;
        let (t0, t1) = (&self.q_target[0], &self.q_target[1]);
        let (q1, q2) = both(par, || t0.output(&xn), || t1.output(&xn));
        let g = self.cfg.sac.gamma as f32;
        (0..b.rewards.len())
            .map(|i| {
                let v = q1[i].min(q2[i]) - alpha * next_log_prob[i];
                b.rewards[i] + (1.0 - b.terminal[i]) * g * v
            })
            .collect()
    }

    /// One gradient step on `b` with the noise `eps` (`[B, A]` for the current states) and `eps_next` (the next).
    pub fn update_on(
        &mut self,
        b: &Batch,
        eps: &[f32],
        eps_next: &[f32],
    ) -> Result<StepInfo, AgentError> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let s = self.cfg.sac.clone();
        let lim = self.bounds();
        let par = s.threads > 1;
        let actor = &self.actor;
        let ((acts_pi, pi), nxt) = both(
            par,
            || {
                let mut a = Acts::default();
                actor.forward(&b.actor_in, &mut a);
                let sq = squash(&a.out, Some(eps), da, lim);
                (a, sq)
            },
            || squash(&actor.output(&b.next_actor_in), Some(eps_next), da, lim),
        );
        // Temperature: the loss -log_alpha (log pi + target) has gradient -mean(log pi + target); alpha itself is the
        // value before this step (SB3).
        let alpha = self.log_alpha.exp();
        let mean_lp = pi.log_prob.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let g_alpha = -(mean_lp + self.target_entropy) as f32;
        let alpha_loss = -(self.log_alpha as f64) * (mean_lp + self.target_entropy);
        let mut la = [self.log_alpha];
        self.opt_alpha.step(&mut la, &[g_alpha], s.alpha_lr, None);
        self.log_alpha = la[0];
        let y = self.targets(b, &nxt.actions, &nxt.log_prob, alpha);
        // Critics: 0.5 * sum_i mean((Q_i - y)^2), each stepped on its own thread, then Q_i(s, a_pi) kept for the
        // actor's backward.
        let xq = concat_rows(&b.obs, ds, &b.actions, da);
        let xpi = concat_rows(&b.obs, ds, &pi.actions, da);
        let critic_lr = s.critic_lr;
        let step_critic = |q: &mut Net, opt: &mut BlockAdam| {
            let mut a = Acts::default();
            q.forward(&xq, &mut a);
            let dq: Vec<f32> = a
                .out
                .iter()
                .zip(&y)
                .map(|(&q, &t)| (q - t) / bsz as f32)
                .collect();
            let loss: f64 = a
                .out
                .iter()
                .zip(&y)
                .map(|(&q, &t)| ((q - t) as f64).powi(2))
                .sum::<f64>()
                / bsz as f64
                * 0.5;
            let qm = a.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
            let mut g = vec![0.0f32; q.params.len()];
            q.backward(&xq, &a, &dq, Some(&mut g), false);
            opt.step(&mut q.params, &g, critic_lr, None);
            let mut api = Acts::default();
            q.forward(&xpi, &mut api);
            (loss, qm, api)
        };
        let [q1, q2] = &mut self.q;
        let [o1, o2] = &mut self.opt_q;
        let ((l1, m1, a1), (l2, m2, a2)) =
            both(par, || step_critic(q1, o1), || step_critic(q2, o2));
        let (actor_loss, ga) = self.actor_grad(b, &acts_pi, &pi, eps, alpha, [&a1, &a2]);
        let actor_grad_norm = l2_norm(&ga);
        let mean_action: Vec<f32> = acts_pi
            .out
            .chunks_exact(2 * da)
            .flat_map(|row| row[..da].iter().map(|v| v.tanh()))
            .collect();
        self.opt_actor
            .step(&mut self.actor.params, &ga, s.actor_lr, None);
        for i in 0..2 {
            self.q_target[i].polyak_from(&self.q[i], s.tau);
        }
        self.gradient_steps += 1;
        let info = StepInfo {
            critic_loss: l1 + l2,
            actor_loss,
            alpha: alpha as f64,
            alpha_loss,
            q_mean: 0.5 * (m1 + m2),
            entropy: -mean_lp,
            log_std_mean: pi.log_std_mean,
            action_saturation: saturation(&mean_action),
            actor_grad_norm,
        };
        if !(info.critic_loss.is_finite() && info.actor_loss.is_finite() && info.alpha.is_finite())
        {
            return Err(AgentError::NonFinite(format!(
                "loss: gradient step {} gave critic loss {}, actor loss {}, alpha {}",
                self.gradient_steps, info.critic_loss, info.actor_loss, info.alpha
            )));
        }
        Ok(info)
    }

    /// The actor loss `mean(alpha log pi(a|s) - min_i Q_i(s, a))` at the sampled actions `pi` (from the actor's
    /// forward `acts` on `b.actor_in` with noise `eps`) and its gradient with respect to the actor's parameters,
    /// given both critics' forward passes `q_acts` on `[b.obs, pi.actions]`. The minimum's gradient flows into the
    /// critic that gave it (the first on ties); the Gaussian part of the log-prob has gradient -1 with respect to
    /// each log-std and none with respect to the mean (reparameterised), the tanh correction
    /// `-log(1 - a^2 + 1e-6)` its own; a clamped log-std passes no gradient.
    pub fn actor_grad(
        &self,
        b: &Batch,
        acts: &Acts,
        pi: &Squashed,
        eps: &[f32],
        alpha: f32,
        q_acts: [&Acts; 2],
    ) -> (f64, Vec<f32>) {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let [a1, a2] = q_acts;
        let pick1: Vec<bool> = a1.out.iter().zip(&a2.out).map(|(x, y)| x <= y).collect();
        let d1: Vec<f32> = pick1
            .iter()
            .map(|&p| if p { -1.0 / bsz as f32 } else { 0.0 })
            .collect();
        let d2: Vec<f32> = pick1
            .iter()
            .map(|&p| if p { 0.0 } else { -1.0 / bsz as f32 })
            .collect();
        let min_q: Vec<f32> = a1.out.iter().zip(&a2.out).map(|(x, y)| x.min(*y)).collect();
        let loss = (0..bsz)
            .map(|i| (alpha * pi.log_prob[i] - min_q[i]) as f64)
            .sum::<f64>()
            / bsz as f64;
        let xpi = concat_rows(&b.obs, ds, &pi.actions, da);
        let (q1, q2) = (&self.q[0], &self.q[1]);
        let (g1, g2) = both(
            self.cfg.sac.threads > 1,
            || {
                q1.backward(&xpi, a1, &d1, None, true)
                    .expect("input gradient")
            },
            || {
                q2.backward(&xpi, a2, &d2, None, true)
                    .expect("input gradient")
            },
        );
        let w = ds + da;
        let k = alpha / bsz as f32;
        let mut dout = vec![0.0f32; bsz * 2 * da];
        for r in 0..bsz {
            for j in 0..da {
                let i = r * da + j;
                let a = pi.actions[i];
                let ga = g1[r * w + ds + j] + g2[r * w + ds + j];
                let one = 1.0 - a * a;
                let du = ga * one + k * 2.0 * a * one / (one + SQUASH_EPS);
                dout[r * 2 * da + j] = du;
                dout[r * 2 * da + da + j] = if pi.clamped[i] {
                    0.0
                } else {
                    (du * pi.std[i] * eps[i] - k) * pi.dls[i]
                };
            }
        }
        let mut g = vec![0.0f32; self.actor.params.len()];
        self.actor
            .backward(&b.actor_in, acts, &dout, Some(&mut g), false);
        (loss, g)
    }
}
