//! Training the DPT on recorded trajectories by masked reconstruction plus the next-state query (spec 3.2.1,
//! 3.2.3), with a held-out next-state error against the copy-last-state baseline.
use crate::batch::WindowBatch;
use crate::dpt::{Dpt, DptConfig, DptInput};
use crate::error::NnError;
use crate::objective::{
    MaskConfig, masked_reconstruction_loss, next_state_error, sample_token_mask,
};
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_data::{Episode, TrajectoryBuffer, Window, WindowLengths};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor};

/// The `[train]` section.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Gradient updates.
    pub steps: usize,
    /// Windows per update.
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Adam's epsilon (PyTorch's default; burn's own is 1e-5).
    pub adam_eps: f64,
    /// Weight of the next-state query's squared error beside the masked reconstruction loss.
    pub next_state_weight: f64,
    pub windows: WindowLengths,
    pub mask: MaskConfig,
    /// Share of episodes held out for evaluation (the last ones recorded).
    pub holdout: f64,
    /// Held-out windows evaluated.
    pub eval_windows: usize,
    /// Updates between evaluations.
    pub eval_every: usize,
    /// `host` (the hand-written engine, AdamW on the host) or `burn` (burn autodiff and burn's AdamW).
    pub engine: Engine,
    /// Worker threads of the host engine (results depend on this number, never on scheduling).
    pub threads: usize,
    /// The next-state pass trains on the masked windows (the behaviour before issue 15, and so what a recorded
    /// configuration that does not name it gets); false (`bsp dpt train`'s default): on the windows unmasked, as
    /// the query is used.
    #[serde(default = "masked")]
    pub query_masked: bool,
    /// The learning rate over the updates: `constant`, or `cosine` from `lr` to `lr_final` after `warmup` linear
    /// warm-up updates.
    pub lr_schedule: LrSchedule,
    pub lr_final: f64,
    pub warmup: usize,
}

fn masked() -> bool {
    true
}

/// How the learning rate moves over a run's updates ([`scheduled_lr`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    Cosine,
}

/// The learning rate of update `step` (0-based) of `total`: `lr` throughout (`Constant`), or a linear warm-up over
/// the first `warmup` updates to `lr` followed by a half cosine down to `lr_final` at the last update (`Cosine`).
pub fn scheduled_lr(
    schedule: LrSchedule,
    lr: f64,
    lr_final: f64,
    warmup: usize,
    step: usize,
    total: usize,
) -> f64 {
    match schedule {
        LrSchedule::Constant => lr,
        LrSchedule::Cosine => {
            if step < warmup {
                return lr * (step + 1) as f64 / warmup as f64;
            }
            let span = total.saturating_sub(warmup + 1).max(1) as f64;
            let p = ((step - warmup) as f64 / span).min(1.0);
            lr_final + 0.5 * (lr - lr_final) * (1.0 + (std::f64::consts::PI * p).cos())
        }
    }
}

/// Checks a schedule's numbers (`what` names the section in the message).
pub fn validate_schedule(what: &str, lr: f64, lr_final: f64) -> Result<(), NnError> {
    if !(lr > 0.0 && lr.is_finite()) {
        return Err(NnError::Config(format!(
            "{what}.lr must be a positive number, got {lr}"
        )));
    }
    if !(lr_final >= 0.0 && lr_final <= lr) {
        return Err(NnError::Config(format!(
            "{what}.lr_final must be in [0, {what}.lr = {lr}], got {lr_final}"
        )));
    }
    Ok(())
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch: 256,
            lr: 1e-3,
            weight_decay: 1e-4,
            adam_eps: 1e-8,
            next_state_weight: 10.0,
            windows: WindowLengths::default(),
            mask: MaskConfig::default(),
            holdout: 0.1,
            eval_windows: 1024,
            eval_every: 200,
            engine: Engine::Host,
            threads: 2,
            query_masked: false,
            lr_schedule: LrSchedule::Constant,
            lr_final: 0.0,
            warmup: 0,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        if self.steps == 0
            || self.batch == 0
            || self.eval_windows == 0
            || self.eval_every == 0
            || self.threads == 0
        {
            return Err(NnError::Config("train.steps, train.batch, train.eval_windows, train.eval_every and train.threads must be at least 1".into()));
        }
        validate_schedule("train", self.lr, self.lr_final)?;
        if !(self.holdout > 0.0 && self.holdout < 1.0) {
            return Err(NnError::Config(format!(
                "train.holdout must be in (0, 1), got {}",
                self.holdout
            )));
        }
        self.windows.validate()?;
        self.mask.validate()
    }
}

/// One evaluation: held-out next-state squared error (normalised observations) of the model and of predicting
/// that the state does not change.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Eval {
    pub step: usize,
    pub train_loss: f64,
    pub heldout_next_state_error: f64,
    pub copy_last_error: f64,
}

/// The DPT's training loss on one batch: the masked-reconstruction loss under `mask` plus the next-state query's
/// squared error (in a second pass, on the windows unmasked as the query is used, or with `query_masked` on the
/// same masked windows) times `next_state_weight / obs_dim`. Returns (that total, the masked-reconstruction part
/// alone).
pub fn training_loss(
    model: &Dpt,
    batch: &WindowBatch,
    mask: Vec<bool>,
    mask_cfg: &MaskConfig,
    next_state_weight: f64,
    query_masked: bool,
    device: &Device,
) -> (Tensor<1>, Tensor<1>) {
    let input = batch.input(Some(mask), false, device);
    let recon = masked_reconstruction_loss(model, &input, mask_cfg);
    let query = if query_masked {
        input
    } else {
        DptInput {
            mask: None,
            ..input
        }
    };
    let next = next_state_error(model, &query, batch.next_states(device)).mean();
    (
        recon.clone() + next * (next_state_weight / batch.obs_dim as f64),
        recon,
    )
}

/// One DPT update's loss values and gradients (the optimiser step is the caller's: `bsp dpt train` uses burn's
/// AdamW, stage 1 the host Adam with its global clip).
pub struct Update {
    /// The training loss ([`training_loss`]) and its masked-reconstruction part.
    pub loss: f64,
    pub recon: f64,
    pub grads: GradientsParams,
}

/// What one DPT update draws and weighs.
#[derive(Clone, Copy, Debug)]
pub struct UpdateSpec<'a> {
    /// Windows per update.
    pub batch: usize,
    pub windows: WindowLengths,
    pub mask: &'a MaskConfig,
    pub next_state_weight: f64,
    /// The next-state pass on the masked windows ([`training_loss`]).
    pub query_masked: bool,
}

/// The one DPT update of every training loop: `spec.batch` windows sampled from `buffer` with `rng` (observations
/// normalised by `normalizer`), a token mask from the same stream, [`training_loss`] and its gradients. A
/// non-finite loss is `Err` with its value (the caller names the fix).
/// What one DPT update trains on: `spec.batch` windows sampled from `buffer` with `rng` (observations normalised
/// by `normalizer`), then their token mask from the same stream. Both engines' updates draw through this.
fn sample_batch(
    buffer: &TrajectoryBuffer,
    normalizer: &ObsNormalizer,
    rng: &mut RandomState,
    spec: &UpdateSpec,
) -> (WindowBatch, Vec<bool>) {
    let windows = buffer.sample(spec.batch, spec.windows, rng);
    let batch = WindowBatch::gather(buffer, &windows, Some(normalizer));
    let mask = sample_token_mask(&batch.valid, batch.len, spec.mask.ratio, || {
        rng.random_sample()
    });
    (batch, mask)
}

pub fn dpt_update(
    model: &Dpt,
    buffer: &TrajectoryBuffer,
    normalizer: &ObsNormalizer,
    rng: &mut RandomState,
    spec: &UpdateSpec,
    device: &Device,
) -> Result<Update, f64> {
    let (batch, mask) = sample_batch(buffer, normalizer, rng, spec);
    let (loss, recon) = training_loss(
        model,
        &batch,
        mask,
        spec.mask,
        spec.next_state_weight,
        spec.query_masked,
        device,
    );
    let values: Vec<f32> = Tensor::cat(vec![loss.clone(), recon.detach()], 0)
        .into_data()
        .try_into_vec()
        .expect("f32 losses");
    if !values.iter().all(|v| v.is_finite()) {
        return Err(values[0] as f64);
    }
    Ok(Update {
        loss: values[0] as f64,
        recon: values[1] as f64,
        grads: GradientsParams::from_grads(loss.backward(), model),
    })
}

pub struct Trainer {
    pub model: Dpt,
    pub normalizer: ObsNormalizer,
    cfg: TrainConfig,
    train: TrajectoryBuffer,
    heldout: TrajectoryBuffer,
    heldout_windows: Vec<Window>,
    rng: RandomState,
    device: Device,
    /// The host engine when `engine = "host"` (then `model` is brought up to date at the end of `run`).
    host: Option<HostLearner>,
}

impl Trainer {
    /// Splits `episodes` (the last `holdout` share held out), fits the observation normaliser on the training
    /// part, and initialises the model from `seed`.
    pub fn new(
        model_cfg: &DptConfig,
        cfg: TrainConfig,
        episodes: Vec<Episode>,
        seed: u64,
        device: Device,
    ) -> Result<Self, NnError> {
        cfg.validate()?;
        let n_held = ((episodes.len() as f64 * cfg.holdout).round() as usize).max(1);
        if episodes.len() < 2 || n_held >= episodes.len() {
            return Err(NnError::Config(format!(
                "need at least 2 episodes to hold some out, got {}",
                episodes.len()
            )));
        }
        let capacity: usize = episodes.iter().map(Episode::steps).sum();
        let (mut train, mut heldout) = (
            TrajectoryBuffer::new(capacity),
            TrajectoryBuffer::new(capacity),
        );
        let mut normalizer = ObsNormalizer::new(model_cfg.obs_dim, None, 1e-8)?;
        let split = episodes.len() - n_held;
        for (i, e) in episodes.into_iter().enumerate() {
            if i < split {
                for t in 0..=e.steps() {
                    let o: Vec<f64> = e.obs_at(t).iter().map(|&x| x as f64).collect();
                    normalizer.update(&o);
                }
                train.push(e)?;
            } else {
                heldout.push(e)?;
            }
        }
        let mut eval_rng = RandomState::new(derive_seed(seed, "dpt-heldout", 0));
        let heldout_windows = heldout.sample(cfg.eval_windows, cfg.windows, &mut eval_rng);
        let model = model_cfg.init(seed, &device)?;
        let host = HostLearner::for_engine(
            cfg.engine,
            &model,
            model_cfg,
            cfg.threads,
            cfg.adam_eps,
            cfg.weight_decay,
        )?;
        Ok(Self {
            host,
            model,
            normalizer,
            rng: RandomState::new(derive_seed(seed, "dpt-train", 0)),
            cfg,
            train,
            heldout,
            heldout_windows,
            device,
        })
    }

    /// Held-out next-state error of the current model and of the copy-last-state baseline.
    pub fn evaluate(&mut self) -> (f64, f64) {
        let (mut model_err, mut copy_err, mut n) = (0.0, 0.0, 0usize);
        for chunk in self.heldout_windows.chunks(256) {
            let batch = WindowBatch::gather(&self.heldout, chunk, Some(&self.normalizer));
            let err: Vec<f32> = match &mut self.host {
                Some(h) => h.net.next_state_errors(
                    &mut h.ws,
                    &crate::host::dpt::Windows::of(&batch, None),
                    &batch.next_states,
                ),
                None => {
                    let input = batch.input(None, true, &self.device);
                    next_state_error(&self.model, &input, batch.next_states(&self.device))
                        .into_data()
                        .try_into_vec()
                        .expect("f32 errors")
                }
            };
            model_err += err.iter().map(|&e| e as f64).sum::<f64>();
            let (l, ds) = (batch.len, batch.obs_dim);
            for i in 0..batch.batch {
                let last = &batch.states[(i * l + l - 1) * ds..(i * l + l) * ds];
                let next = &batch.next_states[i * ds..(i + 1) * ds];
                copy_err += last
                    .iter()
                    .zip(next)
                    .map(|(a, b)| ((a - b) as f64).powi(2))
                    .sum::<f64>();
            }
            n += batch.batch;
        }
        (model_err / n as f64, copy_err / n as f64)
    }

    /// Runs all updates, calling `on_eval` at every evaluation (and once at the end).
    pub fn run(&mut self, mut on_eval: impl FnMut(&Eval)) -> Result<Eval, NnError> {
        let mut optim = AdamWConfig::new()
            .with_epsilon(self.cfg.adam_eps as f32)
            .with_weight_decay(self.cfg.weight_decay as f32)
            .init();
        let mut last = None;
        let mask = self.cfg.mask.clone();
        let spec = UpdateSpec {
            batch: self.cfg.batch,
            windows: self.cfg.windows,
            mask: &mask,
            next_state_weight: self.cfg.next_state_weight,
            query_masked: self.cfg.query_masked,
        };
        for step in 1..=self.cfg.steps {
            let c = &self.cfg;
            let lr = scheduled_lr(c.lr_schedule, c.lr, c.lr_final, c.warmup, step - 1, c.steps);
            let non_finite = |value: f64| {
                NnError::NonFinite(format!(
                    "training loss became {value} at update {step}: lower train.lr"
                ))
            };
            let value = match &mut self.host {
                Some(h) => {
                    let (loss, _) = h
                        .update(
                            &self.train,
                            &self.normalizer,
                            &mut self.rng,
                            &spec,
                            lr,
                            None,
                        )
                        .map_err(non_finite)?;
                    loss
                }
                None => {
                    let update = dpt_update(
                        &self.model,
                        &self.train,
                        &self.normalizer,
                        &mut self.rng,
                        &spec,
                        &self.device,
                    )
                    .map_err(non_finite)?;
                    self.model = optim.step(lr, self.model.clone(), update.grads);
                    update.loss
                }
            };
            if step % self.cfg.eval_every == 0 || step == self.cfg.steps {
                let (heldout, copy) = self.evaluate();
                let e = Eval {
                    step,
                    train_loss: value,
                    heldout_next_state_error: heldout,
                    copy_last_error: copy,
                };
                on_eval(&e);
                last = Some(e);
            }
        }
        if let Some(h) = &self.host {
            self.model = h.sync(self.model.clone())?;
        }
        Ok(last.expect("at least one evaluation"))
    }
}

/// Which implementation runs the DPT: burn's autodiff (the reference, and the route to a GPU backend) or the
/// hand-written host engine ([`crate::host::dpt`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    Burn,
    Host,
}

/// The DPT on the host engine with its AdamW: what a training loop keeps when `engine = "host"`.
pub struct HostLearner {
    pub net: crate::host::dpt::HostDpt,
    pub ws: crate::host::dpt::Workspace,
    pub adam: crate::host::adam::BlockAdam,
}

impl HostLearner {
    /// The host copy of `model` (same weights), `threads` worker threads, AdamW with `eps` and `weight_decay`.
    pub fn new(
        model: &Dpt,
        cfg: &DptConfig,
        threads: usize,
        eps: f64,
        weight_decay: f64,
    ) -> Result<Self, NnError> {
        if threads == 0 {
            return Err(NnError::Config("threads must be at least 1".into()));
        }
        let net = crate::host::dpt::HostDpt::from_burn(model, cfg, true)?;
        let adam = crate::host::adam::BlockAdam::new(net.params.len(), eps, weight_decay);
        Ok(Self {
            net,
            ws: crate::host::dpt::Workspace::new(threads),
            adam,
        })
    }

    /// The host learner when `engine` is the host engine (None for burn), as [`HostLearner::new`].
    pub fn for_engine(
        engine: Engine,
        model: &Dpt,
        cfg: &DptConfig,
        threads: usize,
        eps: f64,
        weight_decay: f64,
    ) -> Result<Option<Self>, NnError> {
        match engine {
            Engine::Host => Self::new(model, cfg, threads, eps, weight_decay).map(Some),
            Engine::Burn => Ok(None),
        }
    }

    /// [`dpt_update`] on the host engine followed by the AdamW step (learning rate `lr`, global clip `max_norm`):
    /// the same draws from `rng` (windows, then the token mask), the same loss. Returns (loss, reconstruction part);
    /// a non-finite loss is `Err` with its value, before any step.
    pub fn update(
        &mut self,
        buffer: &TrajectoryBuffer,
        normalizer: &ObsNormalizer,
        rng: &mut RandomState,
        spec: &UpdateSpec,
        lr: f64,
        max_norm: Option<f64>,
    ) -> Result<(f64, f64), f64> {
        let (batch, mask) = sample_batch(buffer, normalizer, rng, spec);
        let ds = batch.obs_dim as f64;
        let w = crate::host::dpt::LossWeights {
            state: spec.mask.state_weight,
            action: spec.mask.action_weight,
            next_state: spec.next_state_weight / ds,
            query_masked: spec.query_masked,
        };
        let parts = self.net.training_grads(
            &mut self.ws,
            &crate::host::dpt::Windows::of(&batch, Some(&mask)),
            &batch.next_states,
            w,
        );
        let loss = parts.recon + parts.next_state * w.next_state;
        if !loss.is_finite() || !self.ws.grad.iter().all(|g| g.is_finite()) {
            return Err(loss);
        }
        self.adam
            .step(&mut self.net.params, &self.ws.grad, lr, max_norm);
        Ok((loss, parts.recon))
    }

    /// The next-state error of each window's transition, `batch` windows at a time
    /// ([`crate::intrinsic::rewards_for_windows`] on the host engine).
    pub fn rewards(
        &mut self,
        buffer: &TrajectoryBuffer,
        windows: &[Window],
        normalizer: Option<&ObsNormalizer>,
        batch: usize,
    ) -> Vec<f32> {
        let mut out = Vec::with_capacity(windows.len());
        for chunk in windows.chunks(batch.max(1)) {
            let b = WindowBatch::gather(buffer, chunk, normalizer);
            out.extend(self.net.next_state_errors(
                &mut self.ws,
                &crate::host::dpt::Windows::of(&b, None),
                &b.next_states,
            ));
        }
        out
    }

    /// `model` with the host weights written into it.
    pub fn sync(&self, model: Dpt) -> Result<Dpt, NnError> {
        self.net.into_burn(model)
    }
}
