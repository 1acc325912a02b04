//! Adam with a global gradient-norm clip, computed on the host: PyTorch's `clip_grad_norm_` followed by
//! `torch.optim.Adam` (what SB3's PPO does), in one pass over the parameters (burn's built-in clipping is per
//! tensor, not global). Measured on PPO's walker updates it costs about what burn's Adam plus a tensor-side global
//! clip did (the update time is in the forward and backward passes, not here).
use crate::error::NnError;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use std::collections::HashMap;

/// One parameter's Adam state.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamMoments {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub steps: u64,
}

pub struct BurnAdam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay (torch's AdamW: `w -= lr * weight_decay * w` before the Adam step); 0 = Adam.
    pub weight_decay: f64,
    /// Per parameter: (first moment, second moment, steps taken).
    state: HashMap<ParamId, (Vec<f32>, Vec<f32>, u64)>,
    /// Learning-rate multipliers of some parameters (1 for the others).
    pub lr_scale: HashMap<ParamId, f64>,
}

/// Every float parameter of `m` in module order, with its rank.
pub fn param_ids<M: Module>(m: &M) -> Vec<(ParamId, usize)> {
    let mut ids = Ids(Vec::new());
    m.visit(&mut ids);
    ids.0
}

/// Drops the gradients of `params` (from [`param_ids`]) so they get no step and no say in the clip norm.
pub fn drop_grads(grads: &mut GradientsParams, params: &[(ParamId, usize)]) {
    for &(id, rank) in params {
        match rank {
            1 => drop(grads.remove::<1>(id)),
            2 => drop(grads.remove::<2>(id)),
            3 => drop(grads.remove::<3>(id)),
            r => panic!("parameters of rank {r} are not supported"),
        }
    }
}

struct Ids(Vec<(ParamId, usize)>);

impl ModuleVisitor for Ids {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((param.id, D));
    }
}

fn take<const D: usize>(grads: &mut GradientsParams, id: ParamId) -> Option<Vec<f32>> {
    grads.remove::<D>(id).map(|g| {
        g.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 gradient")
    })
}

struct Apply<'a> {
    opt: &'a mut BurnAdam,
    grads: HashMap<ParamId, Vec<f32>>,
    lr: f64,
    scale: f64,
}

impl ModuleMapper for Apply<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(g) = self.grads.remove(&id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let shape = tensor.shape();
        let device = tensor.device();
        let mut w = tensor
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 parameter");
        self.opt.update(id, &mut w, &g, self.lr, self.scale);
        let t = Tensor::<D>::from_data(TensorData::new(w, shape), &device).require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

impl BurnAdam {
    /// One Adam step of parameter `id` (weights `w`, gradient `g` before the clip's `scale`).
    fn update(&mut self, id: ParamId, w: &mut [f32], g: &[f32], lr: f64, scale: f64) {
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let n = w.len();
        let lr = lr * self.lr_scale.get(&id).copied().unwrap_or(1.0);
        if self.weight_decay != 0.0 {
            let keep = (1.0 - lr * self.weight_decay) as f32;
            w.iter_mut().for_each(|x| *x *= keep);
        }
        let (m, v, t) = self
            .state
            .entry(id)
            .or_insert_with(|| (vec![0.0; n], vec![0.0; n], 0));
        *t += 1;
        let bc1 = 1.0 - b1.powi(*t as i32);
        let bc2_sqrt = (1.0 - b2.powi(*t as i32)).sqrt();
        let step = (lr / bc1) as f32;
        let (b1, b2, eps, bc2_sqrt, scale) = (
            b1 as f32,
            b2 as f32,
            eps as f32,
            bc2_sqrt as f32,
            scale as f32,
        );
        assert!(g.len() == n && m.len() == n && v.len() == n, "Adam: shapes");
        // Zipped iterators (no bounds checks), so the loop vectorises; the same operations in the same order.
        for (((w, &g), m), v) in w.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let gi = g * scale;
            *m = b1 * *m + (1.0 - b1) * gi;
            *v = b2 * *v + (1.0 - b2) * gi * gi;
            *w -= step * *m / (v.sqrt() / bc2_sqrt + eps);
        }
    }

    /// [`BurnAdam::step`] on host copies of the parameters (the host engine): `grads[i]` belongs to `params[i]`,
    /// the clip norm is summed in that order. Returns the norm before clipping.
    pub fn step_host(
        &mut self,
        lr: f64,
        params: Vec<(ParamId, &mut [f32])>,
        grads: &[Vec<f32>],
        max_norm: Option<f64>,
    ) -> f64 {
        assert_eq!(params.len(), grads.len(), "one gradient per parameter");
        let (norm, scale) = clip(grads.iter().map(|g| g.as_slice()), max_norm);
        for ((id, w), g) in params.into_iter().zip(grads) {
            assert_eq!(w.len(), g.len(), "gradient shape");
            self.update(id, w, g, lr, scale);
        }
        norm
    }
}

/// The global L2 norm of gradients (summed in f64 in the order given) and the factor the clip at `max_norm`
/// scales them by (1 when unclipped).
pub(crate) fn clip<'a>(
    grads: impl Iterator<Item = &'a [f32]>,
    max_norm: Option<f64>,
) -> (f64, f64) {
    let norm = grads
        .flat_map(|g| g.iter())
        .map(|&x| (x as f64) * (x as f64))
        .sum::<f64>()
        .sqrt();
    let scale = match max_norm {
        Some(c) if norm > c => c / (norm + 1e-6),
        _ => 1.0,
    };
    (norm, scale)
}

impl BurnAdam {
    pub fn new(eps: f64) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            weight_decay: 0.0,
            state: HashMap::new(),
            lr_scale: HashMap::new(),
        }
    }

    /// AdamW: Adam with decoupled weight decay.
    pub fn with_weight_decay(mut self, weight_decay: f64) -> Self {
        self.weight_decay = weight_decay;
        self
    }

    /// The moments of `model`'s parameters in the module's parameter order (None for one not yet stepped), for
    /// a checkpoint: parameter ids are not stable across processes, the order is.
    pub fn export<M: Module>(&self, model: &M) -> Vec<Option<AdamMoments>> {
        let mut ids = Ids(Vec::new());
        model.visit(&mut ids);
        ids.0
            .iter()
            .map(|(id, _)| {
                self.state.get(id).map(|(m, v, t)| AdamMoments {
                    m: m.clone(),
                    v: v.clone(),
                    steps: *t,
                })
            })
            .collect()
    }

    /// Restores moments written by [`BurnAdam::export`] onto `model`'s parameters (same architecture).
    pub fn import<M: Module>(
        &mut self,
        model: &M,
        moments: Vec<Option<AdamMoments>>,
    ) -> Result<(), NnError> {
        let mut ids = Ids(Vec::new());
        model.visit(&mut ids);
        if ids.0.len() != moments.len() {
            return Err(NnError::Mismatch(format!(
                "optimiser state holds {} parameters, the model has {}",
                moments.len(),
                ids.0.len()
            )));
        }
        self.state.clear();
        for ((id, _), m) in ids.0.into_iter().zip(moments) {
            if let Some(m) = m {
                self.state.insert(id, (m.m, m.v, m.steps));
            }
        }
        Ok(())
    }

    /// Clips all of `grads` together to global L2 norm `max_norm` (None: no clip), applies one Adam step with
    /// learning rate `lr`, and returns the updated module and the norm before clipping.
    pub fn step<M: Module>(
        &mut self,
        lr: f64,
        model: M,
        mut grads: GradientsParams,
        max_norm: Option<f64>,
    ) -> (M, f64) {
        let mut ids = Ids(Vec::new());
        model.visit(&mut ids);
        // Summed in the module's parameter order (not a HashMap's, which is randomised per process).
        let mut ordered = Vec::new();
        for (id, rank) in ids.0 {
            let g = match rank {
                1 => take::<1>(&mut grads, id),
                2 => take::<2>(&mut grads, id),
                3 => take::<3>(&mut grads, id),
                r => panic!("BurnAdam: parameters of rank {r} are not supported"),
            };
            if let Some(g) = g {
                ordered.push((id, g));
            }
        }
        let (norm, scale) = clip(ordered.iter().map(|(_, g)| g.as_slice()), max_norm);
        let mut apply = Apply {
            opt: self,
            grads: ordered.into_iter().collect(),
            lr,
            scale,
        };
        (model.map(&mut apply), norm)
    }
}

/// Writes optimiser moments (from [`BurnAdam::export`]) to `path` as safetensors, atomically: `m.{i}` and `v.{i}`
/// f32 for parameter i, `steps` i64 `[n]` (0: not yet stepped).
pub fn save_moments(
    path: &std::path::Path,
    moments: &[Option<AdamMoments>],
) -> Result<(), NnError> {
    let file = |reason: String| NnError::File {
        path: path.to_path_buf(),
        reason,
    };
    use safetensors::tensor::{Dtype, TensorView};
    let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let steps: Vec<u8> = moments
        .iter()
        .flat_map(|m| (m.as_ref().map_or(0, |m| m.steps) as i64).to_le_bytes())
        .collect();
    let data: Vec<(String, Vec<u8>, usize)> = moments
        .iter()
        .enumerate()
        .filter_map(|(i, m)| m.as_ref().map(|m| (i, m)))
        .flat_map(|(i, m)| {
            [
                (format!("m.{i}"), bytes(&m.m), m.m.len()),
                (format!("v.{i}"), bytes(&m.v), m.v.len()),
            ]
        })
        .collect();
    let mut views = vec![(
        "steps".to_string(),
        TensorView::new(Dtype::I64, vec![moments.len()], &steps)
            .map_err(|e| file(e.to_string()))?,
    )];
    for (name, b, n) in &data {
        views.push((
            name.clone(),
            TensorView::new(Dtype::F32, vec![*n], b).map_err(|e| file(e.to_string()))?,
        ));
    }
    let out = safetensors::serialize(views, None).map_err(|e| file(e.to_string()))?;
    bsp_core::write_atomic(path, &out).map_err(|e| file(e.to_string()))
}

/// Reads moments written by [`save_moments`].
pub fn load_moments(path: &std::path::Path) -> Result<Vec<Option<AdamMoments>>, NnError> {
    use safetensors::tensor::SafeTensors;
    let err = |reason: String| NnError::File {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        err(format!(
            "not a complete optimiser state ({e}); was it cut off?"
        ))
    })?;
    let steps: Vec<i64> = st
        .tensor("steps")
        .map_err(|e| err(e.to_string()))?
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let floats = |name: String| -> Result<Vec<f32>, NnError> {
        Ok(st
            .tensor(&name)
            .map_err(|e| err(format!("tensor `{name}`: {e}")))?
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    };
    steps
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            if s <= 0 {
                return Ok(None);
            }
            Ok(Some(AdamMoments {
                m: floats(format!("m.{i}"))?,
                v: floats(format!("v.{i}"))?,
                steps: s as u64,
            }))
        })
        .collect()
}
