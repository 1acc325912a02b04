//! The parameter block to and from safetensors bytes, burn modules and checkpoint directories.
use super::*;

impl HostDpt {
    /// Reads the block's tensors from safetensors `bytes` (burn's names and shapes, f32). With `require_all`, a
    /// tensor of the layout the file lacks is an error; without, it keeps its value (an actor's file has no
    /// `recon.*`). A tensor the layout has no place for is an error either way.
    pub fn load_tensors(&mut self, bytes: &[u8], require_all: bool) -> Result<(), NnError> {
        use safetensors::tensor::{Dtype, SafeTensors};
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| NnError::Mismatch(format!("not a safetensors file: {e}")))?;
        for name in st.names() {
            if !self.layout.tensors.iter().any(|(n, _, _)| n == name) {
                return Err(NnError::Mismatch(format!(
                    "tensor {name} has no place in the DPT of this config"
                )));
            }
        }
        for (name, shape, off) in &self.layout.tensors {
            let t = match st.tensor(name) {
                Ok(t) => t,
                Err(_) if !require_all => continue,
                Err(_) => return Err(NnError::Mismatch(format!("tensor {name} is missing"))),
            };
            if t.dtype() != Dtype::F32 || t.shape() != shape.as_slice() {
                return Err(NnError::Mismatch(format!(
                    "tensor {name} is {:?} {:?}, the config needs F32 {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            let n: usize = shape.iter().product();
            for (dst, src) in self.params[*off..off + n]
                .iter_mut()
                .zip(t.data().chunks_exact(4))
            {
                *dst = f32::from_le_bytes(src.try_into().expect("4 bytes"));
            }
        }
        Ok(())
    }

    /// The block as safetensors bytes under burn's names.
    pub fn to_safetensors(&self) -> Vec<u8> {
        use safetensors::tensor::{Dtype, TensorView};
        let data: Vec<(&String, &Vec<usize>, Vec<u8>)> = self
            .layout
            .tensors
            .iter()
            .map(|(name, shape, off)| {
                let n: usize = shape.iter().product();
                (
                    name,
                    shape,
                    self.params[*off..off + n]
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect(),
                )
            })
            .collect();
        let views = data.iter().map(|(name, shape, bytes)| {
            (
                (*name).clone(),
                TensorView::new(Dtype::F32, (*shape).clone(), bytes).expect("shape matches data"),
            )
        });
        safetensors::serialize(views, None).expect("serialise host DPT")
    }

    /// The host copy of a burn module holding (some of) the DPT's tensors under their names: the [`crate::Dpt`],
    /// or an actor's backbone and action head (`require_all = false`).
    pub fn from_burn<M: burn::module::Module>(
        model: &M,
        cfg: &DptConfig,
        require_all: bool,
    ) -> Result<Self, NnError> {
        let mut host = Self::new(cfg)?;
        host.load_burn(model, require_all)?;
        Ok(host)
    }

    /// Takes the weights of a burn module holding (some of) these tensors (as [`HostDpt::from_burn`], in place).
    pub fn load_burn<M: burn::module::Module>(
        &mut self,
        model: &M,
        require_all: bool,
    ) -> Result<(), NnError> {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut store = SafetensorsStore::from_bytes(None);
        model
            .save_into(&mut store)
            .map_err(|e| NnError::Mismatch(e.to_string()))?;
        let bytes = store
            .get_bytes()
            .map_err(|e| NnError::Mismatch(e.to_string()))?;
        self.load_tensors(&bytes, require_all)
    }

    /// Writes the block into a burn module with (some of) these tensor names, returning it.
    pub fn into_burn<M: burn::module::Module>(&self, mut model: M) -> Result<M, NnError> {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let mut store =
            SafetensorsStore::from_bytes(Some(self.to_safetensors())).allow_partial(true);
        let result = model
            .load_from(&mut store)
            .map_err(|e| NnError::Mismatch(e.to_string()))?;
        if !result.missing.is_empty() {
            return Err(NnError::Mismatch(format!(
                "the host DPT has no tensors for {:?}",
                result.missing
            )));
        }
        Ok(model)
    }
}

impl HostDpt {
    /// Writes a checkpoint [`crate::checkpoint::load`] reads (`model.safetensors` under burn's names and
    /// `model.json`, each atomically).
    pub fn save(&self, dir: &std::path::Path) -> Result<(), crate::checkpoint::CheckpointError> {
        crate::checkpoint::save_bytes(&self.to_safetensors(), &self.cfg, dir)
    }

    /// Reads a checkpoint written by either engine.
    pub fn load(dir: &std::path::Path) -> Result<Self, crate::checkpoint::CheckpointError> {
        let (cfg, bytes, path) = crate::checkpoint::read_bytes(dir)?;
        let checkpoint_error = |e: NnError| crate::checkpoint::CheckpointError {
            path: path.clone(),
            reason: e.to_string(),
        };
        let mut host = Self::new(&cfg).map_err(checkpoint_error)?;
        host.load_tensors(&bytes, true)
            .map_err(|e| crate::checkpoint::CheckpointError {
                path,
                reason: format!(
                    "weights do not fit the model config in {} (or the file is cut off): {e}",
                    crate::checkpoint::CONFIG
                ),
            })?;
        Ok(host)
    }
}
