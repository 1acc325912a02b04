//! The body-model probe of issue 15 (`bsp_nn::heldout`): k steps open loop feeds the model's own predictions back.
use bsp_core::{ObsNormalizer, RandomState};
use bsp_data::{Episode, TrajectoryBuffer, WindowLengths};
use bsp_env::TaskId;
use bsp_nn::DptConfig;
use bsp_nn::heldout::BodyProbe;
use bsp_nn::host::dpt::{HostDpt, Workspace};

fn buffer() -> TrajectoryBuffer {
    let mut r = RandomState::new(5);
    let mut buf = TrajectoryBuffer::new(1000);
    for _ in 0..3 {
        let mut v = |n: usize| (0..n).map(|_| r.uniform(-1.0, 1.0)).collect::<Vec<f64>>();
        let mut e = Episode::new(TaskId::WalkerStand, &v(3), 2);
        for _ in 0..40 {
            let (a, o) = (v(2), v(3));
            e.push(&a, 0.0, &o);
        }
        buf.push(e).unwrap();
    }
    buf
}

fn net(residual: bool) -> HostDpt {
    let cfg = DptConfig {
        d_model: 16,
        heads: 2,
        layers: 1,
        action_hidden: 8,
        next_state_residual: residual,
        ..DptConfig::new(3, 2)
    };
    let mut net = HostDpt::new(&cfg).unwrap();
    let mut r = RandomState::new(9);
    net.params
        .iter_mut()
        .for_each(|p| *p = r.uniform(-0.3, 0.3) as f32);
    net
}

/// A residual model whose query head outputs zero predicts "no change". Open loop it keeps predicting the state
/// it was last given, which is its own prediction, s_t: its error at every horizon is copy-last's exactly. Had the
/// true states been fed back it would predict s_{t+j-1} at horizon j and differ.
#[test]
fn open_loop_feeds_back_the_models_own_prediction() {
    let mut net = net(true);
    let head = net.layout.recon_state;
    net.params[head.w..head.w + (head.d_in + 1) * head.d_out].fill(0.0);
    let identity = ObsNormalizer::new(3, None, 1.0).unwrap(); // no data: mean 0, var 0 + 1
    let lengths = WindowLengths { h_max: 6, k: 2.0 };
    let probe = BodyProbe::new(buffer(), 64, lengths, 5, &mut RandomState::new(1));
    let e = probe.evaluate(&net, &mut Workspace::new(2), &identity);
    assert_eq!(e.k_step.len(), 5);
    assert!(e.k_windows > 0 && e.k_windows <= e.windows);
    for j in 0..5 {
        assert!(
            (e.k_step[j] - e.k_copy_last[j]).abs() < 1e-9 * e.k_copy_last[j],
            "horizon {}: {} vs copy-last {}",
            j + 1,
            e.k_step[j],
            e.k_copy_last[j]
        );
    }
    assert!((e.next_state - e.copy_last).abs() < 1e-9 * e.copy_last);
    // Random data: copy-last's error grows with the horizon only by chance, but it is no constant.
    assert!(
        e.k_copy_last
            .iter()
            .any(|&c| (c - e.k_copy_last[0]).abs() > 1e-6)
    );
}

/// Horizon 1 of the open loop is the 1-step error: on the same windows, the same number, and a model that is not
/// copy-last gets another.
#[test]
fn horizon_one_is_the_one_step_error() {
    let net = net(false);
    let identity = ObsNormalizer::new(3, None, 1.0).unwrap(); // no data: mean 0, var 0 + 1
    let lengths = WindowLengths { h_max: 6, k: 2.0 };
    let one = BodyProbe::new(buffer(), 64, lengths, 1, &mut RandomState::new(1));
    let e = one.evaluate(&net, &mut Workspace::new(1), &identity);
    assert_eq!(e.k_step.len(), 1);
    // With k = 1 every window but those ending on an episode's last step has room.
    assert!((e.k_step[0] - e.next_state).abs() < 0.5 * e.next_state);
    assert!((e.next_state - e.copy_last).abs() > 1e-3);
    assert!(e.ratio().is_finite() && e.k_ratio().is_finite());
}
