//! The trajectory buffer's and the dataset format's contracts.
use bsp_core::RandomState;
use bsp_data::record::DatasetMeta;
use bsp_data::{Dataset, Episode, TrajectoryBuffer, WindowLengths};
use bsp_env::{ControlEnv, EndReason, Env, TaskId};

/// An episode whose observation at t is [t, id] and action at t is [t + 0.5]: windows show where they came from.
fn episode(id: usize, steps: usize) -> Episode {
    let mut e = Episode::new(TaskId::WalkerStand, &[0.0, id as f64], 1);
    for t in 0..steps {
        e.push(&[t as f64 + 0.5], 0.0, &[(t + 1) as f64, id as f64]);
    }
    e.end = Some(EndReason::TimeLimit);
    e
}

#[test]
fn window_lengths_follow_the_formula() {
    let mut rng = RandomState::new(0);
    for lengths in [
        WindowLengths { h_max: 32, k: 4.0 },
        WindowLengths { h_max: 10, k: 1.0 },
    ] {
        let n = 200_000;
        let draws: Vec<usize> = (0..n).map(|_| lengths.sample(&mut rng)).collect();
        assert!(draws.iter().all(|&l| (1..=lengths.h_max).contains(&l)));
        let h = lengths.h_max;
        let mean: f64 = (1..=h).map(|l| l as f64 * lengths.probability(l)).sum();
        let var: f64 = (1..=h)
            .map(|l| (l as f64 - mean).powi(2) * lengths.probability(l))
            .sum();
        let got = draws.iter().sum::<usize>() as f64 / n as f64;
        assert!(
            (got - mean).abs() < 5.0 * (var / n as f64).sqrt(),
            "{lengths:?}: mean {got} vs exact {mean}"
        );
        // The lower tail, P(L <= h/2) = (1/2)^k, and every single length's frequency.
        let half = draws.iter().filter(|&&l| l <= h / 2).count() as f64 / n as f64;
        let want = 0.5f64.powf(lengths.k);
        assert!(
            (half - want).abs() < 5.0 * (want * (1.0 - want) / n as f64).sqrt(),
            "{half} vs {want}"
        );
        for l in 1..=h {
            let p = lengths.probability(l);
            let f = draws.iter().filter(|&&x| x == l).count() as f64 / n as f64;
            assert!(
                (f - p).abs() < 5.0 * (p * (1.0 - p) / n as f64).sqrt() + 1e-4,
                "P(L = {l}): {f} vs {p}"
            );
        }
    }
}

#[test]
fn windows_never_cross_an_episode_boundary() {
    let mut buf = TrajectoryBuffer::new(10_000);
    let lens = [5, 40, 100, 1, 33];
    for (id, &steps) in lens.iter().enumerate() {
        buf.push(episode(id, steps)).unwrap();
    }
    let mut rng = RandomState::new(1);
    let windows = buf.sample(20_000, WindowLengths { h_max: 48, k: 4.0 }, &mut rng);
    for w in &windows {
        let e = &buf.episodes()[w.episode];
        assert!(
            w.len >= 1 && w.start + w.len <= e.steps(),
            "{w:?} in an episode of {} steps",
            e.steps()
        );
        // Contiguous states of one episode, and the next state after the window exists.
        for t in 0..=w.len {
            assert_eq!(
                e.obs_at(w.start + t),
                &[(w.start + t) as f32, w.episode as f32]
            );
        }
        // Lengths are capped at the longest episode (100 >= 48, so never here).
        assert!(w.len <= 48);
    }
    // Short episodes are still sampled when short windows are drawn (a 1-step episode only for L = 1).
    let short = buf.sample(20_000, WindowLengths { h_max: 5, k: 1.0 }, &mut rng);
    assert!(
        short.iter().any(|w| w.episode == 0) && short.iter().any(|w| w.episode == 3 && w.len == 1)
    );
}

#[test]
fn capacity_counts_transitions_and_evicts_oldest_first() {
    let mut buf = TrajectoryBuffer::new(250);
    for id in 0..3 {
        buf.push(episode(id, 100)).unwrap();
    }
    assert_eq!(
        (buf.transitions(), buf.evicted(), buf.episodes().len()),
        (200, 1, 2)
    );
    assert_eq!(buf.episodes()[0].obs_at(0)[1], 1.0, "episode 0 went first");
    buf.push(episode(3, 50)).unwrap();
    assert_eq!((buf.transitions(), buf.evicted()), (250, 1));
    assert!(
        buf.push(episode(4, 251))
            .unwrap_err()
            .to_string()
            .contains("does not fit")
    );
}

#[test]
fn memory_per_transition_is_its_floats() {
    let mut env = ControlEnv::new(TaskId::WalkerWalk, 0).unwrap();
    let mut buf = TrajectoryBuffer::new(100_000);
    let mut rng = RandomState::new(2);
    for _ in 0..3 {
        let r = env.reset(None).unwrap();
        let mut e = Episode::new(r.info.task, &r.obs, 6);
        loop {
            let a: Vec<f64> = (0..6).map(|_| rng.uniform(-1.0, 1.0)).collect();
            let t = env.step(&a).unwrap();
            e.push(&a, t.reward, &t.obs);
            if t.done() {
                break;
            }
        }
        buf.push(e).unwrap();
    }
    // obs 24 + action 6 + reward 1 floats of 4 bytes, plus one extra observation per 1000-step episode.
    let floats = (24 + 6 + 1) as f64 * 4.0;
    let got = buf.bytes_per_transition();
    assert!(
        got >= floats && got < floats * 1.01,
        "{got} bytes per transition"
    );
}

#[test]
fn dataset_round_trips_and_rejects_damage() {
    let dir = std::env::temp_dir().join(format!("bsp-dataset-{}", std::process::id()));
    let env = ControlEnv::new(TaskId::WalkerStand, 0).unwrap();
    let mut meta = DatasetMeta::new("walker-stand", "random", 7, env.spec());
    meta.obs_dim = 2;
    meta.act_dim = 1;
    let episodes = vec![episode(0, 12), episode(1, 3)];
    for e in &episodes {
        meta.episodes.push(bsp_data::record::EpisodeMeta {
            task: e.task.name().into(),
            steps: e.steps(),
            end: e.end,
        });
    }
    let data = Dataset { meta, episodes };
    data.save(&dir).unwrap();
    assert_eq!(Dataset::load(&dir).unwrap(), data);

    let tensors = dir.join("trajectories.safetensors");
    let bytes = std::fs::read(&tensors).unwrap();
    std::fs::write(&tensors, &bytes[..bytes.len() - 10]).unwrap();
    let e = Dataset::load(&dir).unwrap_err().to_string();
    assert!(e.to_string().contains("cut off"), "{e}");

    std::fs::write(&tensors, &bytes).unwrap();
    let mut wrong = data.meta.clone();
    wrong.obs_dim = 3;
    std::fs::write(dir.join("meta.json"), serde_json::to_vec(&wrong).unwrap()).unwrap();
    let e = Dataset::load(&dir).unwrap_err().to_string();
    assert!(
        e.contains("tensor `obs`") && e.contains("meta.json implies"),
        "{e}"
    );

    let e = Dataset::load(&dir.join("nowhere")).unwrap_err().to_string();
    assert!(e.to_string().contains("bsp env record"), "{e}");
}

/// Issue 39's relabelling contract: an episode recorded on any task of a body, with the reward inputs the env
/// returns, relabelled for every task of that body gives that task's own reward function on the same states bit for
/// bit (each task's `Task::reward` called on the recording env's physics after every step), and for its own task
/// the env's rewards. Random actions beyond the bounds too (humanoid's control cost reads the raw controls); the
/// dataset round trip keeps the inputs to the bit.
#[test]
fn relabelled_rewards_equal_every_tasks_own_rewards_on_the_same_states() {
    use bsp_env::{Body, MAX_REWARD_INPUTS};
    // Long enough for random actions to move Playground's cheetah forward (from this seed its first 120 steps
    // earn the same reward throughout).
    const STEPS: usize = 300;
    let dir = std::env::temp_dir().join(format!("bsp-data-relabel-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for body in Body::ALL {
        let model = bsp_env::load_model(body, &bsp_env::model_dir()).unwrap();
        let others: Vec<(TaskId, Box<dyn bsp_env::Task>)> = body
            .tasks()
            .iter()
            .map(|&t| (t, t.build(&model).unwrap()))
            .collect();
        assert!(body.reward_inputs() <= MAX_REWARD_INPUTS);
        for &task in body.tasks() {
            let mut env = ControlEnv::with_model(model.clone(), task, 7).unwrap();
            let mut rng = RandomState::new(11);
            let r = env.reset(None).unwrap();
            let da = env.spec().act_dim;
            let mut ep = Episode::new(task, &r.obs, da);
            let mut direct: Vec<Vec<f64>> = vec![Vec::new(); others.len()];
            for _ in 0..STEPS {
                let a: Vec<f64> = (0..da).map(|_| rng.uniform(-1.3, 1.3)).collect();
                let t = env.step(&a).unwrap();
                ep.push(&a, t.reward, &t.obs);
                ep.push_reward_inputs(&t.reward_inputs);
                assert_eq!(
                    t.reward.to_bits(),
                    task.reward_of(&t.reward_inputs).to_bits()
                );
                for (k, (_, other)) in others.iter().enumerate() {
                    direct[k].push(other.reward(env.physics()));
                }
            }
            let own = ep.relabel(task).unwrap();
            assert!(
                own.iter()
                    .zip(&ep.rewards)
                    .all(|(a, b)| (*a as f32).to_bits() == b.to_bits())
            );
            for (k, (other, _)) in others.iter().enumerate() {
                let got = ep.relabel(*other).unwrap();
                assert_eq!(got.len(), STEPS);
                for (i, (g, d)) in got.iter().zip(&direct[k]).enumerate() {
                    assert_eq!(
                        g.to_bits(),
                        d.to_bits(),
                        "{task} relabelled as {other}, step {i}"
                    );
                }
                // Not a constant: the relabelled rewards vary along the episode.
                assert!(got.iter().any(|&x| x != got[0]), "{task} as {other}");
            }
            // The round trip through the dataset files keeps the inputs, so the relabelling too.
            let spec = env.spec().clone();
            let mut meta = DatasetMeta::new(task.name(), "random", 0, &spec);
            meta.reward_inputs = ep.reward_inputs_width();
            meta.episodes.push(bsp_data::record::EpisodeMeta {
                task: task.name().into(),
                steps: ep.steps(),
                end: None,
            });
            let out = dir.join(task.name());
            Dataset {
                meta,
                episodes: vec![ep.clone()],
            }
            .save(&out)
            .unwrap();
            let back = Dataset::load(&out).unwrap();
            assert_eq!(back.episodes[0], ep);
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
    // Another body's task, and an episode recorded without inputs, are refused by name.
    let mut e = episode(0, 3);
    assert!(
        e.relabel(TaskId::CheetahRun)
            .unwrap_err()
            .to_string()
            .contains("another body")
    );
    assert!(
        e.relabel(TaskId::WalkerRun)
            .unwrap_err()
            .to_string()
            .contains("without them")
    );
    e.push_reward_inputs(&[1.0, 2.0]);
    assert!(e.validate().is_err());
}
