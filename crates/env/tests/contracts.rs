//! The environment layer's contracts: clear errors, wrapper semantics, vector-env determinism.
use bsp_core::RandomState;
use bsp_env::wrappers::{ActionRepeat, DeadEndConfig, DeadEndTruncation, EnvConfig, TaskCycling};
use bsp_env::{
    Body, ControlEnv, EndReason, Env, EnvError, EnvSpec, Info, Reset, TaskId, Transition, VecEnv,
    load_model, model_dir,
};
use std::collections::HashMap;

fn random_actions(r: &mut RandomState, n: usize) -> Vec<f64> {
    (0..n).map(|_| r.uniform(-1.0, 1.0)).collect()
}

#[test]
fn unknown_task_names_the_known_ones() {
    let e = "walker-fly".parse::<TaskId>().unwrap_err().to_string();
    assert!(
        e.contains("walker-fly") && e.contains("walker-stand") && e.contains("humanoid-run"),
        "{e}"
    );
    let cfg = EnvConfig {
        task: "hopper".into(),
        ..Default::default()
    };
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("hopper") && e.contains("walker, humanoid, cheetah"),
        "{e}"
    );
}

#[test]
fn wrong_length_action_is_an_error_not_a_panic() {
    let mut env = ControlEnv::new(TaskId::WalkerWalk, 0).unwrap();
    env.reset(Some(0)).unwrap();
    let e = env.step(&[0.0; 5]).unwrap_err();
    assert!(
        matches!(
            e,
            EnvError::ActionLength {
                expected: 6,
                got: 5,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("walker-walk takes 6"), "{e}");
    // The episode is still usable after a rejected action.
    env.step(&[0.0; 6]).unwrap();
}

#[test]
fn missing_model_file_says_how_to_fix_it() {
    let dir = std::env::temp_dir().join("bsp-no-models-here");
    let e = load_model(Body::Humanoid, &dir).unwrap_err().to_string();
    assert!(
        e.contains("suite/humanoid.xml")
            && e.contains("scripts/setup.py")
            && e.contains("BSP_MODEL_DIR"),
        "{e}"
    );
}

#[test]
fn corrupt_model_file_is_a_load_error() {
    let dir = std::env::temp_dir().join(format!("bsp-bad-model-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("suite")).unwrap();
    std::fs::write(
        dir.join("suite/walker.xml"),
        "<mujoco><worldbody><body></mujoco>",
    )
    .unwrap();
    let e = load_model(Body::Walker, &dir).unwrap_err().to_string();
    assert!(
        e.contains("MuJoCo could not load model") && e.contains("walker.xml"),
        "{e}"
    );
}

#[test]
fn nan_action_raises_a_physics_error_and_requires_reset() {
    let mut env = ControlEnv::new(TaskId::HumanoidStand, 3).unwrap();
    env.reset(Some(3)).unwrap();
    let mut a = vec![0.0; 21];
    a[4] = f64::NAN;
    let e = env.step(&a).unwrap_err();
    assert!(matches!(e, EnvError::Physics { .. }), "{e}");
    assert!(e.to_string().contains("mjWARN_BADCTRL"), "{e}");
    assert!(matches!(env.step(&[0.0; 21]), Err(EnvError::NeedsReset)));
    env.reset(None).unwrap();
    env.step(&[0.0; 21]).unwrap();
}

#[test]
fn time_limit_truncates_at_step_1000_and_is_not_termination() {
    let mut env = ControlEnv::new(TaskId::WalkerRun, 1).unwrap();
    env.reset(Some(1)).unwrap();
    let mut r = RandomState::new(9);
    for t in 1..=1000 {
        let s = env.step(&random_actions(&mut r, 6)).unwrap();
        assert!(!s.terminated);
        assert_eq!(s.truncated, t == 1000, "step {t}");
        assert_eq!(s.info.end, (t == 1000).then_some(EndReason::TimeLimit));
    }
    assert!(matches!(env.step(&[0.0; 6]), Err(EnvError::NeedsReset)));
}

#[test]
fn observation_parts_keep_dm_control_names_and_order() {
    let env = ControlEnv::new(TaskId::HumanoidWalk, 0).unwrap();
    let names: Vec<_> = env.spec().obs_parts.iter().map(|p| p.0).collect();
    assert_eq!(
        names,
        [
            "joint_angles",
            "head_height",
            "extremities",
            "torso_vertical",
            "com_velocity",
            "velocity"
        ]
    );
    assert_eq!(env.spec().obs_dim, 67);
    let mut env = ControlEnv::new(TaskId::WalkerStand, 0).unwrap();
    let names: Vec<_> = env.spec().obs_parts.iter().map(|p| p.0).collect();
    assert_eq!(names, ["orientations", "height", "velocity"]);
    let obs = env.reset(Some(0)).unwrap().obs;
    let parts = env.spec().split_obs(&obs);
    assert_eq!(parts[1].1, &[env.physics().data().xpos()[1][2]]);
    assert_eq!(parts[2].1, env.physics().data().qvel());
}

/// A scripted env: observations and rewards from fixed sequences, to test wrappers without physics.
struct Scripted {
    spec: EnvSpec,
    obs: Vec<f64>,
    rewards: Vec<f64>,
    t: usize,
}

impl Scripted {
    fn new(obs_norms: Vec<f64>, rewards: Vec<f64>) -> Self {
        let spec = EnvSpec {
            body: Body::Walker,
            obs_parts: vec![("x", 1)],
            obs_dim: 1,
            act_dim: 1,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            control_timestep: 0.025,
            time_limit: obs_norms.len() - 1,
        };
        Self {
            spec,
            obs: obs_norms,
            rewards,
            t: 0,
        }
    }
}

impl Env for Scripted {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, _seed: Option<u32>) -> Result<Reset, EnvError> {
        self.t = 0;
        Ok(Reset {
            obs: vec![self.obs[0]],
            info: Info {
                task: TaskId::WalkerStand,
                end: None,
            },
        })
    }
    fn step(&mut self, _a: &[f64]) -> Result<Transition, EnvError> {
        self.t += 1;
        let truncated = self.t == self.spec.time_limit;
        Ok(Transition {
            obs: vec![self.obs[self.t]],
            reward: self.rewards[self.t - 1],
            reward_inputs: Vec::new(),
            terminated: false,
            truncated,
            info: Info {
                task: TaskId::WalkerStand,
                end: truncated.then_some(EndReason::TimeLimit),
            },
        })
    }
}

fn dead_end(k: usize, reward: Option<f64>) -> DeadEndConfig {
    DeadEndConfig {
        enabled: true,
        obs_norm_delta: 1e-3,
        cumulative_reward: reward,
        patience: k,
    }
}

/// Steps until the episode ends; returns the step it ended at and why.
fn run_to_end(env: &mut impl Env) -> (usize, Option<EndReason>) {
    env.reset(None).unwrap();
    for t in 1.. {
        let s = env.step(&[0.0]).unwrap();
        if s.done() {
            return (t, s.info.end);
        }
    }
    unreachable!()
}

#[test]
fn dead_end_fires_exactly_after_k_dead_steps() {
    // Moves for 10 steps, then freezes: the K-th frozen step (step 10 + K) ends the episode.
    let mut norms: Vec<f64> = (0..=10).map(|t| t as f64).collect();
    norms.extend(std::iter::repeat_n(10.0, 200));
    let k = 25;
    let mut env = DeadEndTruncation::new(
        Scripted::new(norms.clone(), vec![0.0; 210]),
        dead_end(k, Some(0.5)),
    )
    .unwrap();
    assert_eq!(run_to_end(&mut env), (10 + k, Some(EndReason::DeadEnd)));
    // Switched off (the ablation of spec 6.3), the same frozen episode runs to its time limit.
    let mut env = DeadEndTruncation::new(
        Scripted::new(norms.clone(), vec![0.0; 210]),
        DeadEndConfig {
            enabled: false,
            ..dead_end(k, Some(0.5))
        },
    )
    .unwrap();
    assert_eq!(run_to_end(&mut env), (210, Some(EndReason::TimeLimit)));
    // A frozen state that still earns reward is not a dead end with a reward threshold...
    let mut env = DeadEndTruncation::new(
        Scripted::new(norms.clone(), vec![0.1; 210]),
        dead_end(k, Some(0.5)),
    )
    .unwrap();
    assert_eq!(run_to_end(&mut env), (210, Some(EndReason::TimeLimit)));
    // ...but is when the rule ignores rewards.
    let mut env =
        DeadEndTruncation::new(Scripted::new(norms, vec![0.1; 210]), dead_end(k, None)).unwrap();
    assert_eq!(run_to_end(&mut env), (10 + k, Some(EndReason::DeadEnd)));
}

#[test]
fn dead_end_never_fires_on_a_live_episode() {
    // Still for K - 1 steps, then one move, repeatedly: every run is one short of K.
    let k = 10;
    let norms: Vec<f64> = (0..=300).map(|t| (t / k) as f64).collect();
    let mut env =
        DeadEndTruncation::new(Scripted::new(norms, vec![0.0; 300]), dead_end(k, Some(0.5)))
            .unwrap();
    assert_eq!(run_to_end(&mut env), (300, Some(EndReason::TimeLimit)));
    // And a real random-policy walker episode runs to its time limit under the default rule.
    let walker = ControlEnv::new(TaskId::WalkerWalk, 5).unwrap();
    let mut env = DeadEndTruncation::new(walker, DeadEndConfig::default()).unwrap();
    env.reset(Some(5)).unwrap();
    let mut r = RandomState::new(5);
    let mut t = 0;
    loop {
        t += 1;
        let s = env.step(&random_actions(&mut r, 6)).unwrap();
        if s.done() {
            assert_eq!((t, s.info.end), (1000, Some(EndReason::TimeLimit)));
            break;
        }
    }
}

#[test]
fn dead_end_config_rejects_bad_values() {
    assert!(
        dead_end(0, None)
            .validate()
            .unwrap_err()
            .to_string()
            .contains("patience")
    );
    let bad = DeadEndConfig {
        obs_norm_delta: -1.0,
        ..DeadEndConfig::default()
    };
    assert!(
        bad.validate()
            .unwrap_err()
            .to_string()
            .contains("obs_norm_delta")
    );
    let unknown = toml::from_str::<EnvConfig>("task = \"walker\"\n[dead_end]\npatiense = 3\n");
    assert!(unknown.unwrap_err().to_string().contains("patiense"));
}

#[test]
fn task_cycling_covers_every_task_uniformly() {
    let model = load_model(Body::Humanoid, &model_dir()).unwrap();
    let base = ControlEnv::with_model(model, TaskId::HumanoidStand, 11).unwrap();
    let mut env = TaskCycling::new(base, Body::Humanoid.tasks(), 11).unwrap();
    let mut counts: HashMap<TaskId, usize> = HashMap::new();
    let n = 3000;
    for _ in 0..n {
        *counts
            .entry(env.reset(None).unwrap().info.task)
            .or_default() += 1;
    }
    assert_eq!(counts.len(), 3);
    for (task, c) in &counts {
        // Binomial(3000, 1/3): sd ~ 26; 5 sd bounds.
        assert!(
            (*c as i64 - n as i64 / 3).abs() <= 130,
            "{task}: {c} of {n}"
        );
    }
    // The same seed gives the same sequence; the step's info names the current task.
    let draw = |seed| {
        let base = ControlEnv::new(TaskId::WalkerStand, seed).unwrap();
        let mut env = TaskCycling::new(base, Body::Walker.tasks(), seed).unwrap();
        (0..20)
            .map(|_| env.reset(None).unwrap().info.task)
            .collect::<Vec<_>>()
    };
    assert_eq!(draw(4), draw(4));
    assert_ne!(draw(4), draw(5));
    let base = ControlEnv::new(TaskId::WalkerStand, 0).unwrap();
    assert!(
        TaskCycling::new(base, &[TaskId::HumanoidRun], 0)
            .err()
            .unwrap()
            .to_string()
            .contains("body humanoid")
    );
}

#[test]
fn action_repeat_sums_rewards_and_counts_limit_in_repeated_steps() {
    let mut plain = ControlEnv::new(TaskId::WalkerStand, 2).unwrap();
    let mut rep = ActionRepeat::new(ControlEnv::new(TaskId::WalkerStand, 2).unwrap(), 2).unwrap();
    assert_eq!(rep.spec().time_limit, 500);
    plain.reset(Some(2)).unwrap();
    rep.reset(Some(2)).unwrap();
    let a = [0.3; 6];
    let first = plain.step(&a).unwrap();
    let second = plain.step(&a).unwrap();
    let s = rep.step(&a).unwrap();
    assert_eq!(s.reward, first.reward + second.reward);
    assert_eq!(s.obs, second.obs);
    assert!(
        ActionRepeat::new(plain, 0)
            .err()
            .unwrap()
            .to_string()
            .contains("action_repeat")
    );
}

fn rollout(threads: usize) -> Vec<(Vec<f64>, Vec<f64>, Vec<bool>)> {
    let cfg = EnvConfig {
        task: "walker".into(),
        ..Default::default()
    };
    let mut venv = VecEnv::from_config(&cfg, 4, 77, threads).unwrap();
    venv.reset().unwrap();
    let mut r = RandomState::new(1);
    // 1100 steps: every env crosses an episode boundary and auto-resets.
    (0..1100)
        .map(|_| {
            let s = venv.step(&random_actions(&mut r, 4 * 6)).unwrap();
            (s.obs, s.reward, s.truncated)
        })
        .collect()
}

#[test]
fn vector_env_is_identical_on_one_and_two_threads() {
    let (one, two) = (rollout(1), rollout(2));
    assert!(
        one.iter().any(|s| s.2.iter().any(|&t| t)),
        "some episode must end within the rollout"
    );
    assert!(one == two, "trajectories differ between 1 and 2 threads");
}

#[test]
fn vector_env_auto_resets_and_keeps_the_final_observation() {
    let cfg = EnvConfig {
        task: "walker-stand".into(),
        ..Default::default()
    };
    let mut venv = VecEnv::from_config(&cfg, 2, 0, 2).unwrap();
    venv.reset().unwrap();
    for t in 1..=1000 {
        let s = venv.step(&[0.0; 12]).unwrap();
        assert_eq!(s.final_obs.iter().all(|f| f.is_some()), t == 1000);
        if t == 1000 {
            assert_ne!(
                s.final_obs[0].as_deref().unwrap(),
                &s.obs[..24],
                "obs after an end is a new episode's"
            );
        }
    }
    assert!(
        venv.step(&[0.0; 11])
            .unwrap_err()
            .to_string()
            .contains("2 envs x 6 actions")
    );
}

/// A snapshot taken mid-episode and restored into a fresh env (another seed, another task of the body) continues
/// bit for bit: observations, rewards and ends, through the next resets (the random streams come back too), for the
/// full wrapper stack (task cycling, dead-end truncation, action repeat) of both bodies.
#[test]
fn a_restored_snapshot_continues_bit_for_bit_through_resets() {
    for task in ["walker", "humanoid-walk"] {
        let cfg = EnvConfig {
            task: task.into(),
            action_repeat: 2,
            dead_end: dead_end(20, None),
            reward_in_obs: false,
        };
        let (body, _) = cfg.tasks().unwrap();
        let model = bsp_env::load_model(body, &bsp_env::model_dir()).unwrap();
        let mut a = cfg.build(model.clone(), 3).unwrap();
        let mut r = RandomState::new(11);
        a.reset(None).unwrap();
        let act = a.spec().act_dim;
        for _ in 0..137 {
            if a.step(&random_actions(&mut r, act)).unwrap().done() {
                a.reset(None).unwrap();
            }
        }
        let snap = a.snapshot().unwrap();
        let json = serde_json::to_string(&snap).unwrap();
        let mut b = cfg.build(model, 99).unwrap();
        b.reset(None).unwrap();
        b.restore(&serde_json::from_str(&json).unwrap()).unwrap();
        let mut resets = 0;
        for _ in 0..1200 {
            let x = random_actions(&mut r, act);
            let (ta, tb) = (a.step(&x).unwrap(), b.step(&x).unwrap());
            assert_eq!(ta.obs, tb.obs, "{task}");
            assert_eq!(ta.reward.to_bits(), tb.reward.to_bits(), "{task}");
            assert_eq!(ta.info, tb.info, "{task}");
            if ta.done() {
                resets += 1;
                assert_eq!(a.reset(None).unwrap().obs, b.reset(None).unwrap().obs);
            }
        }
        assert!(
            resets >= 1,
            "{task}: no episode ended, so no reset was compared"
        );
        let mut plain = EnvConfig {
            task: task.into(),
            ..EnvConfig::default()
        };
        plain.dead_end.enabled = false;
        let mut c = plain
            .build(bsp_env::load_model(body, &bsp_env::model_dir()).unwrap(), 1)
            .unwrap();
        let err = c.restore(&snap).unwrap_err().to_string();
        assert!(err.contains("checkpointed environment"), "{task}: {err}");
    }
}
