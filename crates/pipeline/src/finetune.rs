//! Stage 2 (spec 3.3): a DPT backbone put into PPO's actor and fine-tuned on a task of the body it was pretrained
//! on. This is the only place that reads a pretraining run's `dpt/` directory: it loads the backbone and the
//! observation normaliser it was trained with and hands them to the agent ([`bsp_agents::pretrained::Pretrained`]);
//! the action head and the critic start fresh. `finetune.init = "random"` is the control arm: the same actor with
//! a backbone from the run's own seed stream.
use crate::error::PipelineError;
use bsp_agents::RunConfig;
use bsp_agents::eval::EvalResult;
use bsp_agents::pretrained::Pretrained;
use bsp_agents::run::{Event, RunOptions};
use bsp_agents::sac::SacRunConfig;
use bsp_core::ObsNormalizer;
use burn::tensor::Device;
use std::path::Path;

/// The configuration `bsp finetune` runs: `config`'s text (or the task's preset) with the task, the init (a
/// pretraining run directory or `random`) and `sets` applied.
pub fn config(
    task: &str,
    init: &str,
    config: Option<&Path>,
    sets: &[String],
) -> Result<RunConfig, PipelineError> {
    let (text, all) = config_parts(task, init, config, "finetune", sets)?;
    Ok(RunConfig::parse(&text, &all)?)
}

/// [`config`] for `bsp finetune --algo sac` (the preset `configs/finetune/sac/<task>.toml`).
pub fn sac_config(
    task: &str,
    init: &str,
    config: Option<&Path>,
    sets: &[String],
) -> Result<SacRunConfig, PipelineError> {
    let (text, all) = config_parts(task, init, config, "finetune/sac", sets)?;
    Ok(SacRunConfig::parse(&text, &all)?)
}

/// [`config`] for `bsp finetune --algo ddpg` (the preset `configs/finetune/ddpg/<task>.toml`).
pub fn ddpg_config(
    task: &str,
    init: &str,
    config: Option<&Path>,
    sets: &[String],
) -> Result<SacRunConfig, PipelineError> {
    let (text, all) = config_parts(task, init, config, "finetune/ddpg", sets)?;
    Ok(SacRunConfig::parse(&text, &all)?)
}

/// Refuses an `--init` that is neither `random` nor a pretraining run directory. [`config`] and [`sac_config`] do
/// not look at the disk (a configuration can be built for a run whose pretraining has yet to run); `bsp finetune`
/// calls this before it trains.
pub fn check_init(init: &str) -> Result<(), PipelineError> {
    if init != "random" && !Path::new(init).join("dpt").join("model.json").exists() {
        return Err(PipelineError::RunDir(format!(
            "--init {init}: not a pretraining run directory (no dpt/model.json); run `bsp pretrain` first or pass \
             random"
        )));
    }
    Ok(())
}

/// The base text and the overrides of a fine-tuning configuration.
fn config_parts(
    task: &str,
    init: &str,
    config: Option<&Path>,
    kind: &str,
    sets: &[String],
) -> Result<(String, Vec<String>), PipelineError> {
    if config.is_none() {
        // An unknown task is named as such, with the list of tasks.
        task.parse::<bsp_env::TaskId>()?;
    }
    let text = crate::config_text(config, bsp_agents::presets::preset(kind, task), || {
        format!(
            "no fine-tuning preset for task {task:?} with this algorithm (presets: {}); pass --config FILE",
            crate::tasks_with(|t| bsp_agents::presets::preset(kind, t))
        )
    })?;
    refuse_flag_keys(sets, &[("env.task", "--task"), ("finetune.init", "--init")])?;
    let mut all = vec![
        format!("env.task={task:?}"),
        format!("finetune.init={init:?}"),
    ];
    all.extend(sets.iter().cloned());
    Ok((text, all))
}

/// Refuses a `--set` of a key that a flag of the command sets (it would silently override the flag).
pub fn refuse_flag_keys(sets: &[String], keys: &[(&str, &str)]) -> Result<(), PipelineError> {
    for set in sets {
        let key = set.split_once('=').map_or(set.as_str(), |(k, _)| k).trim();
        if let Some((k, flag)) = keys.iter().find(|(k, _)| *k == key) {
            return Err(PipelineError::Config(format!(
                "--set {set}: {k} is what {flag} sets; give it with {flag} instead"
            )));
        }
    }
    Ok(())
}

/// The backbone and normaliser of the pretraining run `run` (its `dpt/`), on `device`.
pub fn load_pretrained(run: &Path, device: &Device) -> Result<Pretrained, PipelineError> {
    let dir = run.join("dpt");
    let (dpt, config) = bsp_nn::checkpoint::load(&dir, device)?;
    let normalizer = ObsNormalizer::load(&dir.join("normalizer.json"), config.obs_dim)?;
    Ok(Pretrained {
        backbone: dpt.backbone,
        config,
        normalizer,
        source: dir.display().to_string(),
    })
}

/// The backbone `cfg.finetune.init` names (None for a random init or plain training).
pub fn pretrained_for(
    cfg: &RunConfig,
    device: &Device,
) -> Result<Option<Pretrained>, PipelineError> {
    pretrained_of(&cfg.finetune, device)
}

/// The backbone a `[finetune]` section names (None for a random init or plain training).
pub fn pretrained_of(
    f: &bsp_agents::config::FinetuneConfig,
    device: &Device,
) -> Result<Option<Pretrained>, PipelineError> {
    f.pretrained()
        .map(|run| load_pretrained(Path::new(run), device))
        .transpose()
}

/// Trains or fine-tunes `cfg` into the run directory `out` (`bsp_agents::run::train` with the backbone handed in;
/// `opts` says whether to resume and how often to checkpoint).
pub fn train(
    cfg: RunConfig,
    out: &Path,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, PipelineError> {
    let pretrained = pretrained_for(&cfg, &Device::flex().autodiff())?;
    let normalizer = start_normalizer(&cfg.finetune)?;
    Ok(bsp_agents::run::train_from(
        cfg, out, pretrained, normalizer, opts, on_event,
    )?)
}

/// The normaliser `finetune.normalizer` names when it names a pretraining run (its `dpt/normalizer.json`).
pub fn start_normalizer(
    f: &bsp_agents::config::FinetuneConfig,
) -> Result<Option<ObsNormalizer>, PipelineError> {
    match f.normalizer.as_deref() {
        None | Some("fresh") => Ok(None),
        Some(run) => {
            let dir = Path::new(run).join("dpt");
            let model = dir.join("model.json");
            if !model.exists() {
                return Err(PipelineError::RunDir(format!(
                    "finetune.normalizer = {run:?}: not a pretraining run directory (no dpt/model.json); give a \
                     `bsp pretrain` run, or \"fresh\""
                )));
            }
            let (cfg, _, _) = bsp_nn::checkpoint::read_bytes(&dir)?;
            Ok(Some(ObsNormalizer::load(
                &dir.join("normalizer.json"),
                cfg.obs_dim,
            )?))
        }
    }
}

/// [`train`] for a SAC run: the backbone `cfg.finetune.init` names is handed to the frozen DPT actor.
pub fn train_sac(
    cfg: SacRunConfig,
    out: &Path,
    opts: &RunOptions,
    on_event: impl FnMut(Event),
) -> Result<EvalResult, PipelineError> {
    let pretrained = pretrained_of(&cfg.finetune, &Device::flex())?;
    let normalizer = start_normalizer(&cfg.finetune)?;
    let prefill = cfg
        .finetune
        .replay_run()?
        .map(|run| stage1_transitions(Path::new(run)))
        .transpose()?;
    Ok(bsp_agents::run::train_sac(
        cfg, out, pretrained, normalizer, prefill, opts, on_event,
    )?)
}

/// The transitions a pretraining run's explorer collected: the trajectory buffer of its newest checkpoint (the
/// final round's for a finished run), with the reward inputs that relabel them (`finetune.replay_init`).
pub fn stage1_transitions(run: &Path) -> Result<bsp_data::Dataset, PipelineError> {
    let ckpts = run.join("checkpoints");
    let latest = std::fs::read_to_string(ckpts.join("latest")).map_err(|e| {
        PipelineError::RunDir(format!(
            "finetune.replay_init = {:?}: no checkpoints/latest ({e}); name a `bsp pretrain` run directory",
            run.display()
        ))
    })?;
    if !run.join("buffer.json").exists() {
        return Err(PipelineError::RunDir(format!(
            "finetune.replay_init = {:?}: the pretraining run has not finished (no buffer.json); finish it with \
             `bsp pretrain --resume {}`",
            run.display(),
            run.display()
        )));
    }
    let data = bsp_data::Dataset::load(&ckpts.join(latest.trim()).join("buffer"))?;
    if data.meta.reward_inputs == 0 {
        return Err(PipelineError::RunDir(format!(
            "finetune.replay_init = {:?}: its buffer was written without reward inputs (a pretraining run from \
             before they were kept); run the pretraining again with this version of bsp",
            run.display()
        )));
    }
    Ok(data)
}

/// A digest (SHA-256, hex) of what a fine-tuning run loads from the pretraining run `run` (the results' backbones.csv): its DPT's configuration
/// (`dpt/model.json`), every tensor of `dpt/model.safetensors` (name, dtype, shape and bytes, in name order) and
/// the normaliser (`dpt/normalizer.json`). The safetensors header itself is not hashed: burn writes its
/// `__metadata__` entries in hash-map order, so two identical backbones can differ in those bytes.
pub fn backbone_digest(run: &Path) -> Result<String, PipelineError> {
    use sha2::{Digest, Sha256};
    let dir = run.join("dpt");
    let read = |name: &str| {
        std::fs::read(dir.join(name)).map_err(|e| PipelineError::file(&dir.join(name), e))
    };
    let mut h = Sha256::new();
    let part = |h: &mut Sha256, bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    part(&mut h, &read("model.json")?);
    let st = read("model.safetensors")?;
    let file = dir.join("model.safetensors");
    let tensors = safetensors::SafeTensors::deserialize(&st).map_err(|e| {
        PipelineError::RunDir(format!(
            "{}: not a complete safetensors file ({e})",
            file.display()
        ))
    })?;
    let mut named = tensors.tensors();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in named {
        part(&mut h, name.as_bytes());
        part(&mut h, format!("{:?}", t.dtype()).as_bytes());
        part(&mut h, format!("{:?}", t.shape()).as_bytes());
        part(&mut h, t.data());
    }
    part(&mut h, &read("normalizer.json")?);
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A pretraining run's `dpt/` with two tensors written in the header order `order` and metadata `meta`.
    fn fake_run(root: &Path, order: [&str; 2], meta: &str, data: [u8; 8], norm: &str) -> PathBuf {
        let dpt = root.join("dpt");
        std::fs::create_dir_all(&dpt).unwrap();
        std::fs::write(dpt.join("model.json"), "{\"d_model\":2}").unwrap();
        std::fs::write(dpt.join("normalizer.json"), norm).unwrap();
        let entry = |name: &str| {
            let off = if name == "a" { "[0,4]" } else { "[4,8]" };
            format!("\"{name}\":{{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":{off}}}")
        };
        let header = format!(
            "{{\"__metadata__\":{meta},{},{}}}",
            entry(order[0]),
            entry(order[1])
        );
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend(header.as_bytes());
        bytes.extend(data);
        std::fs::write(dpt.join("model.safetensors"), bytes).unwrap();
        root.to_path_buf()
    }

    #[test]
    fn a_backbone_digest_ignores_the_header_order_and_sees_every_tensor_byte_and_the_normaliser() {
        let tmp = std::env::temp_dir().join(format!("bsp-digest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let data = [1, 2, 3, 4, 5, 6, 7, 8];
        let (m1, m2) = (
            "{\"format\":\"safetensors\",\"producer\":\"burn\"}",
            "{\"producer\":\"burn\",\"format\":\"safetensors\"}",
        );
        let d = |name: &str, order, meta, data, norm| {
            backbone_digest(&fake_run(&tmp.join(name), order, meta, data, norm)).unwrap()
        };
        let base = d("base", ["a", "b"], m1, data, "{\"count\":3}");
        assert_eq!(base.len(), 64);
        // burn's metadata in another order, tensors listed in another order: the same backbone.
        assert_eq!(d("reordered", ["b", "a"], m2, data, "{\"count\":3}"), base);
        // One byte of the second tensor, or the normaliser: another backbone.
        let mut other = data;
        other[7] ^= 1;
        assert_ne!(d("byte", ["a", "b"], m1, other, "{\"count\":3}"), base);
        assert_ne!(d("norm", ["a", "b"], m1, data, "{\"count\":4}"), base);
        // A truncated file is an error that names it, not a digest.
        let bad = fake_run(&tmp.join("bad"), ["a", "b"], m1, data, "{}");
        let f = bad.join("dpt/model.safetensors");
        let bytes = std::fs::read(&f).unwrap();
        std::fs::write(&f, &bytes[..bytes.len() - 3]).unwrap();
        let err = backbone_digest(&bad).unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
