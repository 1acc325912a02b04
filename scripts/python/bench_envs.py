"""Env steps per second from Python: bsp's environments (bsp_gym, the Rust port) against Python dm_control through
shimmy (DmControlCompatibilityV0), same task, same uniform random actions, one process, one thread, rounds
alternating so that drift on this machine hits both alike. Writes JSON with each round and the ratio of medians.

    .cache/sb3-venv/bin/python scripts/python/bench_envs.py --out results/bench-python-env/bench.json
"""

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym
import numpy as np
from dm_control import suite
from shimmy.dm_control_compatibility import DmControlCompatibilityV0

import bsp_gym


def run(env, steps, seed):
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    acts = rng.uniform(low, high, size=(steps, low.shape[0]))
    env.reset(seed=seed)
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="walker-walk,humanoid-run")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out")
    a = p.parse_args()
    out = {"command": "python scripts/python/bench_envs.py " + " ".join(
        f"--{k} {v}" for k, v in [("tasks", a.tasks), ("steps", a.steps), ("rounds", a.rounds)]),
        "machine": platform.processor() or platform.machine(), "tasks": {}}
    for task in a.tasks.split(","):
        domain, name = task.split("-")
        bsp = bsp_gym.BspEnv(task)
        dmc = DmControlCompatibilityV0(suite.load(domain, name, task_kwargs={"random": 0}))
        rows = {"bsp_gym": [], "dm_control_shimmy": []}
        for r in range(a.rounds):
            rows["bsp_gym"].append(run(bsp, a.steps, r))
            rows["dm_control_shimmy"].append(run(dmc, a.steps, r))
        med = {k: statistics.median(v) for k, v in rows.items()}
        out["tasks"][task] = {"steps_per_s": rows, "median": med,
                              "ratio": med["bsp_gym"] / med["dm_control_shimmy"]}
        print(f"{task}: bsp_gym {med['bsp_gym']:.0f} steps/s, dm_control via shimmy "
              f"{med['dm_control_shimmy']:.0f} steps/s: {out['tasks'][task]['ratio']:.2f}x")
    if a.out:
        os.makedirs(os.path.dirname(a.out), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
