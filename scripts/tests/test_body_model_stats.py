"""scripts/body_model_stats.py on synthetic run directories: the median model error and reward error over the
logged iterations, the critic loss and Q at the chosen step beside the baseline's, the imagined pool against the
real replay from the newest step checkpoint, and clear errors on a run without a body model or without the step.
Standard library only; run with `python3 -m unittest discover -s scripts/tests`."""
import json
import tempfile
import unittest
from pathlib import Path

from fixtures import safetensors, script

run = script("body_model_stats.py")


def run_dir(root, name, rows, pool=None):
    d = Path(root) / name
    d.mkdir()
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if pool is not None:
        for step, scale in [("step-0000001000", 100.0), ("step-0000002000", 1.0)]:
            c = d / "checkpoints" / step
            c.mkdir(parents=True)
            # Real: 2 transitions of 2 dims, changes 1 and 2; imagined: changes 2 and 1 (times `scale` in the older).
            (c / "replay.safetensors").write_bytes(
                safetensors(
                    {
                        "obs": ([2, 2], [0.0, 0.0, 1.0, 1.0]),
                        "next_obs": ([2, 2], [1.0, 2.0, 2.0, 3.0]),
                        "rewards": ([2], [0.5, 1.5]),
                    }
                )
            )
            (c / "body_model.safetensors").write_bytes(
                safetensors(
                    {
                        "pool.obs": ([1, 2], [0.0, 0.0]),
                        "pool.next_obs": ([1, 2], [2.0 * scale, 1.0 * scale]),
                        "pool.rewards": ([1], [3.0]),
                    }
                )
            )
    return str(d)


class BodyModelStats(unittest.TestCase):
    def test_medians_the_step_and_the_newest_pool(self):
        with tempfile.TemporaryDirectory() as t:
            base = run_dir(t, "base", [{"step": 10, "critic_loss": 0.1, "q_mean": 4.0}])
            rows = [
                {"step": 10, "critic_loss": 2.0, "q_mean": 9.0, "model_error_ratio": 0.5, "reward_model_mse": 0.1},
                {"step": 20, "critic_loss": 1.0, "q_mean": 8.0, "model_error_ratio": 0.2, "reward_model_mse": 0.3},
                {"step": 30, "critic_loss": 1.0, "q_mean": 8.0, "model_error_ratio": 0.9, "reward_model_mse": 0.2},
            ]
            model = run_dir(t, "model", rows, pool=True)
            o = run("--baseline", base, "--step", "10", model)
            self.assertEqual(o.returncode, 0, o.stderr)
            d = json.loads(o.stdout)
            self.assertEqual(d["baseline"]["critic_loss"], 0.1)
            r = d["runs"][0]
            self.assertEqual(r["iterations"], 3)
            self.assertAlmostEqual(r["model_error_ratio_median"], 0.5)
            lo, hi = r["model_error_ratio_p10_p90"]
            self.assertAlmostEqual(lo, 0.26)
            self.assertAlmostEqual(hi, 0.82)
            self.assertAlmostEqual(r["reward_model_mse_median"], 0.2)
            self.assertEqual((r["critic_loss"], r["q_mean"]), (2.0, 9.0))
            p = r["pool"]
            self.assertEqual(p["checkpoint"], "step-0000002000")
            # Real mean |change| per dim (1, 2), imagined (2, 1).
            self.assertEqual(p["change_ratio_per_dim"], [2.0, 0.5])
            self.assertEqual(p["imagined_next_max"], [2.0, 1.0])
            self.assertEqual(p["real_next_max"], [2.0, 3.0])
            self.assertAlmostEqual(p["reward_mean_real"], 1.0)
            self.assertAlmostEqual(p["reward_mean_imagined"], 3.0)

    def test_bad_runs_are_named(self):
        with tempfile.TemporaryDirectory() as t:
            base = run_dir(t, "base", [{"step": 10, "critic_loss": 0.1, "q_mean": 4.0}])
            plain = run_dir(t, "plain", [{"step": 10, "critic_loss": 0.1, "q_mean": 4.0}])
            o = run("--baseline", base, "--step", "10", plain)
            self.assertNotEqual(o.returncode, 0)
            self.assertIn("no model_error_ratio", o.stderr)
            o = run("--baseline", base, "--step", "20", plain)
            self.assertIn("no logged iteration at step 20", o.stderr)
            o = run("--baseline", str(Path(t) / "missing"), plain)
            self.assertIn("no metrics.jsonl", o.stderr)


if __name__ == "__main__":
    unittest.main()
