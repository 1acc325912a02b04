"""Stable-Baselines3's PPO trains on `gymnasium.make("bsp/walker-stand-v0")` for a few thousand steps (issue 20's
smoke run): SB3's own env checker passes, learning runs through two rollouts and updates, and the trained policy
acts. Run by scripts/test.sh in the SB3 venv (scripts/sb3/setup_venv.sh) with bsp_gym installed into it."""

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env

import bsp_gym  # noqa: F401  (registers bsp/<task>-v0)

torch.set_num_threads(1)
env = gym.make("bsp/walker-stand-v0")
check_env(env.unwrapped)
model = PPO("MlpPolicy", env, n_steps=1024, batch_size=256, n_epochs=2, seed=0, device="cpu", verbose=0)
model.learn(total_timesteps=2048)
assert model.num_timesteps == 2048, model.num_timesteps
assert model._n_updates == 4, model._n_updates  # 2 rollouts x 2 epochs
obs, _ = env.reset(seed=0)
ret = 0.0
for _ in range(1000):
    action, _ = model.predict(obs, deterministic=True)
    obs, r, term, trunc, _ = env.step(action)
    ret += r
    if term or trunc:
        break
assert np.isfinite(ret) and trunc, (ret, trunc)
print(f"sb3 smoke: PPO trained 2048 steps on bsp/walker-stand-v0 ({model._n_updates} updates); deterministic return {ret:.1f}")
