//! Playground's tasks against the `playground` 0.2.0 package itself (MJX 3.17.0 on JAX, CPU, float64), from
//! `scripts/reference/playground_reference.py`; `scripts/test.sh` makes Playground's venv and the data first.
//!
//! MJX-JAX and MuJoCo C are two implementations of the same physics, so only what is a function of the state alone
//! is compared tightly (observations and rewards of identical states); resets are compared in distribution where
//! Playground draws from JAX's RNG, and exactly where it draws nothing (the humanoid); trajectories are measured
//! against the horizon and held to what was measured (docs/playground.md has the table).
use bsp_env::{Body, ControlEnv, Env, TaskId};
use std::path::PathBuf;

mod common;

fn reference_dir() -> PathBuf {
    common::reference_dir(
        "BSP_PLAYGROUND_REFERENCE_DIR",
        env!("BSP_DEFAULT_PLAYGROUND_REFERENCE_DIR"),
        "Playground",
        "python3 scripts/setup.py --playground-venv && .cache/playground-venv/bin/python \
         scripts/reference/playground_reference.py all --out .cache/playground-reference",
    )
}

fn jsonl(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

use common::max_diff;

/// Observations and rewards of one state, computed by MJX (float64) and by MuJoCo C: forward kinematics, the
/// centre-of-mass velocity sensor and the reward arithmetic, all float64. Measured: at most 3.6e-15 (obs) and
/// 1.1e-16 (reward) over the 7 tasks' 700 states; the tolerance leaves room for other CPUs' libm.
const STATE_TOL: f64 = 1e-12;

#[test]
fn observations_and_rewards_of_identical_states_match_playground() {
    let dir = reference_dir();
    let mut seen = Vec::new();
    for task in TaskId::PLAYGROUND {
        let lines = jsonl(&dir.join(format!("states-{task}.jsonl")));
        assert_eq!(lines.len(), 100, "{task}: states");
        let mut env = ControlEnv::new(task, 0).unwrap();
        let rewarder = task.build(env.physics().model()).unwrap();
        let (mut obs_err, mut reward_err) = (0.0_f64, 0.0_f64);
        for (i, l) in lines.iter().enumerate() {
            let reset = env
                .reset_to_state(&floats(&l["qpos"]), &floats(&l["qvel"]))
                .unwrap();
            let what = format!("{task} state {i}");
            obs_err = obs_err.max(max_diff(&reset.obs, &floats(&l["obs"]), &what));
            env.physics_mut()
                .data_mut()
                .ctrl_mut()
                .copy_from_slice(&floats(&l["ctrl"]));
            let r = rewarder.reward(env.physics());
            reward_err = reward_err.max((r - l["reward"].as_f64().unwrap()).abs());
        }
        assert!(
            obs_err <= STATE_TOL,
            "{task}: observations off by {obs_err:e}"
        );
        assert!(
            reward_err <= STATE_TOL,
            "{task}: rewards off by {reward_err:e}"
        );
        seen.push(format!("{task}: obs {obs_err:.1e} reward {reward_err:.1e}"));
    }
    eprintln!("{}", seen.join("\n"));
}

/// Per coordinate of 1000 resets each: the two means within `z` standard errors of their difference, the two
/// standard deviations within 10% of each other (or both exactly 0).
fn same_distribution(ours: &[Vec<f64>], theirs: &[Vec<f64>], z: f64, what: &str) {
    let stats = |rows: &[Vec<f64>], j: usize| {
        let n = rows.len() as f64;
        let mean = rows.iter().map(|r| r[j]).sum::<f64>() / n;
        let var = rows.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (mean, var.sqrt(), n)
    };
    for j in 0..theirs[0].len() {
        let (m1, s1, n1) = stats(ours, j);
        let (m2, s2, n2) = stats(theirs, j);
        if s1 == 0.0 || s2 == 0.0 {
            assert!(
                s1 == s2 && (m1 - m2).abs() <= 1e-12,
                "{what}[{j}]: bsp {m1} +- {s1}, Playground {m2} +- {s2}"
            );
            continue;
        }
        let se = (s1 * s1 / n1 + s2 * s2 / n2).sqrt();
        assert!(
            (m1 - m2).abs() <= z * se,
            "{what}[{j}]: means {m1} vs {m2}, {:.1} standard errors apart",
            (m1 - m2).abs() / se
        );
        assert!(
            (s1 / s2 - 1.0).abs() <= 0.1,
            "{what}[{j}]: standard deviations {s1} vs {s2}"
        );
    }
}

fn rows(v: &serde_json::Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(floats).collect()
}

#[test]
fn resets_match_playground_in_distribution_and_the_humanoid_exactly() {
    let dir = reference_dir();
    for body in [Body::Walker, Body::Humanoid, Body::Cheetah] {
        let text = std::fs::read_to_string(dir.join(format!("resets-{body}.json"))).unwrap();
        let r: serde_json::Value = serde_json::from_str(&text).unwrap();
        let task: TaskId = r["task"].as_str().unwrap().parse().unwrap();
        let (qpos, qvel, obs) = (rows(&r["qpos"]), rows(&r["qvel"]), rows(&r["obs"]));
        assert_eq!(qpos.len(), 1000, "{task}: resets");
        let mut env = ControlEnv::new(task, 0).unwrap();
        let mut ours = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..qpos.len() {
            let reset = env.reset(None).unwrap();
            ours.0.push(env.physics().data().qpos().to_vec());
            ours.1.push(env.physics().data().qvel().to_vec());
            ours.2.push(reset.obs);
        }
        if body == Body::Humanoid {
            // No randomisation: every reset is the model's default pose at rest, in both.
            for i in 0..qpos.len() {
                let what = format!("{task} reset {i}");
                assert_eq!(ours.0[i], qpos[i], "{what}: qpos");
                assert_eq!(ours.1[i], qvel[i], "{what}: qvel");
                let d = max_diff(&ours.2[i], &obs[i], &what);
                assert!(d <= STATE_TOL, "{what}: observation off by {d:e}");
            }
        } else {
            // The cheetah's resets settle for 200 physics steps: its state and observation are compared after them.
            same_distribution(&ours.0, &qpos, 4.5, &format!("{task} reset qpos"));
            same_distribution(&ours.1, &qvel, 4.5, &format!("{task} reset qvel"));
            same_distribution(&ours.2, &obs, 4.5, &format!("{task} reset obs"));
        }
    }
}

/// Error against horizon of one trace: the largest |obs difference| and |reward difference| up to each step.
struct Horizon {
    obs: Vec<f64>,
    reward: Vec<f64>,
    /// Contacts in bsp's simulation at each step.
    contacts: Vec<usize>,
}

impl Horizon {
    /// The first step whose observation is off by more than `tol`, if any.
    fn first_over(&self, tol: f64) -> Option<usize> {
        self.obs.iter().position(|&d| d > tol).map(|i| i + 1)
    }
}

fn replay(task: TaskId) -> Horizon {
    let lines = jsonl(&reference_dir().join(format!("trace-{task}.jsonl")));
    assert_eq!(
        lines.len(),
        1001,
        "{task}: a trace is a reset and 1000 steps"
    );
    let head = &lines[0];
    let mut env = ControlEnv::new(task, 0).unwrap();
    let reset = env
        .reset_to_state(&floats(&head["qpos"]), &floats(&head["qvel"]))
        .unwrap();
    // The cheetah's settling steps leave a solver warm start; the trace carries it.
    env.physics_mut()
        .data_mut()
        .qacc_warmstart_mut()
        .copy_from_slice(&floats(&head["qacc_warmstart"]));
    let d = max_diff(&reset.obs, &floats(&head["obs"]), "reset obs");
    assert!(d <= STATE_TOL, "{task}: reset observation off by {d:e}");
    let (mut obs, mut reward, mut contacts) = (Vec::new(), Vec::new(), Vec::new());
    let (mut o, mut r) = (0.0_f64, 0.0_f64);
    for (t, l) in lines[1..].iter().enumerate() {
        assert_eq!(
            l["done"].as_f64(),
            Some(0.0),
            "{task} step {t}: Playground ended"
        );
        let step = env.step(&floats(&l["action"])).unwrap();
        o = o.max(max_diff(&step.obs, &floats(&l["obs"]), "obs"));
        r = r.max((step.reward - l["reward"].as_f64().unwrap()).abs());
        obs.push(o);
        reward.push(r);
        contacts.push(env.physics().data().ffi().ncon as usize);
        assert_eq!(step.truncated, t == 999, "{task} step {t}: the time limit");
    }
    Horizon {
        obs,
        reward,
        contacts,
    }
}

/// How far a trajectory may be from Playground's while they agree. Measured (float64 MJX): at most 1.1e-12 (walker),
/// 9.6e-14 (humanoid) and 6.9e-13 (cheetah, over all 1000 steps).
const TRACE_TOL: f64 = 1e-10;

/// Each trace agrees with Playground's for as long as measured: the cheetah for all 1000 steps, walker and humanoid
/// until they first touch the floor (steps 15 and 5 of these traces). Then they part; for the walker because
/// Playground's 2 solver iterations stop short of convergence in two different solver implementations
/// (`scripts/reference/playground_solver.py`: run to convergence, C and MJX stay within 2.6e-12 for 60 steps);
/// the humanoid's parting is measured, its cause not isolated (docs/playground.md).
#[test]
fn trajectories_under_fixed_actions_follow_playground() {
    let mut table =
        vec!["task: max |obs diff| (|reward diff|) up to step 1 / 10 / 100 / 1000".to_string()];
    for task in TaskId::PLAYGROUND {
        let h = replay(task);
        let at = |k: usize| format!("{:.1e} ({:.1e})", h.obs[k - 1], h.reward[k - 1]);
        let first = h.first_over(1e-6);
        let first_contact = h.contacts.iter().position(|&c| c > 0).map(|i| i + 1);
        // The steps before the first contact of any physics substep (the humanoid's first touches the floor inside
        // step 5 and is gone by its end; the walker's at step 15).
        let agree = match task.body().robot() {
            Body::Cheetah => 1000,
            Body::Walker => 14,
            _ => 4,
        };
        assert!(
            h.obs[agree - 1] <= TRACE_TOL && h.reward[agree - 1] <= TRACE_TOL,
            "{task}: off by {:e} (obs) and {:e} (reward) within the first {agree} steps",
            h.obs[agree - 1],
            h.reward[agree - 1]
        );
        table.push(format!(
            "{task}: {} / {} / {} / {}; first over 1e-6 at step {first:?}, first contact at a step's end at step {first_contact:?}",
            at(1),
            at(10),
            at(100),
            at(1000)
        ));
    }
    eprintln!("{}", table.join("\n"));
}
