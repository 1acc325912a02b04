//! Adam with a global gradient-norm clip, computed on the host: PyTorch's `clip_grad_norm_` followed by
//! `torch.optim.Adam` (what SB3's PPO does), in one pass over the parameters (burn's built-in clipping is per
//! tensor, not global). Measured on PPO's walker updates it costs about what burn's Adam plus a tensor-side global
//! clip did (the update time is in the forward and backward passes, not here).
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use std::collections::HashMap;

pub struct HostAdam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Per parameter: (first moment, second moment, steps taken).
    state: HashMap<ParamId, (Vec<f32>, Vec<f32>, u64)>,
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
    opt: &'a mut HostAdam,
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
        let (b1, b2, eps) = (self.opt.beta1, self.opt.beta2, self.opt.eps);
        let n = w.len();
        let (m, v, t) = self
            .opt
            .state
            .entry(id)
            .or_insert_with(|| (vec![0.0; n], vec![0.0; n], 0));
        *t += 1;
        let bc1 = 1.0 - b1.powi(*t as i32);
        let bc2_sqrt = (1.0 - b2.powi(*t as i32)).sqrt();
        let step = (self.lr / bc1) as f32;
        let (b1, b2, eps, bc2_sqrt, scale) = (
            b1 as f32,
            b2 as f32,
            eps as f32,
            bc2_sqrt as f32,
            self.scale as f32,
        );
        for i in 0..n {
            let gi = g[i] * scale;
            m[i] = b1 * m[i] + (1.0 - b1) * gi;
            v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
            w[i] -= step * m[i] / (v[i].sqrt() / bc2_sqrt + eps);
        }
        let t = Tensor::<D>::from_data(TensorData::new(w, shape), &device).require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

impl HostAdam {
    pub fn new(eps: f64) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            state: HashMap::new(),
        }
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
                r => panic!("HostAdam: parameters of rank {r} are not supported"),
            };
            if let Some(g) = g {
                ordered.push((id, g));
            }
        }
        let norm = ordered
            .iter()
            .flat_map(|(_, g)| g.iter())
            .map(|&x| (x as f64) * (x as f64))
            .sum::<f64>()
            .sqrt();
        let scale = match max_norm {
            Some(c) if norm > c => c / (norm + 1e-6),
            _ => 1.0,
        };
        let mut apply = Apply {
            opt: self,
            grads: ordered.into_iter().collect(),
            lr,
            scale,
        };
        (model.map(&mut apply), norm)
    }
}
