//! The DPT's host engine against the burn model (issue 14): every loss term and every parameter's gradient equal
//! burn autodiff's (1e-4 of each tensor's scale) on windows with padding and masked tokens, both poolings, SimNorm on
//! and off, one and two threads; checkpoints cross engines; the same input twice gives the same bits.
use bsp_nn::host::dpt::{HostDpt, LossWeights, Windows, Workspace};
use bsp_nn::{
    Dpt, DptConfig, MaskConfig, Pooling, WindowBatch, masked_reconstruction_loss,
    next_state_prediction, sample_token_mask, training_loss,
};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};

const DS: usize = 5;
const DA: usize = 3;

fn values(n: usize, seed: u32) -> Vec<f32> {
    let mut r = bsp_core::RandomState::new(seed);
    (0..n).map(|_| r.uniform(-1.0, 1.0) as f32).collect()
}

fn config(simnorm: bool) -> DptConfig {
    config_with(simnorm, false)
}

fn config_with(simnorm: bool, residual: bool) -> DptConfig {
    DptConfig {
        next_state_residual: residual,
        d_model: 16,
        heads: 2,
        layers: 2,
        mlp_ratio: 2,
        action_hidden: 12,
        simnorm,
        simnorm_group: 4,
        ..DptConfig::new(DS, DA)
    }
}

/// Windows of 6 steps with 6, 3, 1, 6 and 4 real ones (left-padded).
fn batch(seed: u32) -> WindowBatch {
    let (l, valid) = (6, vec![6, 3, 1, 6, 4]);
    let b = valid.len();
    let pad: Vec<bool> = valid
        .iter()
        .flat_map(|&v| (0..l).map(move |k| k < l - v))
        .collect();
    let mut states = values(b * l * DS, seed);
    let mut actions = values(b * l * DA, seed + 1);
    // Padded steps hold zeros, as WindowBatch::gather leaves them.
    for (i, &p) in pad.iter().enumerate() {
        if p {
            states[i * DS..(i + 1) * DS].fill(0.0);
            actions[i * DA..(i + 1) * DA].fill(0.0);
        }
    }
    WindowBatch {
        batch: b,
        len: l,
        obs_dim: DS,
        act_dim: DA,
        states,
        actions,
        pad,
        next_states: values(b * DS, seed + 2),
        valid,
    }
}

fn mask_of(b: &WindowBatch, seed: u32) -> Vec<bool> {
    let mut r = bsp_core::RandomState::new(seed);
    sample_token_mask(&b.valid, b.len, 0.3, || r.random_sample())
}

fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

/// Every parameter's gradient in module order.
struct Grads<'a>(&'a burn::tensor::Gradients, Vec<Option<Vec<f32>>>);

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.1.push(param.val().grad(self.0).map(floats));
    }
}

fn module_grads<M: Module>(m: &M, grads: &burn::tensor::Gradients) -> Vec<Option<Vec<f32>>> {
    let mut v = Grads(grads, Vec::new());
    m.visit(&mut v);
    v.1
}

/// Each tensor of the host gradient within `tol` of burn's, relative to the larger of 1 and burn's largest entry
/// of that tensor (a tensor burn gives no gradient must be zero here).
fn assert_grads(host: &HostDpt, grad: &[f32], burn: &[Option<Vec<f32>>], tol: f32, what: &str) {
    assert_eq!(
        host.layout.tensors.len(),
        burn.len(),
        "{what}: one tensor per parameter, in module order"
    );
    for ((name, shape, off), want) in host.layout.tensors.iter().zip(burn) {
        let n: usize = shape.iter().product();
        let got = &grad[*off..off + n];
        let zeros = vec![0.0; n];
        let want = want.as_deref().unwrap_or(&zeros);
        assert_eq!(want.len(), n, "{what}: {name} shape");
        let scale = want.iter().fold(1e-3f32, |a, x| a.max(x.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * scale,
                "{what}: {name}[{i}] host {g} burn {w} (scale {scale})"
            );
        }
    }
}

fn close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1.0f32, |a, x| a.max(x.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * scale,
            "{what}[{i}]: host {g} burn {w}"
        );
    }
}

fn model(simnorm: bool, device: &Device) -> Dpt {
    config(simnorm).init(7, device).unwrap()
}

#[test]
fn training_loss_and_every_gradient_equal_burn_autodiff() {
    let device = Device::flex().autodiff();
    let mask_cfg = MaskConfig {
        state_weight: 1.0,
        action_weight: 0.5,
        ..MaskConfig::default()
    };
    // (SimNorm, residual next-state query, query on the masked windows)
    for (simnorm, residual, query_masked) in [
        (true, false, true),
        (false, false, true),
        (true, false, false),
        (true, true, false),
        (false, true, true),
    ] {
        let cfg = config_with(simnorm, residual);
        let m = cfg.init(7, &device).unwrap();
        let host = HostDpt::from_burn(&m, &cfg, true).unwrap();
        let b = batch(11);
        let mask = mask_of(&b, 3);
        let nsw = 10.0;
        let (total, recon) =
            training_loss(&m, &b, mask.clone(), &mask_cfg, nsw, query_masked, &device);
        let want_total = floats(total.clone())[0] as f64;
        let want_recon = floats(recon)[0] as f64;
        let burn_grads = module_grads(&m, &total.backward());
        for threads in [1, 2] {
            let mut ws = Workspace::new(threads);
            let w = LossWeights {
                state: mask_cfg.state_weight,
                action: mask_cfg.action_weight,
                next_state: nsw / DS as f64,
                query_masked,
            };
            let parts =
                host.training_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, w);
            let what = format!(
                "simnorm {simnorm}, residual {residual}, query masked {query_masked}, {threads} threads"
            );
            assert!(
                (parts.recon - want_recon).abs() < 1e-4 * want_recon.max(1.0),
                "{what}: recon {parts:?} vs {want_recon}"
            );
            let got_total = parts.recon + parts.next_state * nsw / DS as f64;
            assert!(
                (got_total - want_total).abs() < 1e-4 * want_total.max(1.0),
                "{what}: total {got_total} vs {want_total}"
            );
            assert_grads(&host, &ws.grad, &burn_grads, 1e-4, &what);
        }
    }
}

#[test]
fn inference_and_reconstruction_loss_equal_burn() {
    let device = Device::flex();
    let mask_cfg = MaskConfig::default();
    for (simnorm, residual) in [(true, false), (false, false), (true, true)] {
        let cfg = config_with(simnorm, residual);
        let m = cfg.init(7, &device).unwrap();
        let host = HostDpt::from_burn(&m, &cfg, true).unwrap();
        let b = batch(21);
        let mask = mask_of(&b, 4);
        for threads in [1, 2] {
            let mut ws = Workspace::new(threads);
            let want = floats(next_state_prediction(&m, &b.input(None, true, &device)));
            let got = host.next_state_prediction(&mut ws, &Windows::of(&b, None));
            close(&got, &want, 1e-5, "next-state prediction");
            let want = floats(masked_reconstruction_loss(
                &m,
                &b.input(Some(mask.clone()), false, &device),
                &mask_cfg,
            ));
            let got = host.recon_loss(&mut ws, &Windows::of(&b, Some(&mask)), 1.0, 1.0);
            assert!(
                (got - want[0] as f64).abs() < 1e-5,
                "recon loss {got} vs {want:?}"
            );
        }
    }
}

/// The actor's window masks each window's newest action (not yet chosen).
fn newest_action_masked(b: &WindowBatch) -> Vec<bool> {
    let l = b.len;
    (0..b.batch)
        .flat_map(|_| (0..2 * l).map(move |t| t == 2 * l - 1))
        .collect()
}

#[test]
fn action_head_outputs_and_gradients_equal_burn_autodiff_for_both_poolings() {
    let device = Device::flex().autodiff();
    for (simnorm, pooling) in [
        (true, Pooling::Last),
        (true, Pooling::Mean),
        (false, Pooling::Mean),
    ] {
        let cfg = config(simnorm);
        let m = model(simnorm, &device);
        let host = HostDpt::from_burn(&m, &cfg, true).unwrap();
        let b = batch(31);
        let mask = newest_action_masked(&b);
        let input = b.input(Some(mask.clone()), false, &device);
        let h = m.backbone.forward(&input);
        let (bb, l) = (b.batch, b.len);
        let pad =
            Tensor::stack::<3>(vec![input.pad.clone(), input.pad.clone()], 2).reshape([bb, 2 * l]);
        let mean = m.action_head.forward(h, pad, pooling);
        let dmean = values(bb * DA, 5);
        let loss = (mean.clone()
            * Tensor::<2>::from_data(TensorData::new(dmean.clone(), [bb, DA]), &device))
        .sum();
        let burn_grads = module_grads(&m, &loss.backward());
        for threads in [1, 2] {
            let what = format!("{pooling:?}, simnorm {simnorm}, {threads} threads");
            let mut ws = Workspace::new(threads);
            let got = host.actor_forward(&mut ws, &Windows::of(&b, Some(&mask)), pooling);
            close(&got, &floats(mean.clone()), 1e-5, &what);
            host.actor_backward(&mut ws, &dmean, pooling);
            assert_grads(&host, &ws.grad, &burn_grads, 1e-4, &what);
        }
    }
}

#[test]
fn checkpoints_cross_engines_with_the_same_outputs() {
    let device = Device::flex();
    let cfg = config(true);
    let m = model(true, &device);
    let dir = std::env::temp_dir().join(format!("bsp-host-dpt-ckpt-{}", std::process::id()));
    // burn writes, the host reads.
    bsp_nn::checkpoint::save(&m, &cfg, &dir).unwrap();
    let host = HostDpt::load(&dir).unwrap();
    let b = batch(41);
    let mut ws = Workspace::new(1);
    let want = floats(next_state_prediction(&m, &b.input(None, true, &device)));
    let from_burn = host.next_state_prediction(&mut ws, &Windows::of(&b, None));
    close(&from_burn, &want, 1e-5, "host from a burn checkpoint");
    // The host writes (after changing its weights), burn reads: burn's outputs are the host's.
    let mut changed = host.clone();
    changed
        .params
        .iter_mut()
        .enumerate()
        .for_each(|(i, p)| *p += 1e-3 * ((i % 7) as f32 - 3.0));
    changed.save(&dir).unwrap();
    let (loaded, loaded_cfg) = bsp_nn::checkpoint::load(&dir, &device).unwrap();
    assert_eq!(loaded_cfg, cfg);
    let want = changed.next_state_prediction(&mut ws, &Windows::of(&b, None));
    close(
        &floats(next_state_prediction(
            &loaded,
            &b.input(None, true, &device),
        )),
        &want,
        1e-5,
        "burn from a host checkpoint",
    );
    // And back: bit-identical weights.
    let again = HostDpt::from_burn(&loaded, &cfg, true).unwrap();
    assert_eq!(again.params, changed.params);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_same_input_twice_gives_the_same_bits() {
    let device = Device::flex();
    let cfg = config(true);
    let host = HostDpt::from_burn(&model(true, &device), &cfg, true).unwrap();
    let b = batch(51);
    let mask = mask_of(&b, 6);
    let w = LossWeights {
        state: 1.0,
        action: 1.0,
        next_state: 2.0,
        query_masked: false,
    };
    for threads in [1, 2] {
        let run = || {
            let mut ws = Workspace::new(threads);
            let parts =
                host.training_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, w);
            // A second call on the same workspace (buffers reused, stale values must not leak in).
            let again =
                host.training_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, w);
            assert_eq!(parts, again);
            (parts, ws.grad.clone())
        };
        let (a, b_) = (run(), run());
        assert_eq!(a.0, b_.0, "{threads} threads: losses");
        assert!(
            a.1.iter()
                .zip(&b_.1)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{threads} threads: gradients"
        );
    }
}

/// Issue 15: the next-state query is trained on the windows as it is used (the intrinsic reward and the probes run
/// it unmasked): the training loss's next-state part is exactly the mean error of the unmasked query, on both
/// engines, and on the masked windows (the old behaviour, `query_masked`) it is not.
#[test]
fn the_query_is_trained_on_windows_masked_as_at_use() {
    let device = Device::flex().autodiff();
    let mask_cfg = MaskConfig::default();
    let cfg = config_with(true, true);
    let m = cfg.init(7, &device).unwrap();
    let host = HostDpt::from_burn(&m, &cfg, true).unwrap();
    let b = batch(61);
    let mask = mask_of(&b, 5);
    let nsw = 10.0;
    // At use: the reward's window, no mask (bsp_nn::intrinsic, the probes).
    let at_use = floats(bsp_nn::next_state_error(
        &m,
        &b.input(None, true, &device),
        b.next_states(&device),
    ));
    let at_use = at_use.iter().map(|&e| e as f64).sum::<f64>() / b.batch as f64;
    for query_masked in [false, true] {
        let (total, recon) =
            training_loss(&m, &b, mask.clone(), &mask_cfg, nsw, query_masked, &device);
        let next = (floats(total)[0] as f64 - floats(recon)[0] as f64) * DS as f64 / nsw;
        let mut ws = Workspace::new(2);
        let w = LossWeights {
            state: 1.0,
            action: 1.0,
            next_state: nsw / DS as f64,
            query_masked,
        };
        let parts = host.training_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, w);
        let same = |x: f64| (x - at_use).abs() < 1e-4 * at_use.max(1.0);
        assert_eq!(
            same(next),
            !query_masked,
            "burn, query masked {query_masked}: trained {next} vs at use {at_use}"
        );
        assert_eq!(
            same(parts.next_state),
            !query_masked,
            "host, query masked {query_masked}: trained {} vs at use {at_use}",
            parts.next_state
        );
    }
}

#[test]
fn simnorm_off_leaves_the_raw_projection_and_changes_nothing_else() {
    // The ablation switch (spec 6.3) takes out exactly the final SimNorm: the same weights with it off give the
    // backbone's raw output, and SimNorm of that is the output with it on. Host engine likewise.
    let device = Device::flex();
    let cfg = config(true);
    let on = cfg.init(7, &device).unwrap();
    let mut off = on.clone();
    off.backbone.simnorm_group = 0;
    let b = batch(5);
    let input = b.input(None, true, &device);
    let raw = off.backbone.forward(&input);
    let with = on.backbone.forward(&input);
    assert_eq!(
        floats(bsp_nn::simnorm::simnorm(raw.clone(), cfg.simnorm_group)),
        floats(with.clone()),
        "SimNorm of the raw projection is the output with it on"
    );
    let raw_v = floats(raw);
    let with_v = floats(with);
    // On: every group of 4 is a distribution. Off: it is not.
    assert!(
        with_v
            .chunks(4)
            .all(|g| (g.iter().sum::<f32>() - 1.0).abs() < 1e-5)
    );
    assert!(raw_v.iter().any(|&v| !(0.0..=1.0).contains(&v)));
    // The host engine with simnorm = false computes the raw projection too (its next-state prediction equals
    // burn's with the switch off).
    let mut cfg_off = cfg.clone();
    cfg_off.simnorm = false;
    let host = HostDpt::from_burn(&off, &cfg_off, true).unwrap();
    let mut ws = Workspace::new(1);
    let want = floats(next_state_prediction(&off, &input));
    close(
        &host.next_state_prediction(&mut ws, &Windows::of(&b, None)),
        &want,
        1e-5,
        "host next-state prediction, SimNorm off",
    );
}

/// `next_state_grads` (a body model kept training on a task's transitions) is the next-state half of
/// `training_grads`: the same loss and, bit for bit, the gradient `training_grads` gives with the reconstruction
/// weighted 0, on one and two threads, residual or not.
#[test]
fn next_state_grads_are_training_grads_without_the_reconstruction() {
    let device = Device::flex();
    for residual in [false, true] {
        let cfg = config_with(true, residual);
        let m = cfg.init(9, &device).unwrap();
        let host = HostDpt::from_burn(&m, &cfg, true).unwrap();
        let b = batch(4);
        let mask = mask_of(&b, 5);
        for threads in [1, 2] {
            let mut ws = Workspace::new(threads);
            let w = LossWeights {
                state: 0.0,
                action: 0.0,
                next_state: 0.7,
                query_masked: false,
            };
            let parts =
                host.training_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, w);
            let want = ws.grad.clone();
            let loss =
                host.next_state_grads(&mut ws, &Windows::of(&b, Some(&mask)), &b.next_states, 0.7);
            assert_eq!(
                loss.to_bits(),
                parts.next_state.to_bits(),
                "residual {residual}"
            );
            assert!(want.iter().any(|g| *g != 0.0));
            let same = want
                .iter()
                .zip(&ws.grad)
                .all(|(a, b)| a.to_bits() == b.to_bits() || (*a == 0.0 && *b == 0.0));
            assert!(same, "residual {residual}, {threads} threads");
        }
    }
}
