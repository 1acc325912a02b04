//! Adam(W) over a host engine's parameter block, with the global gradient-norm clip of
//! [`crate::optim::BurnAdam`] (the same operations in the same order on each value; one step count for the block,
//! since every tensor is stepped together). The moments export per tensor, in the layout's order, in
//! [`crate::optim::AdamMoments`] form, so the checkpoints of stage 1 store either engine's optimiser the same way.
use super::kernels::simd_fn;
use crate::optim::AdamMoments;

simd_fn! {
    /// The element loop of [`BlockAdam::step`] (`k = [clip scale, beta1, beta2, lr / bias correction 1,
    /// sqrt(bias correction 2), eps]`).
    fn adam_update(w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: [f32; 6]) {
        let [scale, b1, b2, step, bc2_sqrt, eps] = k;
        for (((w, &g), m), v) in w.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let gi = g * scale;
            *m = b1 * *m + (1.0 - b1) * gi;
            *v = b2 * *v + (1.0 - b2) * gi * gi;
            *w -= step * *m / (v.sqrt() / bc2_sqrt + eps);
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct BlockAdam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay (`w -= lr * weight_decay * w` before the step); 0 = Adam.
    pub weight_decay: f64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub steps: u64,
}

impl BlockAdam {
    pub fn new(size: usize, eps: f64, weight_decay: f64) -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            weight_decay,
            m: vec![0.0; size],
            v: vec![0.0; size],
            steps: 0,
        }
    }

    /// One step on `w` with gradient `g`, clipped to global L2 norm `max_norm` (summed in f64 in block order) when
    /// given. Returns the norm before clipping.
    pub fn step(&mut self, w: &mut [f32], g: &[f32], lr: f64, max_norm: Option<f64>) -> f64 {
        assert!(
            w.len() == g.len() && self.m.len() == w.len(),
            "Adam: shapes"
        );
        let (norm, scale) = crate::optim::clip(std::iter::once(g), max_norm);
        if self.weight_decay != 0.0 {
            let keep = (1.0 - lr * self.weight_decay) as f32;
            w.iter_mut().for_each(|x| *x *= keep);
        }
        self.steps += 1;
        let t = self.steps as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step = (lr / bc1) as f32;
        let (b1, b2, eps, bc2_sqrt, scale) = (
            self.beta1 as f32,
            self.beta2 as f32,
            self.eps as f32,
            bc2_sqrt as f32,
            scale as f32,
        );
        adam_update(
            w,
            g,
            &mut self.m,
            &mut self.v,
            [scale, b1, b2, step, bc2_sqrt, eps],
        );
        norm
    }

    /// The moments per tensor (`ranges`: each tensor's offset and length in block order); None before a step.
    pub fn export(&self, ranges: &[(usize, usize)]) -> Vec<Option<AdamMoments>> {
        ranges
            .iter()
            .map(|&(o, n)| {
                (self.steps > 0).then(|| AdamMoments {
                    m: self.m[o..o + n].to_vec(),
                    v: self.v[o..o + n].to_vec(),
                    steps: self.steps,
                })
            })
            .collect()
    }

    /// Restores moments written by [`BlockAdam::export`] (or [`crate::optim::BurnAdam::export`] of the same model).
    pub fn import(
        &mut self,
        ranges: &[(usize, usize)],
        moments: Vec<Option<AdamMoments>>,
    ) -> Result<(), crate::NnError> {
        if ranges.len() != moments.len() {
            return Err(crate::NnError::Mismatch(format!(
                "optimiser state holds {} parameters, the model has {}",
                moments.len(),
                ranges.len()
            )));
        }
        let mut steps = None;
        for (&(o, n), m) in ranges.iter().zip(moments) {
            let Some(m) = m else { continue };
            if m.m.len() != n || m.v.len() != n || steps.is_some_and(|s| s != m.steps) {
                return Err(crate::NnError::Mismatch(
                    "optimiser state does not fit the model (shapes or step counts differ)".into(),
                ));
            }
            self.m[o..o + n].copy_from_slice(&m.m);
            self.v[o..o + n].copy_from_slice(&m.v);
            steps = Some(m.steps);
        }
        self.steps = steps.unwrap_or(0);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::BurnAdam;
    use burn::module::ParamId;

    /// Three AdamW steps with a clip: bit-identical to `BurnAdam::step_host` on the same values, and the moments
    /// survive an export and import.
    #[test]
    fn block_adam_is_host_adam_on_one_block() {
        let mut rng = bsp_core::RandomState::new(9);
        let mut draw =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect() };
        let (mut a, mut b) = (draw(37), Vec::new());
        b.clone_from(&a);
        let mut block = BlockAdam::new(37, 1e-8, 1e-2);
        let mut host = BurnAdam::new(1e-8).with_weight_decay(1e-2);
        let id = ParamId::new();
        for _ in 0..3 {
            let g = draw(37);
            let na = block.step(&mut a, &g, 1e-2, Some(0.5));
            let nb = host.step_host(1e-2, vec![(id, b.as_mut_slice())], &[g], Some(0.5));
            assert_eq!(na, nb);
            assert_eq!(a, b);
        }
        let ranges = [(0, 30), (30, 7)];
        let mut again = BlockAdam::new(37, 1e-8, 1e-2);
        again.import(&ranges, block.export(&ranges)).unwrap();
        assert_eq!(again, block);
        assert!(again.import(&[(0, 37)], block.export(&ranges)).is_err());
    }
}
