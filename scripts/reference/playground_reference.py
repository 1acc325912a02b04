#!/usr/bin/env python3
"""Reference data from MuJoCo Playground 0.2.0 (MJX 3.17.0 on JAX, CPU, float64) for bsp's Playground parity tests.

Run inside Playground's venv that `python3 scripts/setup.py --playground-venv` creates
(`.cache/playground-venv/bin/python`). Every environment is Playground's own (`registry.load(name,
config_overrides={"impl": "jax"})`), jit-compiled, with `jax_enable_x64` so that its arithmetic is float64 like
MuJoCo C's: the differences the tests measure are then the implementations', not float32 rounding.

  all --out DIR    the three kinds of data below for Playground's walker (stand, walk, run), humanoid (stand, walk,
                   run) and cheetah-run, skipped when DIR already holds them from this same script

`states-<task>.jsonl`: one line per state `{"qpos", "qvel", "ctrl", "obs", "reward"}`: every 10th state of the trace
below, each put back into a fresh `mjx.Data` (qpos, qvel, and the next action as ctrl), `mjx.forward`, then the task's
own `_get_obs` and `_get_reward` (the reward of the action `ctrl`).

`resets-<body>.json`: `{"task", "qpos": [[...]], "qvel": [[...]], "obs": [[...]]}`, the states of 1000 resets
`env.reset(key)` for keys `jax.random.split(PRNGKey(0), 1000)`.

`trace-<task>.jsonl`: first `{"task", "qpos", "qvel", "qacc_warmstart", "obs"}` (the state after
`env.reset(PRNGKey(1))`), then one `{"action", "reward", "obs", "qpos", "qvel", "done"}` per step for 1000 steps of
actions uniform in [-1, 1] from `np.random.RandomState(7)`, as `env.step` returns them.
"""
import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402
from mujoco_playground import registry  # noqa: E402
from playground_tasks import TASKS  # noqa: E402

# One task per body for the resets (every task of a body resets the same way).
RESET_TASKS = {"walker": "playground-walker-run", "humanoid": "playground-humanoid-run",
               "cheetah": "playground-cheetah-run"}
RESETS = 1000
STEPS = 1000
STATE_EVERY = 10


def load(task):
    return registry.load(TASKS[task], config_overrides={"impl": "jax"})


def as_list(x):
    return np.asarray(x, dtype=np.float64).tolist()


def episode(env, key, actions):
    """The reset state and every step's state under `actions` (one jit-compiled scan)."""
    state = jax.jit(env.reset)(key)

    def body(s, a):
        s = env.step(s, a)
        return s, (s.obs, s.reward, s.data.qpos, s.data.qvel, s.done)

    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, jp.asarray(actions))
    return state, [np.asarray(o) for o in out]


def random_actions(env, seed):
    return np.random.RandomState(seed).uniform(-1.0, 1.0, size=(STEPS, env.action_size))


def write_trace_and_states(task, trace_path, states_path):
    env = load(task)
    actions = random_actions(env, 7)
    state, (obs, reward, qpos, qvel, done) = episode(env, jax.random.PRNGKey(1), actions)
    with open(trace_path, "w") as f:
        f.write(json.dumps({"task": task, "qpos": as_list(state.data.qpos), "qvel": as_list(state.data.qvel),
                            "qacc_warmstart": as_list(state.data.qacc_warmstart), "obs": as_list(state.obs)}) + "\n")
        for t in range(STEPS):
            f.write(json.dumps({"action": as_list(actions[t]), "reward": float(reward[t]), "obs": as_list(obs[t]),
                                "qpos": as_list(qpos[t]), "qvel": as_list(qvel[t]), "done": float(done[t])}) + "\n")

    @jax.jit
    def evaluate(q, v, ctrl):
        data = mjx.make_data(env.mj_model, impl="jax").replace(qpos=q, qvel=v, ctrl=ctrl)
        data = mjx.forward(env.mjx_model, data)
        metrics = {k: jp.zeros(()) for k in ("reward/standing", "reward/upright", "reward/stand",
                                             "reward/small_control", "reward/move")}
        return env._get_obs(data, {}), env._get_reward(data, ctrl, {}, metrics)

    with open(states_path, "w") as f:
        for t in range(0, STEPS, STATE_EVERY):
            # The state the trace reached at step t, with the next step's action as the controls.
            ctrl = actions[t + 1]
            o, r = evaluate(jp.asarray(qpos[t]), jp.asarray(qvel[t]), jp.asarray(ctrl))
            f.write(json.dumps({"qpos": as_list(qpos[t]), "qvel": as_list(qvel[t]), "ctrl": as_list(ctrl),
                                "obs": as_list(o), "reward": float(r)}) + "\n")


def write_resets(task, path):
    env = load(task)
    keys = jax.random.split(jax.random.PRNGKey(0), RESETS)
    states = jax.jit(jax.vmap(env.reset))(keys)
    with open(path, "w") as f:
        json.dump({"task": task, "qpos": as_list(states.data.qpos), "qvel": as_list(states.data.qvel),
                   "obs": as_list(states.obs)}, f)


def cmd_all(out):
    out = Path(out)
    stamp = out / "stamp.txt"
    me = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    if stamp.is_file() and stamp.read_text().strip() == me:
        print(f"{out}: up to date")
        return
    out.mkdir(parents=True, exist_ok=True)
    for body, task in RESET_TASKS.items():
        write_resets(task, out / f"resets-{body}.json")
        print(f"resets of {body}", flush=True)
    for task in TASKS:
        write_trace_and_states(task, out / f"trace-{task}.jsonl", out / f"states-{task}.jsonl")
        print(f"trace and states of {task}", flush=True)
    stamp.write_text(me + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("all")
    a.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.cmd == "all":
        cmd_all(args.out)
    else:
        sys.exit(f"unknown command {args.cmd}")


if __name__ == "__main__":
    main()
