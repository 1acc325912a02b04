//! Networks whose parameters are one flat block with named tensors at offsets (SAC's [`crate::qnet::Net`] and
//! TD-MPC2's [`crate::tdmpc2::net::TdNet`]): their named views, and `model.safetensors` written from and read
//! back into a list of them.
use crate::error::AgentError;
use std::path::Path;

/// A network whose parameters are one flat block.
pub(crate) trait FlatNet {
    fn params(&self) -> &[f32];
    fn params_mut(&mut self) -> &mut [f32];
    /// Named tensors in block order: `(name, shape, offset)`.
    fn tensors(&self) -> Vec<(String, Vec<usize>, usize)>;
}

/// `FlatNet` for a network type with a `params: Vec<f32>` field and an inherent `tensors()`.
macro_rules! flat_net {
    ($($t:ty),*) => {$(
        impl FlatNet for $t {
            fn params(&self) -> &[f32] {
                &self.params
            }
            fn params_mut(&mut self) -> &mut [f32] {
                &mut self.params
            }
            fn tensors(&self) -> Vec<(String, Vec<usize>, usize)> {
                <$t>::tensors(self)
            }
        }
    )*};
}

flat_net!(crate::qnet::Net, crate::tdmpc2::net::TdNet);

/// Every tensor of `nets` as `<net>.<tensor>`, in order: what a checkpoint holds.
pub(crate) fn named_tensors<'a>(
    nets: &[(String, &'a dyn FlatNet)],
) -> Vec<(String, Vec<usize>, &'a [f32])> {
    let mut t = Vec::new();
    for (name, net) in nets {
        let params = net.params();
        for (n, shape, off) in net.tensors() {
            let len: usize = shape.iter().product();
            t.push((format!("{name}.{n}"), shape, &params[off..off + len]));
        }
    }
    t
}

/// Writes `nets` to the safetensors file `path`.
pub(crate) fn save(path: &Path, nets: &[(String, &dyn FlatNet)]) -> Result<(), AgentError> {
    bsp_nn::checkpoint::save_f32(path, &named_tensors(nets)).map_err(bsp_nn::NnError::from)?;
    Ok(())
}

/// Reads the safetensors file `path` into `nets`: every tensor of theirs must be there with its shape (a missing,
/// extra or misshapen one is an error naming it).
pub(crate) fn load(path: &Path, nets: Vec<(String, &mut dyn FlatNet)>) -> Result<(), AgentError> {
    let mut expect: Vec<(String, Vec<usize>)> = Vec::new();
    for (name, net) in &nets {
        expect.extend(
            net.tensors()
                .into_iter()
                .map(|(n, s, _)| (format!("{name}.{n}"), s)),
        );
    }
    let values =
        bsp_nn::checkpoint::load_f32(path, &expect, true).map_err(bsp_nn::NnError::from)?;
    let mut it = values.into_iter();
    for (_, net) in nets {
        for (_, shape, off) in net.tensors() {
            let len: usize = shape.iter().product();
            net.params_mut()[off..off + len]
                .copy_from_slice(&it.next().expect("one value per tensor"));
        }
    }
    Ok(())
}
