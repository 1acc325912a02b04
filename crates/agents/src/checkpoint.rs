//! Networks whose parameters are one flat block with named tensors at offsets (SAC's and TD-MPC2's
//! [`crate::host_mlp::Net`]): their named views, and `model.safetensors` written from and read
//! back into a list of them; the other files of a step checkpoint the agents share: their optimisers' moments
//! (`optim.safetensors`) and their state (JSON).
use crate::error::AgentError;
use bsp_nn::host::adam::BlockAdam;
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

flat_net!(crate::host_mlp::Net);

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

/// Every parameter of `nets` finite (the divergence guard after an iteration), else an error naming the first
/// tensor and element that is not.
pub(crate) fn check_finite(
    nets: &[(String, &dyn FlatNet)],
    gradient_steps: usize,
) -> Result<(), AgentError> {
    for (name, shape, v) in named_tensors(nets) {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "parameter: tensor `{name}` {shape:?} element {i} is non-finite after gradient step {gradient_steps}"
            )));
        }
    }
    Ok(())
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

/// The Adam moments of `opts` as `<name>.m` and `<name>.v` into `dir/optim.safetensors`.
pub(crate) fn save_moments(dir: &Path, opts: &[(String, &BlockAdam)]) -> Result<(), AgentError> {
    let mut moments: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
    for (name, o) in opts {
        moments.push((format!("{name}.m"), vec![o.m.len()], &o.m));
        moments.push((format!("{name}.v"), vec![o.v.len()], &o.v));
    }
    bsp_nn::checkpoint::save_f32(&dir.join("optim.safetensors"), &moments)
        .map_err(bsp_nn::NnError::from)?;
    Ok(())
}

/// Reads what [`save_moments`] wrote back into `opts` (every tensor there with its shape), each optimiser's step
/// count from `steps`, one per optimiser (another count is an error about the state file `state`).
pub(crate) fn load_moments(
    dir: &Path,
    opts: Vec<(String, &mut BlockAdam)>,
    steps: &[u64],
    state: &Path,
) -> Result<(), AgentError> {
    let expect: Vec<(String, Vec<usize>)> = opts
        .iter()
        .flat_map(|(n, o)| {
            [
                (format!("{n}.m"), vec![o.m.len()]),
                (format!("{n}.v"), vec![o.v.len()]),
            ]
        })
        .collect();
    let m = bsp_nn::checkpoint::load_f32(&dir.join("optim.safetensors"), &expect, true)
        .map_err(bsp_nn::NnError::from)?;
    if steps.len() != opts.len() {
        return Err(AgentError::file(
            state,
            "the optimiser count does not match the model size",
        ));
    }
    let mut it = m.into_iter();
    for ((_, o), &s) in opts.into_iter().zip(steps) {
        o.m = it.next().expect("m");
        o.v = it.next().expect("v");
        o.steps = s;
    }
    Ok(())
}

/// `v` as JSON into `path`, atomically.
pub(crate) fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), AgentError> {
    bsp_core::write_atomic(path, &serde_json::to_vec(v).expect("serialises"))
        .map_err(|e| AgentError::file(path, e))
}

/// A checkpoint's JSON file read back (unreadable or corrupt: an error naming it and the way out).
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, AgentError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| AgentError::file(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| {
        AgentError::file(
            path,
            format!(
                "corrupt checkpoint file ({e}); resume from the other kept checkpoint by removing this one"
            ),
        )
    })
}
