#!/usr/bin/env python3
"""Reference data from Python dm_control 1.0.50 (mujoco 3.17.0) for bsp's parity tests and speed benchmark.

Run inside the reference venv that `python3 scripts/setup.py --venv` creates (`.cache/venv/bin/python`).

  traces --out DIR        one trace per task and action range (inside [-1, 1] and beyond it), full episodes
  resets --out FILE       post-reset qpos/qvel/obs for several seeds, first and second episode of one env
  all --out DIR           both, skipped when DIR already holds them from this same script
  serve --task T ...      the benchmark workload block by block: prints `ready`, then answers each `run K` line
                          with the seconds the next K steps of `env.step` took (`bsp bench env --vs-dm-control`)

Trace format (JSON lines): first `{"task", "seed", "qpos", "qvel", "obs"}` (the environment's seed, the state right
after `reset()` and its observation flattened in dm_control's order), then one `{"action", "reward", "obs"}` per
step.
"""
import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

TASKS = ["walker-stand", "walker-walk", "walker-run", "humanoid-stand", "humanoid-walk", "humanoid-run", "cheetah-run"]
# Action ranges of the traces: inside the control range, and beyond it (MuJoCo clamps the force, while the
# humanoid's small_control reward reads the raw control).
ACTION_SCALES = {"in": 1.0, "out": 2.0}
RESET_SEEDS = [0, 1, 2, 7, 42, 1234, 99999, 4294967295]


def load(task, seed):
    domain, name = task.split("-")
    return suite.load(domain, name, task_kwargs={"random": seed})


def flat(obs):
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def state(env):
    d = env.physics.data
    return d.qpos.tolist(), d.qvel.tolist()


def actions_for(nu, steps, seed, scale):
    """The workload's actions: uniform in [-scale, scale], drawn row by row from RandomState(seed)."""
    return np.random.RandomState(seed).uniform(-scale, scale, size=(steps, nu))


def write_trace(task, scale_name, seed, path):
    env = load(task, seed)
    ts = env.reset()
    qpos, qvel = state(env)
    nu = env.action_spec().shape[0]
    actions = actions_for(nu, 1000, seed + 1000, ACTION_SCALES[scale_name])
    lines = [json.dumps({"task": task, "seed": seed, "qpos": qpos, "qvel": qvel,
                         "obs": flat(ts.observation).tolist()})]
    for a in actions:
        ts = env.step(a)
        lines.append(json.dumps({"action": a.tolist(), "reward": float(ts.reward), "obs": flat(ts.observation).tolist()}))
    assert ts.last(), f"{task}: episode did not end after 1000 steps"
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def cmd_traces(out, seed=0):
    out.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        for scale_name in ACTION_SCALES:
            write_trace(task, scale_name, seed, out / f"{task}-{scale_name}.jsonl")


def cmd_resets(path):
    lines = []
    for task in TASKS:
        for seed in RESET_SEEDS:
            env = load(task, seed)
            for episode in (1, 2):
                ts = env.reset()
                qpos, qvel = state(env)
                lines.append(json.dumps({"task": task, "seed": seed, "episode": episode, "qpos": qpos, "qvel": qvel,
                                         "obs": flat(ts.observation).tolist()}))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def cmd_all(out):
    stamp = out / "stamp.txt"
    me = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    if stamp.is_file() and stamp.read_text().strip() == me:
        print(f"reference data in {out} is up to date")
        return
    t0 = time.time()
    cmd_traces(out / "traces")
    cmd_resets(out / "resets.jsonl")
    stamp.write_text(me + "\n")
    print(f"reference data written to {out} in {time.time() - t0:.1f} s")


def cmd_serve(task, steps, seed):
    """Steps the benchmark workload in blocks on request, so the caller can interleave it with its own."""
    env = load(task, seed)
    nu = env.action_spec().shape[0]
    actions = actions_for(nu, steps, seed, 1.0)
    env.reset()
    i = 0
    print("ready", flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        k = int(cmd[1])
        block = actions[i:i + k]
        i += k
        t0 = time.perf_counter()
        for a in block:
            ts = env.step(a)
            if ts.last():
                env.reset()
        print(f"{time.perf_counter() - t0:.9f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("traces"); p.add_argument("--out", type=Path, required=True); p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("resets"); p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("all"); p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("serve")
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.cmd == "traces":
        cmd_traces(args.out, args.seed)
    elif args.cmd == "resets":
        cmd_resets(args.out)
    elif args.cmd == "all":
        cmd_all(args.out)
    else:
        cmd_serve(args.task, args.steps, args.seed)


if __name__ == "__main__":
    sys.exit(main())
