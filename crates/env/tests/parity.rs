//! Parity with Python dm_control 1.0.50 on the same libmujoco 3.17.0: full-episode traces of every task
//! (actions inside and outside [-1, 1]) and seeded resets, from `scripts/reference/dmc_reference.py`.
//! `scripts/test.sh` (the README's test command) generates the reference data before running the tests.
use bsp_env::trace::replay;
use bsp_env::{ControlEnv, Env, TaskId};
use std::path::PathBuf;

mod common;

fn reference_dir() -> PathBuf {
    common::reference_dir(
        "BSP_REFERENCE_DIR",
        env!("BSP_DEFAULT_REFERENCE_DIR"),
        "dm_control",
        ".cache/venv/bin/python scripts/reference/dmc_reference.py all --out .cache/reference",
    )
}

#[test]
fn every_task_replays_dm_control_traces_within_1e9() {
    let dir = reference_dir().join("traces");
    let mut seen = Vec::new();
    for task in TaskId::DM_CONTROL {
        for range in ["in", "out"] {
            let path = dir.join(format!("{task}-{range}.jsonl"));
            let r = replay(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(
                r.steps,
                1000,
                "{}: a trace is a full episode",
                path.display()
            );
            assert!(
                r.episode_end_matches,
                "{}: time limit must truncate at step 1000 exactly",
                path.display()
            );
            assert!(r.max_diff() <= 1e-9, "{}: {r:?}", path.display());
            // The traces carry their seed: the seeded reset reaches dm_control's state exactly.
            assert_eq!(r.reset_state_diff, 0.0, "{}: {r:?}", path.display());
            seen.push(format!(
                "{task}-{range}: obs {:.1e} reward {:.1e}",
                r.max_obs_diff, r.max_reward_diff
            ));
        }
    }
    eprintln!("{}", seen.join("\n"));
}

#[derive(serde::Deserialize)]
struct ResetLine {
    task: String,
    seed: u32,
    episode: u32,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    obs: Vec<f64>,
}

/// How far a humanoid reset may be from dm_control's. dm_control normalises the humanoid's free-joint quaternion
/// (`np.linalg.norm`) and computes its extremities (frame products) through numpy's OpenBLAS, whose kernel is picked
/// by the CPU the reference is made on. bsp follows the kernel an AVX-512 machine picks (left-to-right fused
/// multiply-adds): measured on an AMD EPYC (AVX2), its default kernel puts the reference 1 ulp away in a few
/// components (qpos 1.1e-16, obs 5.6e-17) and `OPENBLAS_CORETYPE=SkylakeX` makes it bit for bit again. Walker and
/// cheetah resets touch no BLAS routine: exact on every machine.
const HUMANOID_ULPS: f64 = 1e-15;

use common::max_diff;

#[test]
fn seeded_resets_match_dm_control() {
    let text = std::fs::read_to_string(reference_dir().join("resets.jsonl")).unwrap();
    let lines: Vec<ResetLine> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(
        lines.len() >= 6 * 2 * 5,
        "expected several seeds per task, got {} resets",
        lines.len()
    );
    let mut env: Option<ControlEnv> = None;
    for line in &lines {
        let task: TaskId = line.task.parse().unwrap();
        let reset = if line.episode == 1 {
            let e = env.insert(ControlEnv::new(task, line.seed).unwrap());
            e.reset(Some(line.seed)).unwrap()
        } else {
            // Later episodes of the same env continue its stream, as dm_control's do.
            env.as_mut().unwrap().reset(None).unwrap()
        };
        let e = env.as_ref().unwrap();
        let what = format!("{} seed {} episode {}", line.task, line.seed, line.episode);
        let tol = if task.body() == bsp_env::Body::Humanoid {
            HUMANOID_ULPS
        } else {
            0.0
        };
        for (name, got, want) in [
            ("qpos", e.physics().data().qpos(), &line.qpos[..]),
            ("qvel", e.physics().data().qvel(), &line.qvel[..]),
            ("obs", &reset.obs[..], &line.obs[..]),
        ] {
            let d = max_diff(got, want, &format!("{name} of {what}"));
            assert!(d <= tol, "{name} of {what}: off by {d:e} (allowed {tol:e})");
        }
    }
}

#[test]
fn a_trace_without_its_seed_replays_from_the_injected_state() {
    // A user's trace may hold only qpos and qvel: the state is injected. Exact where the reset takes no physics
    // step (walker, humanoid); the cheetah's settling steps leave a solver warm start that qpos and qvel do not
    // hold, so there it is close, not exact.
    let dir = reference_dir().join("traces");
    let tmp = std::env::temp_dir().join(format!("bsp-parity-noseed-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    for task in TaskId::DM_CONTROL {
        let text = std::fs::read_to_string(dir.join(format!("{task}-in.jsonl"))).unwrap();
        let (first, rest) = text.split_once('\n').unwrap();
        let mut header: serde_json::Value = serde_json::from_str(first).unwrap();
        assert!(
            header.as_object_mut().unwrap().remove("seed").is_some(),
            "{task}: the reference trace has a seed"
        );
        let path = tmp.join(format!("{task}.jsonl"));
        std::fs::write(&path, format!("{header}\n{rest}")).unwrap();
        let r = replay(&path).unwrap();
        assert_eq!(r.steps, 1000, "{task}");
        assert_eq!(
            r.reset_state_diff, 0.0,
            "{task}: nothing to compare when injected"
        );
        if task.body() == bsp_env::Body::Cheetah {
            assert!(r.max_diff() <= 1e-9, "{task}: {r:?}");
        } else {
            assert!(
                r.max_obs_diff <= 1e-12 && r.reset_obs_diff <= HUMANOID_ULPS,
                "{task}: {r:?}"
            );
        }
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}
