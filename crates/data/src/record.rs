//! Recorded trajectories on disk: a directory with `trajectories.safetensors` (the float arrays; loadable in
//! Python with the `safetensors` package) and `meta.json` (what was recorded, and how).
//!
//! Tensors: `obs` f32 `[sum(steps + 1), obs_dim]`, `actions` f32 `[sum(steps), act_dim]`, `rewards` f32
//! `[sum(steps)]`, `episode_steps` i64 `[episodes]`, and where recorded `reward_inputs` f64 `[sum(steps), k]`;
//! episode i's rows follow episode i - 1's.
use crate::episode::Episode;
use bsp_core::write_atomic;
use bsp_env::{EndReason, TaskId};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::path::{Path, PathBuf};

pub const TENSORS: &str = "trajectories.safetensors";
pub const META: &str = "meta.json";
const FORMAT: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    /// An episode or buffer whose contents do not fit (the message says how).
    #[error("{0}")]
    Invalid(String),
    /// A configuration value out of range (the message names it).
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Env(#[from] bsp_env::EnvError),
}

/// What `meta.json` holds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetMeta {
    pub format: u32,
    /// The env configuration's task (a task, or a body when tasks were cycled).
    pub task: String,
    pub policy: String,
    pub seed: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Observation parts in order, with sizes.
    pub obs_parts: Vec<(String, usize)>,
    /// Per episode: its task and why it ended (`null`: the recording stopped mid-episode).
    pub episodes: Vec<EpisodeMeta>,
    /// Reward inputs per transition ([`Episode::reward_inputs`], tensor `reward_inputs` f64 `[sum(steps), k]`);
    /// 0 (and left out): none recorded, as in files written before they were.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub reward_inputs: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeMeta {
    pub task: String,
    pub steps: usize,
    pub end: Option<EndReason>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub episodes: Vec<Episode>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    write_atomic(path, bytes).map_err(|e| DataError::File {
        path: path.to_path_buf(),
        reason: format!("cannot write: {e}"),
    })
}

impl Dataset {
    /// `episodes` with `meta`'s per-episode entries (task, length, end reason) and reward-input width filled in
    /// from them (what `meta` said of either is replaced).
    pub fn of(mut meta: DatasetMeta, episodes: Vec<Episode>) -> Self {
        meta.episodes = episodes
            .iter()
            .map(|e| EpisodeMeta {
                task: e.task.name().into(),
                steps: e.steps(),
                end: e.end,
            })
            .collect();
        meta.reward_inputs = episodes.first().map_or(0, Episode::reward_inputs_width);
        Self { meta, episodes }
    }

    /// Writes `dir/trajectories.safetensors` and `dir/meta.json` (each atomically), creating `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), DataError> {
        let err = |reason: String| DataError::File {
            path: dir.to_path_buf(),
            reason,
        };
        std::fs::create_dir_all(dir)
            .map_err(|e| err(format!("cannot create the directory: {e}")))?;
        let (d, a) = (self.meta.obs_dim, self.meta.act_dim);
        let cat = |f: fn(&Episode) -> &Vec<f32>| {
            self.episodes
                .iter()
                .flat_map(|e| f(e).iter().copied())
                .collect::<Vec<f32>>()
        };
        let (obs, actions, rewards) = (
            f32_bytes(&cat(|e| &e.obs)),
            f32_bytes(&cat(|e| &e.actions)),
            f32_bytes(&cat(|e| &e.rewards)),
        );
        let steps: Vec<u8> = self
            .episodes
            .iter()
            .flat_map(|e| (e.steps() as i64).to_le_bytes())
            .collect();
        let total: usize = self.episodes.iter().map(Episode::steps).sum();
        let e = self.episodes.len();
        let k = self.meta.reward_inputs;
        let inputs: Vec<u8> = self
            .episodes
            .iter()
            .flat_map(|e| e.reward_inputs.iter().flat_map(|x| x.to_le_bytes()))
            .collect();
        if inputs.len() != total * k * 8 {
            return Err(err(format!(
                "meta.json says {k} reward inputs per step, the episodes hold {} values for {total} steps",
                inputs.len() / 8
            )));
        }
        fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>, String> {
            TensorView::new(dtype, shape, data).map_err(|e| e.to_string())
        }
        let view = |dtype, shape, data| view(dtype, shape, data).map_err(err);
        let mut tensors = vec![
            ("actions", view(Dtype::F32, vec![total, a], &actions)?),
            ("episode_steps", view(Dtype::I64, vec![e], &steps)?),
            ("obs", view(Dtype::F32, vec![total + e, d], &obs)?),
            ("rewards", view(Dtype::F32, vec![total], &rewards)?),
        ];
        if k > 0 {
            tensors.push(("reward_inputs", view(Dtype::F64, vec![total, k], &inputs)?));
        }
        let bytes = safetensors::serialize(tensors, None).map_err(|e| err(e.to_string()))?;
        write_file(&dir.join(TENSORS), &bytes)?;
        let meta = serde_json::to_vec_pretty(&self.meta).expect("metadata serialises");
        write_file(&dir.join(META), &meta)
    }

    /// Reads a directory written by [`Dataset::save`], checking every shape against the metadata.
    pub fn load(dir: &Path) -> Result<Self, DataError> {
        let meta_path = dir.join(META);
        let file_err = |path: &Path, reason: String| DataError::File {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(&meta_path).map_err(|e| {
            file_err(
                &meta_path,
                format!("cannot read ({e}); record trajectories with `bsp env record --out DIR`"),
            )
        })?;
        let meta: DatasetMeta = serde_json::from_str(&text)
            .map_err(|e| file_err(&meta_path, format!("corrupt metadata: {e}")))?;
        if meta.format != FORMAT {
            return Err(file_err(
                &meta_path,
                format!("format {} is not the supported {FORMAT}", meta.format),
            ));
        }
        let path = dir.join(TENSORS);
        let bytes =
            std::fs::read(&path).map_err(|e| file_err(&path, format!("cannot read: {e}")))?;
        let bad = |reason: String| file_err(&path, reason);
        let st = SafeTensors::deserialize(&bytes).map_err(|e| {
            bad(format!(
                "not a complete safetensors file ({e}); was it cut off? record it again"
            ))
        })?;
        let get = |name: &str, dtype: Dtype, shape: Vec<usize>| -> Result<Vec<u8>, DataError> {
            let t = st
                .tensor(name)
                .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
            if t.dtype() != dtype || t.shape() != shape.as_slice() {
                return Err(bad(format!(
                    "tensor `{name}` is {:?} {:?}, but meta.json implies {dtype:?} {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data().to_vec())
        };
        let e = meta.episodes.len();
        let total: usize = meta.episodes.iter().map(|m| m.steps).sum();
        let floats = |b: Vec<u8>| {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect::<Vec<f32>>()
        };
        let steps: Vec<usize> = get("episode_steps", Dtype::I64, vec![e])?
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as usize)
            .collect();
        if steps.iter().zip(&meta.episodes).any(|(s, m)| *s != m.steps) {
            return Err(bad("episode lengths disagree with meta.json".into()));
        }
        let (d, a) = (meta.obs_dim, meta.act_dim);
        let obs = floats(get("obs", Dtype::F32, vec![total + e, d])?);
        let actions = floats(get("actions", Dtype::F32, vec![total, a])?);
        let rewards = floats(get("rewards", Dtype::F32, vec![total])?);
        let k = meta.reward_inputs;
        let inputs: Vec<f64> = if k > 0 {
            get("reward_inputs", Dtype::F64, vec![total, k])?
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect()
        } else {
            Vec::new()
        };
        let (mut o, mut t) = (0, 0);
        let mut episodes = Vec::with_capacity(e);
        for m in &meta.episodes {
            let task: TaskId = m
                .task
                .parse()
                .map_err(|err: bsp_env::EnvError| file_err(&meta_path, err.to_string()))?;
            episodes.push(Episode {
                task,
                obs_dim: d,
                act_dim: a,
                obs: obs[o * d..(o + m.steps + 1) * d].to_vec(),
                actions: actions[t * a..(t + m.steps) * a].to_vec(),
                rewards: rewards[t..t + m.steps].to_vec(),
                end: m.end,
                reward_inputs: inputs[t * k..(t + m.steps) * k].to_vec(),
            });
            o += m.steps + 1;
            t += m.steps;
        }
        Ok(Self { meta, episodes })
    }
}

impl DatasetMeta {
    pub fn new(task: &str, policy: &str, seed: u64, spec: &bsp_env::EnvSpec) -> Self {
        Self {
            format: FORMAT,
            task: task.into(),
            policy: policy.into(),
            seed,
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            obs_parts: spec
                .obs_parts
                .iter()
                .map(|&(n, k)| (n.to_string(), k))
                .collect(),
            episodes: Vec::new(),
            reward_inputs: 0,
        }
    }
}

/// Records `steps` control steps of the uniform random policy (actions in the bounds, clipped to [-1, 1]) on
/// `task` (a task, or a body to cycle its tasks per episode) as a dataset; the last episode is cut short if it
/// does not fit. The env's stream is `("record-env", 0)` and the policy's `("record-policy", 0)` of `seed`;
/// `progress` is told the steps recorded after each episode.
pub fn record_random(
    task: &str,
    steps: usize,
    seed: u64,
    mut progress: impl FnMut(usize),
) -> Result<Dataset, DataError> {
    use bsp_core::{RandomState, derive_seed};
    use bsp_env::wrappers::EnvConfig;
    use bsp_env::{Env, load_model, model_dir};
    if steps == 0 {
        return Err(DataError::Config("--steps must be at least 1".into()));
    }
    let cfg = EnvConfig {
        task: task.to_string(),
        ..Default::default()
    };
    let (body, _) = cfg.tasks()?;
    let mut env = cfg.build(
        load_model(body, &model_dir())?,
        derive_seed(seed, "record-env", 0),
    )?;
    let mut policy = RandomState::new(derive_seed(seed, "record-policy", 0));
    let spec = env.spec().clone();
    let meta = DatasetMeta::new(task, "random", seed, &spec);
    let mut episodes = Vec::new();
    let mut action = vec![0.0; spec.act_dim];
    let mut done_steps = 0;
    while done_steps < steps {
        let r = env.reset(None)?;
        let mut ep = Episode::new(r.info.task, &r.obs, spec.act_dim);
        while done_steps < steps {
            for (a, (lo, hi)) in action
                .iter_mut()
                .zip(spec.action_low.iter().zip(&spec.action_high))
            {
                *a = policy.uniform(lo.max(-1.0), hi.min(1.0));
            }
            let t = env.step(&action)?;
            ep.push(&action, t.reward, &t.obs);
            ep.push_reward_inputs(&t.reward_inputs);
            done_steps += 1;
            if t.done() {
                ep.end = t.info.end;
                break;
            }
        }
        progress(done_steps);
        episodes.push(ep);
    }
    Ok(Dataset::of(meta, episodes))
}
