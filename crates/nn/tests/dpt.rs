//! The DPT's contracts (issue 3): SimNorm, padding and masking semantics, gradients, and that it can learn.
use bsp_nn::objective::bool_tensor;
use bsp_nn::simnorm::simnorm;
use bsp_nn::{
    Dpt, DptConfig, DptInput, MaskConfig, Pooling, masked_reconstruction_loss, next_state_error,
    sample_token_mask,
};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};

const DS: usize = 5;
const DA: usize = 2;

fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut r = bsp_core::RandomState::new(seed);
    (0..n).map(|_| r.uniform(-1.0, 1.0) as f32).collect()
}

fn small() -> DptConfig {
    DptConfig {
        d_model: 32,
        heads: 4,
        layers: 2,
        action_hidden: 32,
        ..DptConfig::new(DS, DA)
    }
}

/// `b` windows of `l` steps; window i has `valid[i]` real steps (left-padded).
fn input(b: usize, l: usize, valid: &[usize], seed: u32, device: &Device) -> DptInput {
    let pad: Vec<bool> = (0..b)
        .flat_map(|i| (0..l).map(move |k| k < l - valid[i]))
        .collect();
    DptInput {
        states: Tensor::from_data(
            TensorData::new(values(b * l * DS, seed), [b, l, DS]),
            device,
        ),
        actions: Tensor::from_data(
            TensorData::new(values(b * l * DA, seed + 1), [b, l, DA]),
            device,
        ),
        pad: bool_tensor(pad, b, l, device),
        mask: None,
        query_next: false,
    }
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn simnorm_groups_are_positive_and_sum_to_one() {
    let device = Device::flex();
    let x = Tensor::<3>::from_data(
        TensorData::new(
            values(2 * 3 * 16, 9)
                .iter()
                .map(|v| v * 20.0)
                .collect::<Vec<_>>(),
            [2, 3, 16],
        ),
        &device,
    );
    let y = to_vec(simnorm(x, 8));
    for group in y.chunks(8) {
        assert!(group.iter().all(|&v| v > 0.0));
        assert!((group.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{group:?}");
    }
    // And the model's outputs are SimNorm'd.
    let model = small().init(0, &device).unwrap();
    let h = to_vec(model.backbone.forward(&input(2, 4, &[4, 4], 1, &device)));
    for group in h.chunks(8) {
        assert!((group.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn padded_tokens_never_influence_valid_outputs() {
    let device = Device::flex();
    let model = small().init(1, &device).unwrap();
    let (b, l) = (2, 6);
    let valid = [3, 6];
    let a = input(b, l, &valid, 2, &device);
    // Same windows, different content at every padded step.
    let mut states = to_vec(a.states.clone());
    for k in 0..l - valid[0] {
        for j in 0..DS {
            states[k * DS + j] = 100.0 + (k * DS + j) as f32;
        }
    }
    let b_in = DptInput {
        states: Tensor::from_data(TensorData::new(states, [b, l, DS]), &device),
        ..a.clone()
    };
    for query in [false, true] {
        let ha = to_vec(model.backbone.forward(&DptInput {
            query_next: query,
            ..a.clone()
        }));
        let hb = to_vec(model.backbone.forward(&DptInput {
            query_next: query,
            ..b_in.clone()
        }));
        let t = 2 * l + query as usize;
        let d = 32;
        for (i, &v) in valid.iter().enumerate() {
            let first_valid = 2 * (l - v);
            for tok in first_valid..t {
                let at = (i * t + tok) * d;
                for k in 0..d {
                    assert!(
                        (ha[at + k] - hb[at + k]).abs() < 1e-6,
                        "window {i} token {tok}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_masked_tokens_true_value_does_not_change_its_prediction() {
    let device = Device::flex();
    let model = small().init(2, &device).unwrap();
    let (b, l) = (1, 4);
    let mut mask = vec![false; 2 * l];
    mask[4] = true; // s_3
    let a = DptInput {
        mask: Some(bool_tensor(mask, b, 2 * l, &device)),
        ..input(b, l, &[4], 3, &device)
    };
    let mut states = to_vec(a.states.clone());
    for j in 0..DS {
        states[2 * DS + j] += 7.0;
    }
    let changed = DptInput {
        states: Tensor::from_data(TensorData::new(states, [b, l, DS]), &device),
        ..a.clone()
    };
    let (pa, _) = model.recon.forward(model.backbone.forward(&a));
    let (pb, _) = model.recon.forward(model.backbone.forward(&changed));
    let (pa, pb) = (to_vec(pa), to_vec(pb));
    assert_eq!(pa, pb, "the masked state's value reached the outputs");
    // Changing an unmasked state (s_1) does change the prediction of the masked one.
    let mut states = to_vec(a.states.clone());
    states[0] += 7.0;
    let unmasked = DptInput {
        states: Tensor::from_data(TensorData::new(states, [b, l, DS]), &device),
        ..a.clone()
    };
    let (pc, _) = model.recon.forward(model.backbone.forward(&unmasked));
    assert_ne!(&pa[2 * DS..3 * DS], &to_vec(pc)[2 * DS..3 * DS]);
}

struct ZeroGrads<'a> {
    grads: &'a GradientsParams,
    zero: Vec<String>,
    seen: usize,
}

impl ModuleVisitor for ZeroGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.seen += 1;
        let g = self.grads.get::<D>(param.id).map(|g| to_vec(g.abs().sum()));
        if g.is_none_or(|v| v[0] == 0.0) {
            self.zero
                .push(format!("{:?} {:?}", param.id, param.val().dims()));
        }
    }
}

fn training_loss(
    model: &Dpt,
    x: &DptInput,
    next: Tensor<2>,
    target_action: Tensor<2>,
) -> Tensor<1> {
    let recon = masked_reconstruction_loss(model, x, &MaskConfig::default());
    let next_err = next_state_error(model, x, next).mean();
    let h = model.backbone.forward(x);
    let [b, t, _] = h.dims();
    let pad = bsp_nn::objective::bool_tensor(vec![false; b * t], b, t, &x.states.device());
    let act = model.action_head.forward(h, pad, Pooling::Mean);
    recon + next_err + (act - target_action).powi_scalar(2).mean()
}

#[test]
fn every_parameter_gets_a_gradient() {
    let device = Device::flex().autodiff();
    let model = small().init(3, &device).unwrap();
    let (b, l) = (4, 5);
    let valid = [5, 3, 5, 1];
    let mut r = bsp_core::RandomState::new(4);
    let mask = sample_token_mask(&valid, l, 0.3, || r.random_sample());
    let x = DptInput {
        mask: Some(bool_tensor(mask, b, 2 * l, &device)),
        ..input(b, l, &valid, 5, &device)
    };
    let next = Tensor::from_data(TensorData::new(values(b * DS, 6), [b, DS]), &device);
    let target = Tensor::from_data(TensorData::new(values(b * DA, 7), [b, DA]), &device);
    let loss = training_loss(&model, &x, next, target);
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let mut v = ZeroGrads {
        grads: &grads,
        zero: Vec::new(),
        seen: 0,
    };
    model.visit(&mut v);
    assert!(v.seen > 20, "visited {} parameters", v.seen);
    assert!(
        v.zero.is_empty(),
        "parameters without gradient: {:?}",
        v.zero
    );
}

#[test]
fn overfits_a_batch_of_32_windows() {
    let device = Device::flex().autodiff();
    let mut model = small().init(5, &device).unwrap();
    let (b, l) = (32, 8);
    let valid: Vec<usize> = (0..b).map(|i| 1 + i % l).collect();
    let mut r = bsp_core::RandomState::new(8);
    let mask = sample_token_mask(&valid, l, 0.3, || r.random_sample());
    let x = DptInput {
        mask: Some(bool_tensor(mask, b, 2 * l, &device)),
        ..input(b, l, &valid, 9, &device)
    };
    let mut optim = AdamWConfig::new()
        .with_epsilon(1e-8)
        .with_weight_decay(0.0)
        .init();
    let cfg = MaskConfig::default();
    let first = to_vec(masked_reconstruction_loss(&model, &x, &cfg))[0];
    let mut last = first;
    for _ in 0..400 {
        let loss = masked_reconstruction_loss(&model, &x, &cfg);
        last = to_vec(loss.clone())[0];
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(3e-3, model, grads);
    }
    assert!(last < 0.02 * first && last < 0.01, "loss {first} -> {last}");
}
