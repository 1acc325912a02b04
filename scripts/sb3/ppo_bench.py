#!/usr/bin/env python3
"""Stable-Baselines3 PPO on a dm_control task (through shimmy), for `bsp bench ppo --vs-sb3`.

Trains for --steps environment steps with the hyperparameters given (the same ones the Rust side runs) and prints
one JSON line: {"steps", "seconds", "sps", "torch_threads", "final_mean_return"}. Only `model.learn` is timed
(collection + updates), as on the Rust side. Run it with the venv made by scripts/sb3/setup_venv.sh.
"""
import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym  # noqa: E402
import shimmy  # noqa: E402,F401  (registers the dm_control/ env ids)
import torch  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402

gym.register_envs(shimmy)


def make(task, seed):
    domain, name = task.split("-")

    def thunk():
        env = gym.make(f"dm_control/{domain}-{name}-v0")
        env = gym.wrappers.FlattenObservation(env)
        env.reset(seed=seed)
        return env

    return thunk


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="walker-stand")
    # Numeric options: (flag, type, default), SB3's PPO defaults but for --steps.
    for flag, kind, default in [
        ("--steps", int, 20480), ("--seed", int, 0), ("--n-envs", int, 1), ("--n-steps", int, 2048),
        ("--batch-size", int, 64), ("--epochs", int, 10), ("--lr", float, 3e-4), ("--gamma", float, 0.99),
        ("--gae-lambda", float, 0.95), ("--clip-range", float, 0.2), ("--ent-coef", float, 0.0),
        ("--vf-coef", float, 0.5), ("--max-grad-norm", float, 0.5),
    ]:
        ap.add_argument(flag, type=kind, default=default)
    ap.add_argument("--hidden", default="64,64")
    ap.add_argument("--activation", choices=["tanh", "relu"], default="tanh")
    ap.add_argument("--log-std-init", type=float, default=0.0)
    ap.add_argument("--norm-obs", action="store_true")
    ap.add_argument("--norm-reward", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    env = DummyVecEnv([make(a.task, a.seed + i) for i in range(a.n_envs)])
    if a.norm_obs or a.norm_reward:
        env = VecNormalize(env, norm_obs=a.norm_obs, norm_reward=a.norm_reward, gamma=a.gamma)
    hidden = [int(h) for h in a.hidden.split(",")]
    act = torch.nn.ReLU if a.activation == "relu" else torch.nn.Tanh
    model = PPO(
        "MlpPolicy", env, n_steps=a.n_steps, batch_size=a.batch_size, n_epochs=a.epochs, learning_rate=a.lr,
        gamma=a.gamma, gae_lambda=a.gae_lambda, clip_range=a.clip_range, ent_coef=a.ent_coef, vf_coef=a.vf_coef,
        max_grad_norm=a.max_grad_norm, seed=a.seed, device="cpu", verbose=0,
        policy_kwargs=dict(net_arch=dict(pi=hidden, vf=hidden), activation_fn=act, log_std_init=a.log_std_init),
    )
    start = time.perf_counter()
    model.learn(total_timesteps=a.steps)
    secs = time.perf_counter() - start
    steps = model.num_timesteps
    eps = [e["r"] for e in model.ep_info_buffer]
    print(json.dumps({"steps": steps, "seconds": secs, "sps": steps / secs, "torch_threads": torch.get_num_threads(),
                      "final_mean_return": sum(eps) / len(eps) if eps else None}))


if __name__ == "__main__":
    main()
