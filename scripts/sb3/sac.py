#!/usr/bin/env python3
"""Stable-Baselines3 SAC on a dm_control task (through shimmy) at SB3's defaults: the live peer of issue 17.

Two modes, run with the venv of scripts/sb3/setup_venv.sh:

  train --task T --seed S --steps N --eval-every E --eval-episodes K --out DIR [--threads 1]
      SB3's SAC("MlpPolicy") with its defaults (256x256, batch 256, one gradient step per env step, lr 3e-4,
      buffer 1M, learning_starts 100, ent_coef "auto"), evaluated at step 0 and every E env steps on K deterministic
      episodes (eval env i seeded 10_000 + 1000 * S + i, one episode each per evaluation). Writes DIR/eval.csv in
      bsp's format (`step,mean,return_0,...`), DIR/metrics.jsonl (env steps per second per 1000 steps),
      DIR/config.json (what ran) and, at the end, DIR/final_eval.json. A run without final_eval.json is started
      again from scratch (SB3 cannot resume bit for bit); its own files are replaced, nothing else in DIR is touched.

  bench --task T --steps N --warmup W [--threads 2] [SAC hyperparameters]
      Times `model.learn` over N env steps after W warm-up steps past learning_starts (updates running) and prints
      one JSON line {"steps", "seconds", "sps", "torch_threads"}, for `bsp bench sac --vs-sb3`.
"""
import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import shimmy  # noqa: E402,F401  (registers the dm_control/ env ids)
import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

gym.register_envs(shimmy)
OWN = ("eval.csv", "metrics.jsonl", "config.json", "final_eval.json")


def make(task, seed):
    domain, name = task.split("-")
    env = gym.make(f"dm_control/{domain}-{name}-v0")
    env = gym.wrappers.FlattenObservation(env)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def evaluate(model, envs):
    returns = []
    for env in envs:
        obs, _ = env.reset()
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


class Log(BaseCallback):
    def __init__(self, out, envs, every):
        super().__init__()
        self.out, self.envs, self.every = out, envs, every
        self.t0, self.s0 = time.time(), 0

    def _on_step(self):
        n = self.num_timesteps
        if n % 1000 == 0:
            now = time.time()
            line = {"step": n, "sps": (n - self.s0) / max(now - self.t0, 1e-9)}
            with open(os.path.join(self.out, "metrics.jsonl"), "a") as f:
                f.write(json.dumps(line) + "\n")
            self.t0, self.s0 = now, n
        if self.every > 0 and n % self.every == 0:
            write_eval(self.out, n, evaluate(self.model, self.envs))
        return True


def write_eval(out, step, returns):
    path = os.path.join(out, "eval.csv")
    if not os.path.exists(path):
        cols = ",".join(f"return_{i}" for i in range(len(returns)))
        with open(path, "w") as f:
            f.write(f"step,mean,{cols}\n")
    with open(path, "a") as f:
        f.write(f"{step},{np.mean(returns):.6f}," + ",".join(f"{r:.6f}" for r in returns) + "\n")


def train(a):
    os.makedirs(a.out, exist_ok=True)
    config = {
        "peer": "stable-baselines3 SAC, MlpPolicy, defaults",
        "sb3": __import__("stable_baselines3").__version__,
        "torch": torch.__version__,
        "task": a.task,
        "seed": a.seed,
        "steps": a.steps,
        "eval_every": a.eval_every,
        "eval_episodes": a.eval_episodes,
        "threads": a.threads,
    }
    cpath = os.path.join(a.out, "config.json")
    if os.path.exists(cpath):
        with open(cpath) as f:
            got = json.load(f)
        if got != config:
            raise SystemExit(f"{a.out} holds a peer run of another configuration ({got}); choose another --out")
        if os.path.exists(os.path.join(a.out, "final_eval.json")):
            print(f"{a.out}: finished earlier, kept")
            return
    for name in OWN:
        p = os.path.join(a.out, name)
        if os.path.exists(p):
            os.remove(p)
    with open(cpath + ".tmp", "w") as f:
        json.dump(config, f, indent=1)
    os.replace(cpath + ".tmp", cpath)
    torch.set_num_threads(a.threads)
    env = make(a.task, a.seed)
    envs = [make(a.task, 10_000 + 1000 * a.seed + i) for i in range(a.eval_episodes)]
    model = SAC("MlpPolicy", env, seed=a.seed, verbose=0)
    write_eval(a.out, 0, evaluate(model, envs))
    t0 = time.time()
    model.learn(total_timesteps=a.steps, callback=Log(a.out, envs, a.eval_every))
    secs = time.time() - t0
    rows = open(os.path.join(a.out, "eval.csv")).read().strip().split("\n")
    last = rows[-1].split(",")
    if int(last[0]) != a.steps:
        returns = evaluate(model, envs)
        write_eval(a.out, a.steps, returns)
    else:
        returns = [float(x) for x in last[2:]]
    final = {"step": a.steps, "returns": returns, "mean": float(np.mean(returns)), "seconds": secs,
             "sps": a.steps / secs}
    p = os.path.join(a.out, "final_eval.json")
    with open(p + ".tmp", "w") as f:
        json.dump(final, f, indent=1)
    os.replace(p + ".tmp", p)
    print(f"final eval at {a.steps} steps: mean return {final['mean']:.1f} ({secs:.0f} s, {final['sps']:.1f} sps)")


def bench(a):
    torch.set_num_threads(a.threads)
    env = make(a.task, a.seed)
    model = SAC("MlpPolicy", env, seed=a.seed, verbose=0, batch_size=a.batch_size, learning_starts=a.learning_starts,
                gradient_steps=a.utd, policy_kwargs={"net_arch": a.hidden})
    model.learn(total_timesteps=a.learning_starts + a.warmup)
    t0 = time.time()
    model.learn(total_timesteps=a.steps, reset_num_timesteps=False)
    secs = time.time() - t0
    print(json.dumps({"steps": a.steps, "seconds": secs, "sps": a.steps / secs,
                      "torch_threads": torch.get_num_threads()}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["train", "bench"])
    ap.add_argument("--task", default="walker-stand")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--out")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--learning-starts", type=int, default=100)
    ap.add_argument("--utd", type=int, default=1)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    a = ap.parse_args()
    if a.mode == "train":
        if not a.out:
            raise SystemExit("train needs --out DIR")
        train(a)
    else:
        bench(a)


if __name__ == "__main__":
    main()
