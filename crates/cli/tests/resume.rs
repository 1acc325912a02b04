//! Runs killed at random points and resumed: `bsp train`, `bsp finetune` and `bsp pretrain` are SIGKILLed (and
//! once SIGTERMed) several times at pseudo-random moments, resumed with `--resume` each time, and must end with the
//! same metrics (wall-clock fields aside), evaluations and weights as one uninterrupted run.
#[allow(dead_code)]
mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_bsp")
}

fn spawn(args: &[String]) -> Child {
    Command::new(exe())
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run bsp")
}

/// Runs `args` to the end; returns how long it took.
fn finish(args: &[String]) -> Duration {
    let start = Instant::now();
    let o = Command::new(exe()).args(args).output().expect("run bsp");
    assert!(
        o.status.success(),
        "bsp {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    start.elapsed()
}

/// A small deterministic stream of kill points, different per test.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn lines(path: &Path) -> usize {
    std::fs::read_to_string(path).map_or(0, |t| t.lines().count())
}

/// Starts `fresh`, then kills and resumes it `kills` times, the third kill a SIGTERM (which must end it with 130
/// after a checkpoint), and lets the last resume finish. Each kill point is pseudo-random but inside the run: after
/// 1-2 more lines of `log` (updates or rounds) than the last kill saw, plus up to `jitter` more. Returns how many
/// kills hit a live process.
fn run_interrupted(
    fresh: &[String],
    resume: &[String],
    kills: usize,
    rng: &mut Lcg,
    log: &Path,
    jitter: Duration,
) -> usize {
    let mut live = 0;
    let mut args = fresh.to_vec();
    let mut seen = 0;
    for k in 0..kills {
        let mut child = spawn(&args);
        let target = seen + 1 + (rng.next() * 2.0) as usize;
        let extra = jitter.mul_f64(rng.next());
        let mut reached: Option<Instant> = None;
        let mut done = None;
        loop {
            if let Some(s) = child.try_wait().unwrap() {
                done = Some(s);
                break;
            }
            if reached.is_none() && lines(log) >= target {
                reached = Some(Instant::now());
            }
            if reached.is_some_and(|t| t.elapsed() >= extra) {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        seen = lines(log);
        if let Some(status) = done {
            // It ended before the kill: only a finished run may do that.
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            assert!(status.success(), "{args:?} failed: {err}");
            return live;
        }
        live += 1;
        if k == 2 {
            common::sigterm(&child.id().to_string());
            let status = child.wait().unwrap();
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            assert_eq!(status.code(), Some(130), "SIGTERM: {err}");
            assert!(err.contains("--resume"), "{err}");
        } else {
            child.kill().unwrap();
            child.wait().unwrap();
        }
        args = resume.to_vec();
    }
    finish(&args);
    live
}

/// Runs `fresh(a)` uninterrupted, then `fresh(b)` killed four times and resumed (`bsp <kind> --resume b` with
/// `extra`), with kill jitter up to 1/`jitter_div` of the uninterrupted run's time; requires three kills to hit a
/// live process.
fn reference_and_killed(
    kind: &str,
    fresh: &dyn Fn(&Path) -> Vec<String>,
    a: &Path,
    b: &Path,
    extra: &[&str],
    rng: &mut Lcg,
    jitter_div: u32,
) {
    let whole = finish(&fresh(a));
    let mut resume = strings(&[kind, "--resume", b.to_str().unwrap(), "--log"]);
    resume.extend(strings(extra));
    let live = run_interrupted(
        &fresh(b),
        &resume,
        4,
        rng,
        &b.join("metrics.jsonl"),
        whole / jitter_div,
    );
    assert!(
        live >= 3,
        "only {live} kills hit a running bsp {kind}: the runs are too short for the test"
    );
}

/// Two pretraining runs are one: the same metrics (wall clock aside) and DPT weights.
fn same_pretraining(a: &Path, b: &Path) {
    assert_eq!(
        metrics(&a.join("metrics.jsonl")),
        metrics(&b.join("metrics.jsonl"))
    );
    same_tensors(
        &a.join("dpt/model.safetensors"),
        &b.join("dpt/model.safetensors"),
    );
}

/// Metrics lines with the wall-clock fields taken out.
fn metrics(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            for k in [
                "sps",
                "collect_seconds",
                "update_seconds",
                "plan_seconds",
                "seconds",
            ] {
                o.remove(k);
            }
            if let Some(a) = o.get_mut("agent").and_then(|a| a.as_object_mut()) {
                for k in ["sps", "collect_seconds", "update_seconds"] {
                    a.remove(k);
                }
            }
            v
        })
        .collect()
}

/// Every tensor of two safetensors files, by name, bit for bit.
fn same_tensors(a: &Path, b: &Path) {
    let (x, y) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    let (x, y) = (
        safetensors::SafeTensors::deserialize(&x).unwrap(),
        safetensors::SafeTensors::deserialize(&y).unwrap(),
    );
    let mut names = x.names();
    names.sort();
    let mut other = y.names();
    other.sort();
    assert_eq!(names, other, "{}", a.display());
    for n in names {
        assert_eq!(
            x.tensor(n).unwrap().data(),
            y.tensor(n).unwrap().data(),
            "{n} of {} differs",
            a.display()
        );
    }
}

/// Two run directories with the same metrics (wall-clock fields aside), evaluations and final weights.
fn same_run(x: &Path, y: &Path) {
    assert_eq!(
        metrics(&x.join("metrics.jsonl")),
        metrics(&y.join("metrics.jsonl")),
        "{}",
        y.display()
    );
    assert_eq!(
        std::fs::read_to_string(x.join("eval.csv")).unwrap(),
        std::fs::read_to_string(y.join("eval.csv")).unwrap()
    );
    same_tensors(
        &x.join("checkpoints/final/model.safetensors"),
        &y.join("checkpoints/final/model.safetensors"),
    );
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bsp-resume-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn with_sets(mut a: Vec<String>, sets: &[&str]) -> Vec<String> {
    for s in sets {
        a.extend(["--set".to_string(), s.to_string()]);
    }
    a
}

/// A fresh run's command line: `bsp HEAD.. --log --checkpoint-every 0 --out DIR` (`pretrain` checkpoints every
/// round) with SETS.
fn command(head: &[&str], sets: &[&str], dir: &Path) -> Vec<String> {
    let mut v = strings(head);
    v.push("--log".into());
    if head[0] != "pretrain" {
        v.extend(strings(&["--checkpoint-every", "0"]));
    }
    v.extend(strings(&["--out", dir.to_str().unwrap()]));
    with_sets(v, sets)
}

/// A small pretraining run on walker in `dir`, finished (the fine-tuning tests' backbone).
fn small_pretraining(dir: &Path) {
    finish(&command(
        &["pretrain", "--body", "walker"],
        &pretrain_small(),
        dir,
    ));
}

/// [`reference_and_killed`] of the run `command(head, sets, _)` in `root/NAME-a` (uninterrupted) and `root/NAME-b`
/// (killed and resumed); returns the two directories.
fn killed_pair(
    root: &Path,
    name: &str,
    head: &[&str],
    sets: &[&str],
    rng: &mut Lcg,
) -> (PathBuf, PathBuf) {
    let (a, b) = (
        root.join(format!("{name}-a")),
        root.join(format!("{name}-b")),
    );
    let fresh = |d: &Path| command(head, sets, d);
    let (extra, jitter): (&[&str], u32) = if head[0] == "pretrain" {
        (&[], 10)
    } else {
        (&["--checkpoint-every", "0"], 20)
    };
    reference_and_killed(head[0], &fresh, &a, &b, extra, rng, jitter);
    (a, b)
}

const PPO_SMALL: [&str; 7] = [
    "total_steps=16384",
    "ppo.n_envs=2",
    "ppo.n_steps=256",
    "ppo.minibatch_size=256",
    "ppo.epochs=2",
    "eval.episodes=1",
    "eval.every=2048",
];

#[test]
fn train_and_finetune_resume_bit_identically_after_kills() {
    let root = tmp("ppo");
    let mut rng = Lcg(7);
    // bsp train (MLP actor).
    let walker = ["train", "--task", "walker-stand"];
    let (a, b) = killed_pair(&root, "train", &walker, &PPO_SMALL, &mut rng);
    // bsp finetune (DPT actor with its history) from a small pretraining run.
    let pre = root.join("pretrain");
    small_pretraining(&pre);
    let head = [
        "finetune",
        "--task",
        "walker-stand",
        "--init",
        pre.to_str().unwrap(),
    ];
    let sets = [&PPO_SMALL[..], &["actor.history=4", "total_steps=8192"]].concat();
    let (fa, fb) = killed_pair(&root, "ft", &head, &sets, &mut rng);
    for (x, y) in [(&a, &b), (&fa, &fb)] {
        same_run(x, y);
        assert_eq!(
            std::fs::read_to_string(x.join("checkpoints/final/normalizer.json")).unwrap(),
            std::fs::read_to_string(y.join("checkpoints/final/normalizer.json")).unwrap()
        );
        // At most the last two step checkpoints are kept.
        let steps = std::fs::read_dir(y.join("checkpoints"))
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("step-"))
            .count();
        assert!(steps <= 2, "{steps} step checkpoints kept");
    }
    let _ = std::fs::remove_dir_all(&root);
}

const SAC_SMALL: [&str; 9] = [
    "total_steps=2000",
    "sac.learning_starts=100",
    "sac.batch_size=32",
    "sac.log_every=100",
    "actor.mlp.hidden=[32, 32]",
    "critic.hidden=[32, 32]",
    "actor.history=4",
    "eval.episodes=1",
    "eval.every=500",
];

/// SAC's state (networks, Adam moments, temperature, the replay buffer with its DPT features, every stream, both
/// vector envs; the body model's pool, reward model and training) survives kills: `bsp train --algo sac` (also
/// with stage 1's data and body model), `bsp finetune --algo sac` (the frozen DPT actor) and
/// `bsp finetune --algo ddpg` (its target actor, one critic) end as one uninterrupted run.
#[test]
fn sac_train_and_finetune_resume_bit_identically_after_kills() {
    let root = tmp("sac");
    let mut rng = Lcg(11);
    let pre = root.join("pretrain");
    small_pretraining(&pre);
    let mut pairs = Vec::new();
    let model = format!("finetune.model={:?}", pre.display().to_string());
    let replay = format!("finetune.replay_init={:?}", pre.display().to_string());
    let pre = pre.display();
    let train = "train --algo sac --task walker-stand";
    for (name, head) in [
        ("train", train.to_string()),
        // Stage 1's data in the replay and its DPT as a body model (two-step rollouts, kept training).
        (
            "train-model",
            format!(
                "{train} --set sac.obs_norm=true --set {model} --set {replay} --set finetune.model_every=150 \
                 --set finetune.model_rollouts=64 --set finetune.model_horizon=2 --set finetune.model_lr=1e-3 \
                 --set finetune.model_updates=2"
            ),
        ),
        (
            "finetune",
            format!("finetune --algo sac --task walker-stand --init {pre}"),
        ),
        (
            "finetune-ddpg",
            format!("finetune --algo ddpg --task walker-stand --init {pre}"),
        ),
    ] {
        let head = common::argv(&head);
        let head: Vec<&str> = head.iter().map(String::as_str).collect();
        pairs.push(killed_pair(&root, name, &head, &SAC_SMALL, &mut rng));
    }
    for (x, y) in &pairs {
        same_run(x, y);
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// TD-MPC2's state (six networks and their targets, seven Adam states, the running scale, the replay's episodes
/// and the one in progress, the planner's warm start, every stream, both vector envs) survives kills.
#[test]
fn tdmpc2_train_resumes_bit_identically_after_kills() {
    let root = tmp("tdmpc2");
    let mut rng = Lcg(13);
    let head = ["train", "--algo", "tdmpc2", "--task", "walker-stand"];
    let sets: Vec<&str> = [
        "total_steps=3000",
        "tdmpc2.seed_steps=200",
        "tdmpc2.num_q=3",
    ]
    .into_iter()
    .chain(bsp_agents::tdmpc2::TINY)
    .chain([
        "tdmpc2.log_every=50",
        "eval.episodes=1",
        "eval.every=1000",
        "seed=2",
    ])
    .collect();
    let (a, b) = killed_pair(&root, "train", &head, &sets, &mut rng);
    same_run(&a, &b);
    let _ = std::fs::remove_dir_all(&root);
}

/// The tests' small pretraining, 8 rounds.
fn pretrain_small() -> Vec<&'static str> {
    let mut v = common::SMALL_PRETRAIN.to_vec();
    v.push("rounds=8");
    v
}

#[test]
fn pretrain_resumes_bit_identically_after_kills() {
    let root = tmp("pretrain");
    let mut rng = Lcg(11);
    let head = ["pretrain", "--body", "walker"];
    let (a, b) = killed_pair(&root, "pretrain", &head, &pretrain_small(), &mut rng);
    same_pretraining(&a, &b);
    let _ = std::fs::remove_dir_all(&root);
}

/// The kept checkpoints `prefix*` of run `dir`, oldest first.
fn kept(dir: &Path, prefix: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join("checkpoints"))
        .map(|it| {
            it.flatten()
                .map(|e| e.path())
                .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Starts `args` and stops it with SIGTERM once it keeps two checkpoints `prefix*` (it checkpoints and exits 130).
fn stop_after_two(args: &[String], dir: &Path, prefix: &str) {
    let mut child = spawn(args);
    while kept(dir, prefix).len() < 2 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "{args:?} ended before its second checkpoint"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    assert_eq!(child.wait().unwrap().code(), Some(130));
    assert_eq!(kept(dir, prefix).len(), 2);
}

/// Overwrites 64 bytes in the middle of `path` with 0xFF (a NaN in any float tensor there).
fn flip_block(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid..mid + 64].fill(0xFF);
    std::fs::write(path, bytes).unwrap();
}

/// The largest file under `dir` (the weights or the buffer: what a flipped block most likely hits).
fn largest_file(dir: &Path) -> PathBuf {
    let mut best = (0, PathBuf::new());
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let n = e.metadata().unwrap().len();
                if n > best.0 && !p.ends_with("checksums.json") {
                    best = (n, p);
                }
            }
        }
    }
    best.1
}

/// Issue 41 item 7: a flipped block in the newest checkpoint is told apart from a diverged run by its checksums;
/// `--resume` warns, naming the damaged file, resumes from the older kept checkpoint and ends bit-identical to the
/// uninterrupted run (`bsp train` and `bsp pretrain`); with every kept checkpoint damaged it refuses, naming them.
#[test]
fn a_damaged_checkpoint_is_named_and_resume_falls_back_to_the_older_one() {
    let root = tmp("damaged");
    let fresh = |d: &Path| command(&["train", "--task", "walker-stand"], &PPO_SMALL, d);
    let resume = |d: &Path, kind: &str| {
        Command::new(exe())
            .args([kind, "--resume", d.to_str().unwrap(), "--log"])
            .output()
            .unwrap()
    };
    let (a, b, c) = (root.join("a"), root.join("b"), root.join("c"));
    finish(&fresh(&a));
    stop_after_two(&fresh(&b), &b, "step-");
    let newest = kept(&b, "step-").pop().unwrap();
    let weights = newest.join("model.safetensors");
    flip_block(&weights);
    let o = resume(&b, "train");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("is damaged")
            && err.contains(&weights.display().to_string())
            && err.contains("older kept checkpoint")
            && !err.contains("diverged"),
        "{err}"
    );
    same_run(&a, &b);
    // Both kept checkpoints damaged: refused as damage, each named.
    stop_after_two(&fresh(&c), &c, "step-");
    let both = kept(&c, "step-");
    for k in &both {
        flip_block(&k.join("model.safetensors"));
    }
    let o = resume(&c, "train");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("every kept checkpoint is damaged")
            && both.iter().all(|k| err.contains(&k.display().to_string()))
            && !err.contains("diverged"),
        "{err}"
    );
    // bsp pretrain: its round checkpoints, the file `latest` names damaged.
    let (pa, pb) = (root.join("pa"), root.join("pb"));
    let fresh_pre = |d: &Path| command(&["pretrain", "--body", "walker"], &pretrain_small(), d);
    finish(&fresh_pre(&pa));
    stop_after_two(&fresh_pre(&pb), &pb, "round-");
    let newest = kept(&pb, "round-").pop().unwrap();
    let hit = largest_file(&newest);
    flip_block(&hit);
    let o = resume(&pb, "pretrain");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("is damaged") && err.contains(&hit.display().to_string()),
        "{err}"
    );
    same_pretraining(&pa, &pb);
    let _ = std::fs::remove_dir_all(&root);
}
