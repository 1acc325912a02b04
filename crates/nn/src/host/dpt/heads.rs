//! The loss weights, the training gradients, the heads (masked reconstruction, next-state query, action) and the
//! public forward passes (predictions, errors, features, the actor).
use super::*;

/// How the loss of a training batch is weighed.
#[derive(Clone, Copy, Debug)]
pub struct LossWeights {
    pub state: f64,
    pub action: f64,
    /// Coefficient of the mean next-state squared error (`next_state_weight / obs_dim` in training).
    pub next_state: f64,
    /// The next-state pass sees the reconstruction pass's masked windows (what training did before issue 15);
    /// false: the windows unmasked, as the query is used (intrinsic reward, probes).
    pub query_masked: bool,
}

impl HostDpt {
    fn ensure(&self, ws: &mut Workspace, win: &Windows) {
        ws.ensure_pe(2 * win.len + 1, self.cfg.d_model);
    }

    /// `[B, obs_dim]`: each window's newest state (windows are left-padded, so it is row `L - 1`).
    fn newest_states(&self, win: &Windows) -> Vec<f32> {
        let (l, ds) = (win.len, self.cfg.obs_dim);
        (0..win.batch())
            .flat_map(|i| {
                win.states[(i * l + l - 1) * ds..(i * l + l) * ds]
                    .iter()
                    .copied()
            })
            .collect()
    }

    /// What the query head's output is trained towards: s_{t+1}, or its change from the newest state when the
    /// model is residual.
    fn query_targets<'n>(&self, win: &Windows, next: &'n [f32]) -> std::borrow::Cow<'n, [f32]> {
        if !self.cfg.next_state_residual {
            return std::borrow::Cow::Borrowed(next);
        }
        let last = self.newest_states(win);
        std::borrow::Cow::Owned(next.iter().zip(&last).map(|(n, s)| n - s).collect())
    }

    /// Sums the lanes' gradients into `ws.grad` in lane order.
    fn reduce_grads(&self, ws: &mut Workspace, used: usize) {
        zeros(&mut ws.grad, self.layout.size);
        for lane in &ws.lanes[..used] {
            add_assign(&mut ws.grad, &lane.grad);
        }
    }

    /// The masked-reconstruction loss and the next-state query's error of one batch, and their gradient (in
    /// `ws.grad`): [`crate::train::training_loss`]'s two passes, the second with the query appended to the
    /// windows unmasked (or to the same masked windows, `w.query_masked`). `next: [B, obs_dim]`. Returns the
    /// unweighted parts (recon already weighted by state/action).
    pub fn training_grads(
        &self,
        ws: &mut Workspace,
        win: &Windows,
        next: &[f32],
        w: LossWeights,
    ) -> LossParts {
        self.ensure(ws, win);
        let (counts_s, counts_a) = masked_counts(win);
        let b_total = win.batch();
        let pe = &ws.pe;
        let ds = self.cfg.obs_dim;
        let coef = w.next_state / b_total as f64;
        let target = self.query_targets(win, next);
        let query = Windows {
            mask: if w.query_masked { win.mask } else { None },
            ..*win
        };
        let used = Self::each_lane(&mut ws.lanes, b_total, |lane, w0, w1| {
            zeros(&mut lane.grad, self.layout.size);
            let (mut recon, mut next_state) = (0.0, 0.0);
            // Micro-batches of MICRO windows, so a pass's activations stay in the core's cache.
            for c0 in (w0..w1).step_by(MICRO) {
                let c1 = (c0 + MICRO).min(w1);
                self.plan(lane, win, c0, c1, false, Keep::Masked);
                self.forward(lane, pe);
                recon += self.recon_head(lane, w, (counts_s, counts_a), true);
                self.backward(lane);
                self.plan(lane, &query, c0, c1, true, Keep::Newest);
                self.forward(lane, pe);
                next_state += self.query_head(lane, &target[c0 * ds..c1 * ds], Some(coef));
                self.backward(lane);
            }
            lane.loss = LossParts {
                recon,
                next_state: next_state / b_total as f64,
            };
        });
        self.reduce_grads(ws, used);
        let mut total = LossParts::default();
        for lane in &ws.lanes[..used] {
            total.recon += lane.loss.recon;
            total.next_state += lane.loss.next_state;
        }
        total
    }

    /// The next-state query's mean squared error (summed over dimensions, averaged over windows) of one batch on
    /// the unmasked windows (`win.mask` ignored), and its gradient times `weight` in `ws.grad`: the second pass of
    /// [`HostDpt::training_grads`] alone, for a body model kept training on a task's transitions (SAC's
    /// `finetune.model_lr`). `next: [B, obs_dim]`.
    pub fn next_state_grads(
        &self,
        ws: &mut Workspace,
        win: &Windows,
        next: &[f32],
        weight: f64,
    ) -> f64 {
        self.ensure(ws, win);
        let b_total = win.batch();
        let pe = &ws.pe;
        let ds = self.cfg.obs_dim;
        let coef = weight / b_total as f64;
        let target = self.query_targets(win, next);
        let query = Windows { mask: None, ..*win };
        let used = Self::each_lane(&mut ws.lanes, b_total, |lane, w0, w1| {
            zeros(&mut lane.grad, self.layout.size);
            let mut next_state = 0.0;
            for c0 in (w0..w1).step_by(MICRO) {
                let c1 = (c0 + MICRO).min(w1);
                self.plan(lane, &query, c0, c1, true, Keep::Newest);
                self.forward(lane, pe);
                next_state += self.query_head(lane, &target[c0 * ds..c1 * ds], Some(coef));
                self.backward(lane);
            }
            lane.loss = LossParts {
                recon: 0.0,
                next_state: next_state / b_total as f64,
            };
        });
        self.reduce_grads(ws, used);
        ws.lanes[..used].iter().map(|l| l.loss.next_state).sum()
    }

    /// The masked-reconstruction loss of a batch ([`crate::masked_reconstruction_loss`]), forward only.
    pub fn recon_loss(
        &self,
        ws: &mut Workspace,
        win: &Windows,
        state_weight: f64,
        action_weight: f64,
    ) -> f64 {
        self.ensure(ws, win);
        let counts = masked_counts(win);
        let w = LossWeights {
            state: state_weight,
            action: action_weight,
            next_state: 0.0,
            query_masked: false,
        };
        let pe = &ws.pe;
        let used = Self::each_lane(&mut ws.lanes, win.batch(), |lane, w0, w1| {
            self.plan(lane, win, w0, w1, false, Keep::Masked);
            self.forward(lane, pe);
            lane.loss.recon = self.recon_head(lane, w, counts, false);
        });
        ws.lanes[..used].iter().map(|l| l.loss.recon).sum()
    }

    /// `[B, obs_dim]`: the next-state query's prediction for each window ([`crate::next_state_prediction`]; with
    /// `next_state_residual` the query's output plus the newest state).
    pub fn next_state_prediction(&self, ws: &mut Workspace, win: &Windows) -> Vec<f32> {
        self.ensure(ws, win);
        let pe = &ws.pe;
        let used = Self::each_lane(&mut ws.lanes, win.batch(), |lane, w0, w1| {
            self.plan(lane, win, w0, w1, true, Keep::Newest);
            self.forward(lane, pe);
            self.query_head(lane, &[], None);
        });
        let mut out: Vec<f32> = ws.lanes[..used]
            .iter()
            .flat_map(|l| l.ps.iter().copied())
            .collect();
        if self.cfg.next_state_residual {
            add_assign(&mut out, &self.newest_states(win));
        }
        out
    }

    /// `[B]`: `||prediction - next||^2` per window ([`crate::next_state_error`]).
    pub fn next_state_errors(&self, ws: &mut Workspace, win: &Windows, next: &[f32]) -> Vec<f32> {
        let ds = self.cfg.obs_dim;
        let pred = self.next_state_prediction(ws, win);
        pred.chunks_exact(ds)
            .zip(next.chunks_exact(ds))
            .map(|(p, t)| p.iter().zip(t).map(|(a, b)| (a - b) * (a - b)).sum())
            .collect()
    }

    /// `[B, 2 d_model]`: the backbone's output at each window's two newest tokens, the current state's and the
    /// masked action's (`win.mask` must mask each window's newest action), for an actor that reads the DPT as fixed
    /// features (SAC's frozen DPT actor). No activations are kept for a backward pass.
    pub fn features(&self, ws: &mut Workspace, win: &Windows) -> Vec<f32> {
        self.kept_outputs(ws, win, false, Keep::NewestPair)
    }

    /// The backbone's output at the rows `keep` selects (the query appended when `query`), forward only.
    fn kept_outputs(&self, ws: &mut Workspace, win: &Windows, query: bool, keep: Keep) -> Vec<f32> {
        self.ensure(ws, win);
        let pe = &ws.pe;
        let used = Self::each_lane(&mut ws.lanes, win.batch(), |lane, w0, w1| {
            self.plan(lane, win, w0, w1, query, keep);
            self.forward(lane, pe);
        });
        ws.lanes[..used]
            .iter()
            .flat_map(|l| {
                l.y[..l.plan.sel.as_ref().map_or(0, Vec::len) * self.cfg.d_model]
                    .iter()
                    .copied()
            })
            .collect()
    }

    /// `[B, d_model]`: the backbone's output at the next-state query token appended to each window (the row the
    /// next-state head reads; [`HostDpt::next_state_prediction`] is that head on it). With `win.mask` masking each
    /// window's newest action it is the body model's view of the next state before the action is chosen (a state
    /// feature); without a mask, the newest action given, the row the query is trained on. Forward only.
    pub fn query_features(&self, ws: &mut Workspace, win: &Windows) -> Vec<f32> {
        self.kept_outputs(ws, win, true, Keep::Newest)
    }

    /// `[B, act_dim]`: the action head over the pooled backbone output ([`crate::ActionHead::forward`]); `win.mask`
    /// masks each window's not-yet-chosen action. Keeps what [`HostDpt::actor_backward`] needs.
    pub fn actor_forward(&self, ws: &mut Workspace, win: &Windows, pooling: Pooling) -> Vec<f32> {
        self.ensure(ws, win);
        let pe = &ws.pe;
        let keep = match pooling {
            Pooling::Last => Keep::Newest,
            Pooling::State => Keep::SecondNewest,
            Pooling::Mean => Keep::All,
        };
        let used = Self::each_lane(&mut ws.lanes, win.batch(), |lane, w0, w1| {
            self.plan(lane, win, w0, w1, false, keep);
            self.forward(lane, pe);
            self.action_head_forward(lane, pooling);
        });
        ws.lanes[..used]
            .iter()
            .flat_map(|l| l.pa.iter().copied())
            .collect()
    }

    /// Writes to `ws.grad` the gradient of a loss whose gradient with respect to the last
    /// [`HostDpt::actor_forward`]'s output is `dmean` (`[B, act_dim]`).
    pub fn actor_backward(&self, ws: &mut Workspace, dmean: &[f32], pooling: Pooling) {
        let b = dmean.len() / self.cfg.act_dim;
        let da = self.cfg.act_dim;
        let used = Self::each_lane(&mut ws.lanes, b, |lane, w0, w1| {
            zeros(&mut lane.grad, self.layout.size);
            self.action_head_backward(lane, &dmean[w0 * da..w1 * da], pooling);
            self.backward(lane);
        });
        self.reduce_grads(ws, used);
    }

    /// The reconstruction heads on lane's masked rows: returns the lane's share of the weighted loss and, when
    /// `grad`, leaves `dL/dy` in `lane.dy`.
    fn recon_head(
        &self,
        lane: &mut Lane,
        w: LossWeights,
        (cs, ca): (usize, usize),
        grad: bool,
    ) -> f64 {
        let (d, ds, da) = (self.cfg.d_model, self.cfg.obs_dim, self.cfg.act_dim);
        let (lay, p) = (&self.layout, &self.params);
        let plan = &lane.plan;
        let sel = plan.sel.as_deref().expect("masked rows kept");
        lane.at_s.clear();
        lane.at_a.clear();
        for b in 0..plan.windows() {
            for (i, &r) in sel
                .iter()
                .enumerate()
                .take(plan.sel0[b + 1])
                .skip(plan.sel0[b])
            {
                let k = r - plan.row0[b];
                let step = plan.step0[b] + k / 2;
                if k % 2 == 0 {
                    lane.at_s.push((i, step))
                } else {
                    lane.at_a.push((i, step))
                }
            }
        }
        let r_out = sel.len();
        if grad {
            zeros(&mut lane.dy, r_out * d);
        }
        let mut loss = 0.0;
        for (at, head, truth, dim, weight, count) in [
            (&lane.at_s, lay.recon_state, &lane.states, ds, w.state, cs),
            (
                &lane.at_a,
                lay.recon_action,
                &lane.actions,
                da,
                w.action,
                ca,
            ),
        ] {
            let rows = at.len();
            if rows == 0 {
                continue;
            }
            fit(&mut lane.hs, rows * d);
            for (j, &(i, _)) in at.iter().enumerate() {
                lane.hs[j * d..(j + 1) * d].copy_from_slice(&lane.y[i * d..(i + 1) * d]);
            }
            fit(&mut lane.ps, rows * dim);
            head.forward(p, &mut lane.ps, &lane.hs);
            let coef = weight / count.max(1) as f64;
            let mut sum = 0.0f64;
            for (j, &(_, step)) in at.iter().enumerate() {
                let t = &truth[step * dim..(step + 1) * dim];
                let pr = &mut lane.ps[j * dim..(j + 1) * dim];
                let mut e = 0.0f64;
                for (x, &y) in pr.iter_mut().zip(t) {
                    let diff = *x - y;
                    e += (diff as f64) * (diff as f64);
                    // The prediction's slot becomes dL/d prediction.
                    *x = (coef * 2.0 / dim as f64) as f32 * diff;
                }
                sum += e / dim as f64;
            }
            loss += coef * sum;
            if grad {
                fit(&mut lane.dh, rows * d);
                head.backward(
                    p,
                    &mut lane.grad,
                    Some(&mut lane.dh),
                    false,
                    &lane.ps,
                    &lane.hs,
                );
                for (j, &(i, _)) in at.iter().enumerate() {
                    lane.dy[i * d..(i + 1) * d].copy_from_slice(&lane.dh[j * d..(j + 1) * d]);
                }
            }
        }
        loss
    }

    /// The next-state head on the query rows: `lane.ps = [windows, obs_dim]` predictions; with `coef` (the weight
    /// of the batch-mean error divided by B), returns the lane's summed squared error and leaves `dL/dy` in `lane.dy`.
    fn query_head(&self, lane: &mut Lane, next: &[f32], coef: Option<f64>) -> f64 {
        let (d, ds) = (self.cfg.d_model, self.cfg.obs_dim);
        let head = self.layout.recon_state;
        let rows = lane.plan.windows();
        fit(&mut lane.ps, rows * ds);
        head.forward(&self.params, &mut lane.ps, &lane.y);
        let Some(coef) = coef else { return 0.0 };
        let mut sum = 0.0f64;
        fit(&mut lane.dp, rows * ds);
        for ((g, &x), &t) in lane.dp.iter_mut().zip(&lane.ps).zip(next) {
            let diff = x - t;
            sum += (diff as f64) * (diff as f64);
            *g = (2.0 * coef) as f32 * diff;
        }
        fit(&mut lane.dy, rows * d);
        head.backward(
            &self.params,
            &mut lane.grad,
            Some(&mut lane.dy),
            false,
            &lane.dp,
            &lane.y,
        );
        sum
    }

    /// Pools lane's output rows per window into `lane.hs` (`[windows, d]`) and runs the action head:
    /// `lane.ha` = hidden (after ReLU), `lane.pa` = action means.
    fn action_head_forward(&self, lane: &mut Lane, pooling: Pooling) {
        let (d, lay) = (self.cfg.d_model, &self.layout);
        let plan = &lane.plan;
        let nb = plan.windows();
        fit(&mut lane.hs, nb * d);
        match pooling {
            Pooling::Last | Pooling::State => lane.hs.copy_from_slice(&lane.y[..nb * d]),
            Pooling::Mean => {
                for b in 0..nb {
                    let (r0, n) = (plan.row0[b], plan.n[b]);
                    let out = &mut lane.hs[b * d..(b + 1) * d];
                    out.fill(0.0);
                    for r in r0..r0 + n {
                        add_assign(out, &lane.y[r * d..(r + 1) * d]);
                    }
                    out.iter_mut().for_each(|o| *o /= n as f32);
                }
            }
        }
        fit(&mut lane.ha, nb * self.cfg.action_hidden);
        lay.head_hidden
            .forward(&self.params, &mut lane.ha, &lane.hs);
        relu_inplace(&mut lane.ha);
        fit(&mut lane.pa, nb * self.cfg.act_dim);
        lay.head_out.forward(&self.params, &mut lane.pa, &lane.ha);
    }

    fn action_head_backward(&self, lane: &mut Lane, dmean: &[f32], pooling: Pooling) {
        let (d, lay, p) = (self.cfg.d_model, &self.layout, &self.params);
        let nb = lane.plan.windows();
        fit(&mut lane.dh, nb * self.cfg.action_hidden);
        lay.head_out.backward(
            p,
            &mut lane.grad,
            Some(&mut lane.dh),
            false,
            dmean,
            &lane.ha,
        );
        relu_backward(&mut lane.dh, &lane.ha);
        fit(&mut lane.dp, nb * d);
        lay.head_hidden.backward(
            p,
            &mut lane.grad,
            Some(&mut lane.dp),
            false,
            &lane.dh,
            &lane.hs,
        );
        let r_out = lane.plan.out_rows();
        zeros(&mut lane.dy, r_out * d);
        match pooling {
            Pooling::Last | Pooling::State => lane.dy.copy_from_slice(&lane.dp),
            Pooling::Mean => {
                for b in 0..nb {
                    let (r0, n) = (lane.plan.row0[b], lane.plan.n[b]);
                    for r in r0..r0 + n {
                        for (o, &g) in lane.dy[r * d..(r + 1) * d]
                            .iter_mut()
                            .zip(&lane.dp[b * d..(b + 1) * d])
                        {
                            *o = g / n as f32;
                        }
                    }
                }
            }
        }
    }
}

/// Masked state and action tokens among the valid steps of every window.
fn masked_counts(win: &Windows) -> (usize, usize) {
    let Some(mask) = win.mask else { return (0, 0) };
    let l = win.len;
    let (mut s, mut a) = (0, 0);
    for (b, &v) in win.valid.iter().enumerate() {
        for i in l - v..l {
            s += usize::from(mask[b * 2 * l + 2 * i]);
            a += usize::from(mask[b * 2 * l + 2 * i + 1]);
        }
    }
    (s, a)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The last layer computed for the kept rows only gives what the full computation gives on those rows.
    #[test]
    fn keeping_only_the_rows_a_head_reads_changes_no_output() {
        let cfg = DptConfig {
            d_model: 16,
            heads: 2,
            mlp_ratio: 2,
            simnorm_group: 4,
            ..DptConfig::new(4, 2)
        };
        let mut host = HostDpt::new(&cfg).unwrap();
        let mut rng = bsp_core::RandomState::new(3);
        host.params
            .iter_mut()
            .for_each(|p| *p = rng.uniform(-0.5, 0.5) as f32);
        let (l, valid) = (5, vec![5, 2, 4]);
        let b = valid.len();
        let states: Vec<f32> = (0..b * l * 4)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let actions: Vec<f32> = (0..b * l * 2)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let mask: Vec<bool> = (0..b * 2 * l).map(|i| i % 3 == 1).collect();
        let win = Windows {
            len: l,
            states: &states,
            actions: &actions,
            valid: &valid,
            mask: Some(&mask),
        };
        let mut ws = Workspace::new(1);
        ws.ensure_pe(2 * l + 1, 16);
        let y_of = |ws: &mut Workspace, query: bool, keep: Keep| {
            let (lanes, pe) = (&mut ws.lanes, &ws.pe);
            host.plan(&mut lanes[0], &win, 0, b, query, keep);
            host.forward(&mut lanes[0], pe);
            (lanes[0].y.clone(), lanes[0].plan.sel.clone())
        };
        let d = 16;
        let mut checked = 0;
        for (query, keep) in [
            (true, Keep::Newest),
            (false, Keep::Masked),
            (false, Keep::Newest),
            (false, Keep::SecondNewest),
            (false, Keep::NewestPair),
        ] {
            let (all, _) = y_of(&mut ws, query, Keep::All);
            let (kept, sel) = y_of(&mut ws, query, keep);
            let sel = sel.expect("rows kept");
            assert!(!sel.is_empty() && sel.len() < all.len() / d);
            for (i, &r) in sel.iter().enumerate() {
                for j in 0..d {
                    let (a, k) = (all[r * d + j], kept[i * d + j]);
                    assert!(
                        (a - k).abs() <= 1e-6,
                        "{keep:?} row {r}[{j}]: full {a} kept {k}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 0);
    }
}
