//! The host MLP's tests: gradients against finite differences in every form, the lean output, dropout, Polyak.
use super::*;

fn loss(net: &Net, x: &[f32], w: &[f32]) -> f64 {
    net.output(x)
        .iter()
        .zip(w)
        .map(|(&o, &c)| (o * c) as f64)
        .sum()
}

/// PPO's form: `net`'s weights in a plain MLP with tanh hidden layers.
fn tanh_copy(net: &Net) -> Net {
    let layers = (0..net.depth()).map(|k| {
        let (w, b) = net.layer(k);
        (w.to_vec(), b.to_vec())
    });
    Net::from_layers(layers, false)
}

/// Parameter and input gradients against central differences, with and without LayerNorm, and PPO's tanh form.
#[test]
fn gradients_match_finite_differences() {
    for (ln, res, tanh) in [
        (false, false, false),
        (true, false, false),
        (false, true, false),
        (false, false, true),
    ] {
        let mut rng = RandomState::new(3);
        let net = if res {
            Net::residual(5, 6, 2, 3, &mut rng)
        } else if tanh {
            tanh_copy(&Net::new(5, &[7, 6], 3, false, &mut rng))
        } else {
            Net::new(5, &[7, 6], 3, ln, &mut rng)
        };
        let rows = 4;
        let x: Vec<f32> = (0..rows * 5)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let c: Vec<f32> = (0..rows * 3)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let mut acts = Acts::default();
        net.forward(&x, &mut acts);
        let mut g = vec![0.0f32; net.params.len()];
        let dx = net.backward(&x, &acts, &c, Some(&mut g), true).unwrap();
        let dx_only = net.backward(&x, &acts, &c, None, true).unwrap();
        for (a, b) in dx.iter().zip(&dx_only) {
            assert!(
                (a - b).abs() < 1e-6,
                "input gradient with and without weights"
            );
        }
        let h = if res { 2e-3f32 } else { 1e-2f32 };
        for i in (0..net.params.len()).step_by(3) {
            let (mut p, mut m) = (net.clone(), net.clone());
            p.params[i] += h;
            m.params[i] -= h;
            let num = (loss(&p, &x, &c) - loss(&m, &x, &c)) / (2.0 * h as f64);
            assert!(
                (num - g[i] as f64).abs() < 2e-3 * (1.0 + num.abs()),
                "ln {ln} res {res} tanh {tanh} param {i}: numeric {num} analytic {}",
                g[i]
            );
        }
        for i in 0..x.len() {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let num = (loss(&net, &xp, &c) - loss(&net, &xm, &c)) / (2.0 * h as f64);
            assert!(
                (num - dx[i] as f64).abs() < 2e-3 * (1.0 + num.abs()),
                "ln {ln} res {res} tanh {tanh} input {i}: numeric {num} analytic {}",
                dx[i]
            );
        }
    }
}

/// TD-MPC2's form: parameter and input gradients against central differences, for each output kind.
#[test]
fn tdmpc2_gradients_match_finite_differences() {
    for simnorm in [None, Some(4)] {
        let mut rng = RandomState::new(3);
        let mut net = Net::tdmpc2(5, &[7, 6], 8, simnorm, 0.0, false, &mut rng);
        // Larger weights than the init so the check sees curvature.
        net.params.iter_mut().for_each(|p| *p = *p * 20.0 + 0.05);
        let x: Vec<f32> = (0..15).map(|_| rng.normal() as f32).collect();
        let c: Vec<f32> = (0..24).map(|_| rng.normal() as f32).collect();
        let mut acts = Acts::default();
        net.forward(&x, &mut acts);
        let mut g = vec![0.0f32; net.params.len()];
        let dx = net.backward(&x, &acts, &c, Some(&mut g), true).unwrap();
        let h = 1e-2f32;
        for i in (0..net.params.len()).step_by(7) {
            let (mut p, mut m) = (net.clone(), net.clone());
            p.params[i] += h;
            m.params[i] -= h;
            let num = (loss(&p, &x, &c) - loss(&m, &x, &c)) / (2.0 * h as f64);
            assert!(
                (g[i] as f64 - num).abs() < 2e-2 * (1.0 + num.abs()),
                "param {i}: {} vs {num}",
                g[i]
            );
        }
        for i in 0..x.len() {
            let (mut p, mut m) = (x.clone(), x.clone());
            p[i] += h;
            m[i] -= h;
            let num = (loss(&net, &p, &c) - loss(&net, &m, &c)) / (2.0 * h as f64);
            assert!(
                (dx[i] as f64 - num).abs() < 2e-2 * (1.0 + num.abs()),
                "x {i}: {} vs {num}",
                dx[i]
            );
        }
    }
}

/// The lean output (the planner's and the actors' path) is the training forward's to the bit, in every form.
#[test]
fn the_lean_output_equals_the_training_forward() {
    let mut rng = RandomState::new(5);
    let nets = [
        Net::tdmpc2(9, &[33, 17], 16, None, 0.0, false, &mut rng),
        Net::tdmpc2(9, &[33, 17], 16, Some(8), 0.0, false, &mut rng),
        Net::new(9, &[33, 17], 16, false, &mut rng),
        Net::new(9, &[33, 17], 16, true, &mut rng),
        tanh_copy(&Net::new(9, &[33, 17], 16, false, &mut rng)),
    ];
    let x: Vec<f32> = (0..27).map(|_| rng.normal() as f32).collect();
    for net in &nets {
        let mut a = Acts::default();
        net.forward(&x, &mut a);
        assert_eq!(net.output(&x), a.out);
    }
}

#[test]
fn dropout_only_in_training_mode_and_zero_init_output() {
    let mut rng = RandomState::new(1);
    let net = Net::tdmpc2(4, &[64], 3, None, 0.5, true, &mut rng);
    let x = vec![0.3f32; 8];
    assert!(
        net.output(&x).iter().all(|&v| v == 0.0),
        "zeroed output weights, zero biases"
    );
    let mut a = Acts::default();
    net.forward_dropout(&x, &mut a, Some(&mut RandomState::new(2)));
    let dropped = a.drop.iter().filter(|&&m| m == 0.0).count();
    assert!(
        dropped > 20 && dropped < 108,
        "about half of 128 dropped, got {dropped}"
    );
    net.forward(&x, &mut a);
    assert!(a.drop.is_empty());
}

#[test]
fn polyak_with_tau_one_copies_and_tau_zero_keeps() {
    let mut rng = RandomState::new(1);
    let online = Net::new(4, &[8], 2, true, &mut rng);
    let start = Net::new(4, &[8], 2, true, &mut rng);
    let mut t = start.clone();
    t.polyak_from(&online, 0.0);
    assert_eq!(t.params, start.params);
    t.polyak_from(&online, 1.0);
    assert_eq!(t.params, online.params);
    let mut half = start.clone();
    half.polyak_from(&online, 0.25);
    for ((h, s), o) in half.params.iter().zip(&start.params).zip(&online.params) {
        assert!((h - (0.75 * s + 0.25 * o)).abs() < 1e-6);
    }
}
