//! DPT checkpoints: round trip, clear errors, and a load from Python.
use bsp_nn::checkpoint::{load, save};
use bsp_nn::objective::bool_tensor;
use bsp_nn::{DptConfig, DptInput};
use burn::tensor::{Device, Tensor, TensorData};
use std::path::PathBuf;

fn input(device: &Device) -> DptInput {
    let mut r = bsp_core::RandomState::new(3);
    let mut v = |n: usize| {
        (0..n)
            .map(|_| r.uniform(-1.0, 1.0) as f32)
            .collect::<Vec<f32>>()
    };
    DptInput {
        states: Tensor::from_data(TensorData::new(v(2 * 3 * 5), [2, 3, 5]), device),
        actions: Tensor::from_data(TensorData::new(v(2 * 3 * 2), [2, 3, 2]), device),
        pad: bool_tensor(vec![true, false, false, false, false, false], 2, 3, device),
        mask: None,
        query_next: true,
    }
}

fn dir(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("bsp-ckpt-{name}-{}", std::process::id()))
}

fn outputs(model: &bsp_nn::Dpt, device: &Device) -> Vec<f32> {
    model
        .backbone
        .forward(&input(device))
        .into_data()
        .try_into_vec::<f32>()
        .unwrap()
}

#[test]
fn round_trip_gives_bit_identical_outputs() {
    let device = Device::flex();
    let cfg = DptConfig {
        d_model: 32,
        ..DptConfig::new(5, 2)
    };
    let model = cfg.init(11, &device).unwrap();
    let d = dir("roundtrip");
    save(&model, &cfg, &d).unwrap();
    let (loaded, loaded_cfg) = load(&d, &device).unwrap();
    assert_eq!(loaded_cfg, cfg);
    assert_eq!(outputs(&loaded, &device), outputs(&model, &device));
    // A fresh init with another seed differs, so the equality above is the weights', not the init's.
    assert_ne!(
        outputs(&cfg.init(12, &device).unwrap(), &device),
        outputs(&model, &device)
    );
}

/// The same weights give the same file bytes (burn's header metadata comes from a hash map; the header is written
/// in sorted order), and the file loads back.
#[test]
fn the_same_weights_give_the_same_checkpoint_bytes() {
    let device = Device::flex();
    let cfg = DptConfig {
        d_model: 32,
        ..DptConfig::new(5, 2)
    };
    let model = cfg.init(11, &device).unwrap();
    let d = dir("bytes");
    let files: Vec<Vec<u8>> = (0..4)
        .map(|i| {
            let at = d.join(i.to_string());
            save(&cfg.init(11, &device).unwrap(), &cfg, &at).unwrap();
            std::fs::read(at.join("model.safetensors")).unwrap()
        })
        .collect();
    assert!(files.iter().all(|f| *f == files[0]));
    let n = u64::from_le_bytes(files[0][..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0);
    let header = std::str::from_utf8(&files[0][8..8 + n]).unwrap();
    let keys: Vec<&str> = header
        .match_indices("\":{")
        .map(|(i, _)| {
            let start = header[..i].rfind('"').unwrap() + 1;
            &header[start..i]
        })
        .collect();
    let mut sorted = keys.clone();
    sorted.sort();
    assert_eq!(keys, sorted, "{header}");
    let (loaded, _) = load(&d.join("0"), &device).unwrap();
    assert_eq!(outputs(&loaded, &device), outputs(&model, &device));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn wrong_shape_cut_off_file_and_missing_checkpoint_are_clear_errors() {
    let device = Device::flex();
    let cfg = DptConfig {
        d_model: 32,
        ..DptConfig::new(5, 2)
    };
    let d = dir("errors");
    save(&cfg.init(1, &device).unwrap(), &cfg, &d).unwrap();
    let weights = std::fs::read(d.join("model.safetensors")).unwrap();

    let wrong = DptConfig {
        obs_dim: 6,
        ..cfg.clone()
    };
    std::fs::write(d.join("model.json"), serde_json::to_vec(&wrong).unwrap()).unwrap();
    let e = load(&d, &device).err().unwrap().to_string();
    assert!(e.to_string().contains("do not fit the model config"), "{e}");

    std::fs::write(d.join("model.json"), serde_json::to_vec(&cfg).unwrap()).unwrap();
    std::fs::write(d.join("model.safetensors"), &weights[..weights.len() / 2]).unwrap();
    let e = load(&d, &device).err().unwrap().to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("cut off"),
        "{e}"
    );

    let e = load(&dir("nowhere"), &device).err().unwrap().to_string();
    assert!(
        e.to_string().contains("cannot read the model config"),
        "{e}"
    );
}

#[test]
fn weights_load_in_python_with_stable_names() {
    let device = Device::flex();
    let cfg = DptConfig::new(24, 6);
    let d = dir("python");
    save(&cfg.init(2, &device).unwrap(), &cfg, &d).unwrap();
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.cache/venv/bin/python");
    let script = "import sys; from safetensors.numpy import load_file; t = load_file(sys.argv[1]); \
                  print(t['backbone.state_embed.weight'].shape, t['recon.state.weight'].shape, \
                  t['action_head.out.weight'].shape, sum(v.size for v in t.values()))";
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .arg(d.join("model.safetensors"))
        .output()
        .unwrap();
    let (text, err) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        out.status.success() && text.starts_with("(24, 64) (64, 24) (256, 6)"),
        "{text}{err}"
    );
}
