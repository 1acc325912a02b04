"""The Python package (python/, `pip install ./python`) as a Gymnasium user meets it: Gymnasium's env checker on
every task, the Python env against Python dm_control's reference traces (the ones the Rust parity tests replay),
seeding as dm_control's, and the vector env's auto-reset. Run by scripts/test.sh in .cache/py-venv."""

import glob
import json
import os
import unittest

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import bsp_gym

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TRACES = os.path.join(ROOT, ".cache", "reference", "traces")


class GymnasiumApi(unittest.TestCase):
    def test_every_task_is_registered_and_passes_the_env_checker(self):
        # dm_control's seven and Playground's seven (`bsp/playground-walker-run-v0`, ...).
        self.assertEqual(len(bsp_gym.TASKS), 14)
        self.assertIn("playground-walker-run", bsp_gym.TASKS)
        for task in bsp_gym.TASKS:
            with self.subTest(task=task):
                env = gym.make(f"bsp/{task}-v0")
                check_env(env.unwrapped, skip_render_check=True)
                obs, info = env.reset(seed=1)
                self.assertEqual(obs.dtype, np.float64)
                self.assertTrue(env.observation_space.contains(obs))

    def test_seeding_is_dm_controls(self):
        env = bsp_gym.BspEnv("walker-stand")
        a, _ = env.reset(seed=7)
        env.step(env.action_space.sample())
        b, _ = env.reset(seed=7)
        c, _ = env.reset()
        np.testing.assert_array_equal(a, b)
        self.assertFalse(np.array_equal(b, c), "an unseeded reset continues the stream")
        with open(os.path.join(ROOT, ".cache", "reference", "resets.jsonl")) as f:
            first = json.loads(f.readline())
        obs, _ = bsp_gym.BspEnv(first["task"]).reset(seed=first["seed"])
        np.testing.assert_allclose(obs, first["obs"], rtol=0, atol=1e-12)
        with self.assertRaises(ValueError):
            env.step(np.zeros(3))

    def test_the_python_env_replays_dm_controls_traces(self):
        files = sorted(glob.glob(os.path.join(TRACES, "*.jsonl")))
        self.assertGreaterEqual(len(files), 14, "run scripts/test.sh (it makes the reference traces)")
        for path in files:
            with self.subTest(trace=os.path.basename(path)), open(path) as f:
                head = json.loads(f.readline())
                env = bsp_gym.BspEnv(head["task"])
                obs, _ = env.reset(seed=head["seed"])
                worst = float(np.max(np.abs(obs - np.asarray(head["obs"]))))
                steps = 0
                for line in f:
                    row = json.loads(line)
                    obs, reward, terminated, truncated, _ = env.step(np.asarray(row["action"]))
                    worst = max(worst, float(np.max(np.abs(obs - np.asarray(row["obs"])))),
                                abs(reward - row["reward"]))
                    steps += 1
                self.assertEqual(steps, 1000)
                self.assertTrue(truncated and not terminated, "dm_control's 1000-step time limit")
                self.assertLess(worst, 1e-9, f"{path}: obs/reward differ by {worst}")


class VectorEnv(unittest.TestCase):
    def test_shapes_seeding_and_same_step_autoreset(self):
        v = bsp_gym.BspVectorEnv("walker-stand", num_envs=3, seed=5, threads=2)
        obs, _ = v.reset()
        self.assertEqual(obs.shape, (3, 24))
        rng = np.random.default_rng(0)
        ended = 0
        for t in range(1000):
            obs, reward, term, trunc, info = v.step(rng.uniform(-1, 1, size=(3, 6)))
            self.assertEqual(reward.shape, (3,))
            if trunc.any():
                ended += 1
                self.assertEqual(t, 999)
                self.assertTrue(info["_final_obs"].all())
                self.assertEqual(info["final_obs"].shape, (3, 24))
                self.assertFalse(np.array_equal(info["final_obs"], obs), "obs is the next episode's first")
        self.assertEqual(ended, 1)
        a = bsp_gym.BspVectorEnv("walker", num_envs=2, seed=9).reset()[0]
        b = bsp_gym.BspVectorEnv("walker", num_envs=2, seed=9, threads=2).reset()[0]
        np.testing.assert_array_equal(a, b)


if __name__ == "__main__":
    unittest.main()
