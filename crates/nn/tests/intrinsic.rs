//! The intrinsic reward (spec 3.2.3) is the next-state query's error on the window ending at each step, and its
//! windows never reach across the episode's start.
use bsp_data::Episode;
use bsp_env::TaskId;
use bsp_nn::intrinsic::{intrinsic_rewards, window_for};
use bsp_nn::{DptConfig, DptInput, objective::bool_tensor};
use burn::tensor::{Device, Tensor, TensorData};

fn episode(steps: usize, seed: u32) -> Episode {
    let mut r = bsp_core::RandomState::new(seed);
    let mut v = |n: usize| (0..n).map(|_| r.uniform(-1.0, 1.0)).collect::<Vec<f64>>();
    let mut e = Episode::new(TaskId::WalkerStand, &v(3), 2);
    for _ in 0..steps {
        let (a, o) = (v(2), v(3));
        e.push(&a, 0.0, &o);
    }
    e
}

/// A one-layer DPT of width 16 for 3 state and 2 action dimensions.
fn tiny() -> DptConfig {
    DptConfig {
        d_model: 16,
        heads: 2,
        layers: 1,
        action_hidden: 8,
        ..DptConfig::new(3, 2)
    }
}

#[test]
fn reward_equals_the_next_state_error_computed_by_hand() {
    let device = Device::flex();
    let cfg = tiny();
    let model = cfg.init(7, &device).unwrap();
    let e = episode(6, 1);
    let r = intrinsic_rewards(&model, &e, None, 3, 4, &device).unwrap();
    assert_eq!(r.len(), 6);
    // Step 4 with horizon 3: states s_2..s_4, actions a_2..a_4, target s_5; by hand through the backbone and head.
    let states: Vec<f32> = (2..5).flat_map(|t| e.obs_at(t).to_vec()).collect();
    let actions: Vec<f32> = (2..5).flat_map(|t| e.action_at(t).to_vec()).collect();
    let input = DptInput {
        states: Tensor::from_data(TensorData::new(states, [1, 3, 3]), &device),
        actions: Tensor::from_data(TensorData::new(actions, [1, 3, 2]), &device),
        pad: bool_tensor(vec![false; 3], 1, 3, &device),
        mask: None,
        query_next: true,
    };
    let h = model.backbone.forward(&input);
    let [_, t, d] = h.dims();
    let pred: Vec<f32> = model
        .recon
        .next_state(h.narrow(1, t - 1, 1).reshape([1, d]))
        .into_data()
        .try_into_vec()
        .unwrap();
    let hand: f32 = pred
        .iter()
        .zip(e.obs_at(5))
        .map(|(p, s)| (p - s).powi(2))
        .sum();
    assert!(
        (r[4] - hand).abs() <= 1e-5 * hand.max(1.0),
        "{} vs {hand}",
        r[4]
    );
    // Step 0: a one-step window (s_0, a_0), never padding from elsewhere.
    assert_eq!(window_for(0, 0, 3).len, 1);
    assert!(r.iter().all(|x| x.is_finite() && *x >= 0.0));
}

#[test]
fn windows_never_reach_across_the_episode_start() {
    for t in 0..10 {
        for h in 1..6 {
            let w = window_for(0, t, h);
            assert_eq!(w.start + w.len, t + 1, "window of step {t} must end at it");
            assert!(w.len <= h && w.len >= 1);
            // start is an index into this episode: it can never be negative (before the episode began).
            assert_eq!(w.len, h.min(t + 1));
        }
    }
    // The rewards of an episode do not depend on any other episode: the same steps give the same rewards
    // whichever episode preceded them in a buffer (the function sees one episode only) and batch size.
    let device = Device::flex();
    let model = tiny().init(3, &device).unwrap();
    let e = episode(5, 9);
    let a = intrinsic_rewards(&model, &e, None, 4, 5, &device).unwrap();
    let b = intrinsic_rewards(&model, &e, None, 4, 2, &device).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-5 * x.max(1.0), "{a:?} vs {b:?}");
    }
}
