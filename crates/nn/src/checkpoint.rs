//! DPT checkpoints: weights as safetensors (`model.safetensors`, tensor names are the module paths such as
//! `backbone.state_embed.weight`, loadable from Python with the `safetensors` package) and the model configuration
//! beside them (`model.json`). Loading rebuilds the model from the configuration and refuses weights whose names or
//! shapes do not match it.
use crate::dpt::{Dpt, DptConfig};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use std::path::{Path, PathBuf};

pub const WEIGHTS: &str = "model.safetensors";
pub const CONFIG: &str = "model.json";

#[derive(Debug, thiserror::Error)]
#[error("checkpoint {path}: {reason}")]
pub struct CheckpointError {
    pub path: PathBuf,
    pub reason: String,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    bsp_core::write_atomic(path, bytes).map_err(|e| CheckpointError {
        path: path.to_path_buf(),
        reason: format!("cannot write: {e}"),
    })
}

/// Writes `dir/model.safetensors` and `dir/model.json`, each atomically, creating `dir`.
pub fn save(model: &Dpt, cfg: &DptConfig, dir: &Path) -> Result<(), CheckpointError> {
    save_bytes(&module_bytes(model, dir)?, cfg, dir)
}

/// A module's weights as safetensors bytes (`at` names the destination in errors).
pub fn module_bytes<M: burn::module::Module>(
    model: &M,
    at: &Path,
) -> Result<Vec<u8>, CheckpointError> {
    let err = |reason: String| CheckpointError {
        path: at.to_path_buf(),
        reason,
    };
    let mut store = SafetensorsStore::from_bytes(None);
    model
        .save_into(&mut store)
        .map_err(|e| err(e.to_string()))?;
    canonical_header(&store.get_bytes().map_err(|e| err(e.to_string()))?).map_err(err)
}

/// `bytes` (a safetensors file) with its JSON header written in sorted key order, nested objects included, padded
/// with spaces to a multiple of 8 bytes; the tensor data unchanged. burn's store writes `__metadata__` from a hash
/// map, whose order changes from process to process, so the same weights gave different file bytes; with this the
/// same seed and configuration give the same checkpoint bits.
pub fn canonical_header(bytes: &[u8]) -> Result<Vec<u8>, String> {
    fn sorted(v: serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(m) => {
                let b: std::collections::BTreeMap<String, serde_json::Value> =
                    m.into_iter().map(|(k, v)| (k, sorted(v))).collect();
                serde_json::to_value(b).expect("a JSON object")
            }
            other => other,
        }
    }
    let bad = || "not a safetensors file (header)".to_string();
    let n = u64::from_le_bytes(
        bytes
            .get(..8)
            .ok_or_else(bad)?
            .try_into()
            .map_err(|_| bad())?,
    ) as usize;
    let header: serde_json::Value =
        serde_json::from_slice(bytes.get(8..8 + n).ok_or_else(bad)?).map_err(|_| bad())?;
    let mut text = serde_json::to_vec(&sorted(header)).expect("JSON serialises");
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text);
    out.extend(&bytes[8 + n..]);
    Ok(out)
}

/// Writes safetensors `weights` (either engine's) and the config as a checkpoint in `dir`.
pub fn save_bytes(weights: &[u8], cfg: &DptConfig, dir: &Path) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(|e| CheckpointError {
        path: dir.to_path_buf(),
        reason: format!("cannot create the directory: {e}"),
    })?;
    write_file(&dir.join(WEIGHTS), weights)?;
    write_file(
        &dir.join(CONFIG),
        &serde_json::to_vec_pretty(cfg).expect("config serialises"),
    )
}

/// A checkpoint's validated config, its weight bytes and their path.
pub fn read_bytes(dir: &Path) -> Result<(DptConfig, Vec<u8>, PathBuf), CheckpointError> {
    let cfg_path = dir.join(CONFIG);
    let err = |path: &Path, reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(&cfg_path)
        .map_err(|e| err(&cfg_path, format!("cannot read the model config: {e}")))?;
    let cfg: DptConfig = serde_json::from_str(&text)
        .map_err(|e| err(&cfg_path, format!("corrupt model config: {e}")))?;
    cfg.validate().map_err(|e| err(&cfg_path, e.to_string()))?;
    let path = dir.join(WEIGHTS);
    let bytes =
        std::fs::read(&path).map_err(|e| err(&path, format!("cannot read the weights: {e}")))?;
    check_finite(&bytes, &path)?;
    Ok((cfg, bytes, path))
}

/// Reads a checkpoint written by [`save`] onto `device`.
pub fn load(dir: &Path, device: &Device) -> Result<(Dpt, DptConfig), CheckpointError> {
    let (cfg, bytes, path) = read_bytes(dir)?;
    let cfg_path = dir.join(CONFIG);
    let err = |path: &Path, reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let mut model = cfg
        .init(0, device)
        .map_err(|e| err(&cfg_path, e.to_string()))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(true)
        .allow_partial(false);
    let result = model.load_from(&mut store).map_err(|e| {
        err(
            &path,
            format!(
                "weights do not fit the model config in {CONFIG} (or the file is cut off): {e}"
            ),
        )
    })?;
    if !result.unused.is_empty() {
        return Err(err(
            &path,
            format!(
                "tensors the model config has no place for: {:?}",
                result.unused
            ),
        ));
    }
    Ok((model, cfg))
}

/// Refuses safetensors `bytes` (of `path`) holding a NaN or an infinity in any float tensor, naming the tensor: a
/// checkpoint of a diverged run would otherwise surface much later as a physics error.
pub fn check_finite(bytes: &[u8], path: &Path) -> Result<(), CheckpointError> {
    use safetensors::tensor::{Dtype, SafeTensors};
    let err = |reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let st = SafeTensors::deserialize(bytes).map_err(|e| {
        err(format!(
            "not a complete safetensors file ({e}); was it cut off?"
        ))
    })?;
    for (name, t) in st.tensors() {
        let bad = match t.dtype() {
            Dtype::F32 => t
                .data()
                .chunks_exact(4)
                .position(|c| !f32::from_le_bytes(c.try_into().unwrap()).is_finite()),
            Dtype::F64 => t
                .data()
                .chunks_exact(8)
                .position(|c| !f64::from_le_bytes(c.try_into().unwrap()).is_finite()),
            _ => None,
        };
        if let Some(i) = bad {
            return Err(err(format!(
                "tensor `{name}` holds a NaN or infinity (element {i}): these weights are from a diverged run; \
                 use an earlier checkpoint"
            )));
        }
    }
    Ok(())
}

/// A module's weights as safetensors (module-path names), atomically.
pub fn save_module<M: burn::module::Module>(model: &M, path: &Path) -> Result<(), CheckpointError> {
    write_file(path, &module_bytes(model, path)?)
}

/// Loads weights written by [`save_module`] into `model` (same architecture; every tensor must fit, and be finite).
pub fn load_module<M: burn::module::Module>(
    mut model: M,
    path: &Path,
) -> Result<M, CheckpointError> {
    let err = |reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read the weights: {e}")))?;
    check_finite(&bytes, path)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(true)
        .allow_partial(false);
    model.load_from(&mut store).map_err(|e| {
        err(format!(
            "weights do not fit the configuration (or the file is cut off): {e}"
        ))
    })?;
    Ok(model)
}

/// Named f32 tensors (`(name, shape, values)`) as one safetensors file, atomically: the host engines' blocks, a
/// replay buffer.
pub fn save_f32(
    path: &Path,
    tensors: &[(String, Vec<usize>, &[f32])],
) -> Result<(), CheckpointError> {
    use safetensors::tensor::{Dtype, TensorView};
    let err = |reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::with_capacity(tensors.len());
    for ((name, shape, v), b) in tensors.iter().zip(&bytes) {
        if shape.iter().product::<usize>() != v.len() {
            return Err(err(format!(
                "tensor {name}: shape {shape:?} does not hold {} values",
                v.len()
            )));
        }
        views.push((
            name.clone(),
            TensorView::new(Dtype::F32, shape.clone(), b).map_err(|e| err(e.to_string()))?,
        ));
    }
    let out = safetensors::serialize(views, None).map_err(|e| err(e.to_string()))?;
    write_file(path, &out)
}

/// Reads a file of [`save_f32`]: every named tensor, which must be present with the shape `expect` gives it (each
/// `(name, shape)`); a missing, misshapen, non-f32 or non-finite tensor is refused by name. Tensors not asked for
/// are refused too (a file of another configuration).
pub fn load_f32(
    path: &Path,
    expect: &[(String, Vec<usize>)],
    finite: bool,
) -> Result<Vec<Vec<f32>>, CheckpointError> {
    use safetensors::tensor::{Dtype, SafeTensors};
    let err = |reason: String| CheckpointError {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
    if finite {
        check_finite(&bytes, path)?;
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        err(format!(
            "not a complete safetensors file ({e}); was it cut off?"
        ))
    })?;
    let names: std::collections::BTreeSet<&str> = expect.iter().map(|(n, _)| n.as_str()).collect();
    if let Some(extra) = st.names().into_iter().find(|n| !names.contains(*n)) {
        return Err(err(format!(
            "tensor {extra} is not part of this configuration's state (a checkpoint of another configuration?)"
        )));
    }
    expect
        .iter()
        .map(|(name, shape)| {
            let t = st
                .tensor(name)
                .map_err(|_| err(format!("tensor {name} is missing")))?;
            if t.dtype() != Dtype::F32 || t.shape() != shape.as_slice() {
                return Err(err(format!(
                    "tensor {name} is {:?} {:?}, the configuration needs F32 {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect())
        })
        .collect()
}
