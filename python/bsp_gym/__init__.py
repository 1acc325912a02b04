"""bsp's DeepMind Control environments as Gymnasium environments.

The physics, seeding and observations are bsp's Rust port (MuJoCo 3.17.0, bit-identical to Python dm_control
1.0.50 on its reference traces); this package is a thin Gymnasium face over it::

    import gymnasium as gym
    import bsp_gym  # registers bsp/<task>-v0 for every task

    env = gym.make("bsp/walker-stand-v0")
    obs, info = env.reset(seed=0)      # == suite.load("walker", "stand", task_kwargs={"random": 0}).reset()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    venv = bsp_gym.BspVectorEnv("walker-stand", num_envs=8, seed=0, threads=2)   # Rust threads, GIL released

Observations are float64 arrays (dm_control's observation dict flattened in its order; ``env.unwrapped.obs_parts``
names the parts); an episode ends truncated after 1000 steps, as dm_control's time limit.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _bsp

__all__ = ["BspEnv", "BspVectorEnv", "TASKS"]

TASKS: list[str] = list(_bsp.tasks())


class BspEnv(gym.Env):
    """One task of the suite. ``reset(seed=s)`` reseeds the task's random stream as dm_control's
    ``task_kwargs={"random": s}`` does; ``reset()`` continues it (dm_control's later episodes)."""

    metadata = {"render_modes": []}

    def __init__(self, task: str, seed: int = 0):
        self.task = task
        self._env = _bsp.Env(task, seed)
        self.obs_parts = list(self._env.obs_parts)
        low = np.asarray(self._env.action_low, dtype=np.float64)
        high = np.asarray(self._env.action_high, dtype=np.float64)
        self.action_space = spaces.Box(low, high, dtype=np.float64)
        d = self._env.obs_dim
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None and not 0 <= seed < 2**32:
            raise ValueError(f"seed {seed}: dm_control's seeds are 32-bit unsigned integers")
        return self._env.reset(seed), {}

    def step(self, action):
        a = np.ascontiguousarray(action, dtype=np.float64).reshape(-1)
        obs, reward, terminated, truncated = self._env.step(a)
        return obs, float(reward), bool(terminated), bool(truncated), {}


class BspVectorEnv(VectorEnv):
    """``num_envs`` environments of a task (or a body, to cycle its tasks), stepped on ``threads`` Rust threads
    with the GIL released. Episodes reset in the step that ends them (Gymnasium's ``SAME_STEP`` autoreset): the
    returned observation is the new episode's first, and ``info["final_obs"]`` (with ``info["_final_obs"]``, the
    mask) holds the ended episode's last one. Environment i is seeded from ``seed`` as bsp's own runs seed theirs;
    ``reset(seed=s)`` rebuilds the environments from ``s``."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, task: str, num_envs: int, seed: int = 0, threads: int = 1):
        self.task, self._threads = task, threads
        self._venv = _bsp.VecEnv(task, num_envs, seed, threads)
        self.num_envs = num_envs
        low = np.asarray(self._venv.action_low, dtype=np.float64)
        high = np.asarray(self._venv.action_high, dtype=np.float64)
        d = self._venv.obs_dim
        self.single_action_space = spaces.Box(low, high, dtype=np.float64)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float64)
        self.action_space = spaces.Box(
            np.tile(low, (num_envs, 1)), np.tile(high, (num_envs, 1)), dtype=np.float64
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(num_envs, d), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._venv = _bsp.VecEnv(self.task, self.num_envs, int(seed), self._threads)
        return self._venv.reset(), {}

    def step(self, actions):
        a = np.ascontiguousarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        obs, reward, terminated, truncated, final_obs, has_final = self._venv.step(a)
        info = {}
        if has_final.any():
            info = {"final_obs": final_obs, "_final_obs": has_final}
        return obs, reward, terminated, truncated, info


for _task in TASKS:
    gym.register(id=f"bsp/{_task}-v0", entry_point="bsp_gym:BspEnv", kwargs={"task": _task})
