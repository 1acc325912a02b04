//! How well a DPT knows a body: its next-state error on held-out trajectories, one step ahead and k steps ahead
//! open loop, beside the copy-last-state baseline, in units of the held-out data's own per-dimension std. The
//! pretraining probe (`bsp pretrain`'s `heldout_*` metrics) and `bsp dpt eval` both measure with this.
//!
//! k steps open loop: the window ending at step t predicts s_{t+1}; that prediction (not the true state) becomes
//! the window's newest state, followed by the true action a_{t+1}, and the window predicts s_{t+2}; and so on to
//! s_{t+k}, the oldest step dropped once the window is longer than the longest the model trained on. Copy-last at
//! horizon j predicts s_t for s_{t+j}.
use crate::error::NnError;
use crate::host::dpt::{HostDpt, Windows, Workspace};
use bsp_core::{ObsNormalizer, RandomState, Welford};
use bsp_data::{TrajectoryBuffer, Window, WindowLengths};
use std::path::{Path, PathBuf};

/// Held-out windows and the units errors are measured in.
pub struct BodyProbe {
    pub buffer: TrajectoryBuffer,
    /// The 1-step windows.
    pub windows: Vec<Window>,
    /// The open-loop horizon.
    pub k: usize,
    /// The longest window the open loop keeps.
    pub max_len: usize,
    /// Per-dimension mean and std of every held-out observation (std floored at 1e-6).
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// A model's errors on a [`BodyProbe`]: mean over windows of the squared error summed over dimensions, each
/// dimension in units of the held-out std.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ProbeErrors {
    /// 1 step ahead, on every window.
    pub next_state: f64,
    pub copy_last: f64,
    /// `k_step[j - 1]`: j steps ahead open loop, on the windows with k steps after them in their episode.
    pub k_step: Vec<f64>,
    pub k_copy_last: Vec<f64>,
    pub windows: usize,
    pub k_windows: usize,
}

impl ProbeErrors {
    /// The 1-step error in units of copy-last.
    pub fn ratio(&self) -> f64 {
        self.next_state / self.copy_last
    }

    /// The k-step error in units of copy-last at k.
    pub fn k_ratio(&self) -> f64 {
        match (self.k_step.last(), self.k_copy_last.last()) {
            (Some(e), Some(c)) => e / c,
            _ => f64::NAN,
        }
    }
}

impl BodyProbe {
    /// `n` windows sampled from `buffer` with `lengths` and `rng`; units from the buffer's observations.
    pub fn new(
        buffer: TrajectoryBuffer,
        n: usize,
        lengths: WindowLengths,
        k: usize,
        rng: &mut RandomState,
    ) -> Self {
        let ds = buffer.episodes()[0].obs_dim;
        let mut stats = Welford::new(ds);
        for e in buffer.episodes() {
            for t in 0..=e.steps() {
                let o: Vec<f64> = e.obs_at(t).iter().map(|&x| x as f64).collect();
                stats.update(&o);
            }
        }
        let windows = buffer.sample(n, lengths, rng);
        let std = stats
            .variance()
            .iter()
            .map(|v| v.sqrt().max(1e-6))
            .collect();
        Self {
            buffer,
            windows,
            k: k.max(1),
            max_len: lengths.h_max,
            mean: stats.mean.clone(),
            std,
        }
    }

    /// The errors of `net` (observations normalised by `normalizer`, as it was trained).
    pub fn evaluate(
        &self,
        net: &HostDpt,
        ws: &mut Workspace,
        normalizer: &ObsNormalizer,
    ) -> ProbeErrors {
        let (one, copy) = self.open_loop(net, ws, normalizer, &self.windows, 1);
        let room: Vec<Window> = self
            .windows
            .iter()
            .copied()
            .filter(|w| w.start + w.len - 1 + self.k <= self.buffer.episodes()[w.episode].steps())
            .collect();
        let (k_step, k_copy_last) = self.open_loop(net, ws, normalizer, &room, self.k);
        ProbeErrors {
            next_state: one[0],
            copy_last: copy[0],
            k_step,
            k_copy_last,
            windows: self.windows.len(),
            k_windows: room.len(),
        }
    }

    /// Mean errors of the model and of copy-last at horizons 1..=k over `windows` (each with k steps after it).
    fn open_loop(
        &self,
        net: &HostDpt,
        ws: &mut Workspace,
        normalizer: &ObsNormalizer,
        windows: &[Window],
        k: usize,
    ) -> (Vec<f64>, Vec<f64>) {
        let (ds, da) = (net.cfg.obs_dim, net.cfg.act_dim);
        let (mut err, mut copy) = (vec![0.0; k], vec![0.0; k]);
        if windows.is_empty() {
            return (vec![f64::NAN; k], vec![f64::NAN; k]);
        }
        let (mu, var) = (normalizer.stats.mean.clone(), normalizer.stats.variance());
        let scale: Vec<f64> = var
            .iter()
            .map(|v| (v + normalizer.epsilon).sqrt())
            .collect();
        let eps = self.buffer.episodes();
        let norm = |o: &[f32]| -> Vec<f32> {
            let mut x: Vec<f64> = o.iter().map(|&v| v as f64).collect();
            normalizer.normalize(&mut x);
            x.into_iter().map(|v| v as f32).collect()
        };
        for chunk in windows.chunks(256) {
            // Each window's steps so far: (normalised state, action).
            let mut seqs: Vec<Vec<(Vec<f32>, Vec<f32>)>> = chunk
                .iter()
                .map(|w| {
                    let e = &eps[w.episode];
                    (w.start..w.start + w.len)
                        .map(|t| (norm(e.obs_at(t)), e.action_at(t).to_vec()))
                        .collect()
                })
                .collect();
            for j in 1..=k {
                let l = seqs.iter().map(Vec::len).max().unwrap_or(1);
                let b = seqs.len();
                let (mut states, mut actions) =
                    (vec![0.0f32; b * l * ds], vec![0.0f32; b * l * da]);
                for (i, s) in seqs.iter().enumerate() {
                    let off = l - s.len();
                    for (p, (st, ac)) in s.iter().enumerate() {
                        let row = i * l + off + p;
                        states[row * ds..(row + 1) * ds].copy_from_slice(st);
                        actions[row * da..(row + 1) * da].copy_from_slice(ac);
                    }
                }
                let valid: Vec<usize> = seqs.iter().map(Vec::len).collect();
                let win = Windows {
                    len: l,
                    states: &states,
                    actions: &actions,
                    valid: &valid,
                    mask: None,
                };
                let pred = net.next_state_prediction(ws, &win);
                for (i, w) in chunk.iter().enumerate() {
                    let e = &eps[w.episode];
                    let t = w.start + w.len - 1;
                    let (truth, last) = (e.obs_at(t + j), e.obs_at(t));
                    for d in 0..ds {
                        let p = pred[i * ds + d] as f64 * scale[d] + mu[d];
                        let y = truth[d] as f64;
                        err[j - 1] += ((p - y) / self.std[d]).powi(2);
                        copy[j - 1] += ((last[d] as f64 - y) / self.std[d]).powi(2);
                    }
                    if j < k {
                        let s = &mut seqs[i];
                        s.push((
                            pred[i * ds..(i + 1) * ds].to_vec(),
                            e.action_at(t + j).to_vec(),
                        ));
                        if s.len() > self.max_len {
                            s.remove(0);
                        }
                    }
                }
            }
        }
        let n = windows.len() as f64;
        (
            err.into_iter().map(|x| x / n).collect(),
            copy.into_iter().map(|x| x / n).collect(),
        )
    }
}

/// Where a DPT checkpoint (`model.json`, `model.safetensors`, `normalizer.json`) lies under `dir`: `dir` itself, a
/// `bsp dpt train` run's `checkpoints/final/`, or the newest `checkpoints/round-*/dpt/` of a pretraining run.
pub fn find_checkpoint(dir: &Path) -> Result<PathBuf, NnError> {
    if dir.join("model.json").is_file() {
        return Ok(dir.to_path_buf());
    }
    let fin = dir.join("checkpoints/final");
    if fin.join("model.json").is_file() {
        return Ok(fin);
    }
    let rounds = dir.join("checkpoints");
    let newest = std::fs::read_dir(&rounds).ok().and_then(|entries| {
        entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("round-"))
                    && p.join("dpt/model.json").is_file()
            })
            .max()
    });
    newest.map(|p| p.join("dpt")).ok_or_else(|| NnError::File {
        path: dir.to_path_buf(),
        reason: "no DPT checkpoint here: expected model.json in it, in checkpoints/final/ (a `bsp dpt train` run) \
                 or in checkpoints/round-*/dpt/ (a `bsp pretrain` run)"
            .into(),
    })
}

/// What `bsp dpt eval` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalReport {
    pub model: String,
    pub data: String,
    pub seed: u64,
    #[serde(flatten)]
    pub errors: ProbeErrors,
    /// `next_state / copy_last` and the same at k.
    pub ratio: f64,
    pub k_ratio: f64,
    pub k: usize,
}

/// The errors of the DPT checkpoint under `model` ([`find_checkpoint`]) on every episode `bsp env record` wrote to
/// `data`: `windows` windows drawn with `seed` (lengths as in training), k steps open loop, units the data's own
/// per-dimension std.
pub fn evaluate_checkpoint(
    model: &Path,
    data: &Path,
    windows: usize,
    k: usize,
    seed: u64,
    threads: usize,
) -> Result<EvalReport, NnError> {
    if windows == 0 || k == 0 || threads == 0 {
        return Err(NnError::Config(
            "--windows, --k and --threads must be at least 1".into(),
        ));
    }
    let dir = find_checkpoint(model)?;
    let net = HostDpt::load(&dir)?;
    let normalizer =
        ObsNormalizer::load(&dir.join("normalizer.json"), net.cfg.obs_dim).map_err(|e| {
            NnError::File {
                path: dir.join("normalizer.json"),
                reason: format!("cannot load the observation normaliser: {e}"),
            }
        })?;
    let dataset = bsp_data::Dataset::load(data)?;
    let m = &dataset.meta;
    if (m.obs_dim, m.act_dim) != (net.cfg.obs_dim, net.cfg.act_dim) {
        return Err(NnError::Config(format!(
            "{} holds {}-dim observations and {}-dim actions ({}), the model takes {} and {}: record data of \
             the model's body",
            data.display(),
            m.obs_dim,
            m.act_dim,
            m.task,
            net.cfg.obs_dim,
            net.cfg.act_dim
        )));
    }
    let total: usize = dataset.episodes.iter().map(|e| e.steps()).sum();
    let mut buffer = TrajectoryBuffer::new(total.max(1));
    for e in dataset.episodes {
        buffer.push(e)?;
    }
    let mut rng = RandomState::new(bsp_core::derive_seed(seed, "dpt-eval-windows", 0));
    let probe = BodyProbe::new(buffer, windows, WindowLengths::default(), k, &mut rng);
    let mut ws = Workspace::new(threads);
    let errors = probe.evaluate(&net, &mut ws, &normalizer);
    Ok(EvalReport {
        model: dir.display().to_string(),
        data: data.display().to_string(),
        seed,
        ratio: errors.ratio(),
        k_ratio: errors.k_ratio(),
        k,
        errors,
    })
}
