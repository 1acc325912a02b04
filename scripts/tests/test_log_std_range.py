"""scripts/log_std_range.py on synthetic run directories: the per-run and overall mean log-std ranges from
metrics.jsonl, each dimension's log-std from the latest checkpoint's agent.safetensors, and a clear error on a run
directory without metrics. Standard library only; run with `python3 -m unittest discover -s scripts/tests`."""
import json
import tempfile
import unittest
from pathlib import Path

from fixtures import safetensors, script

run = script("log_std_range.py")


def vectors(tensors):
    """safetensors of one-dimensional F32 tensors {name: [values]}."""
    return safetensors({name: ([len(v)], v) for name, v in tensors.items()})


def run_dir(root, name, means, final=None):
    d = Path(root) / name
    d.mkdir()
    lines = [json.dumps({"round": i + 1, "agent": {"log_std_mean": m}}) for i, m in enumerate(means)]
    (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if final is not None:
        ck = d / "checkpoints"
        (ck / "round-00002").mkdir(parents=True)
        (ck / "round-00001").mkdir()
        (ck / "latest").write_text("round-00002")
        # An older round with values outside every range: only the latest is read.
        (ck / "round-00001" / "agent.safetensors").write_bytes(vectors({"log_std": [9.0] * len(final)}))
        (ck / "round-00002" / "agent.safetensors").write_bytes(
            vectors({"actor.bias": [7.0, -7.0], "log_std": final})
        )
    return str(d)


class LogStdRange(unittest.TestCase):
    def test_ranges_and_latest_checkpoint(self):
        with tempfile.TemporaryDirectory() as root:
            a = run_dir(root, "a", [0.0, -0.25, 0.125], final=[-0.5, 0.25, 1.5])
            b = run_dir(root, "b", [0.5, -1.0])
            out = run(a, b)
            self.assertEqual(out.returncode, 0, out.stderr)
            lines = out.stdout.splitlines()
            self.assertEqual(lines[0], f"{a}: 3 rounds, log_std_mean -0.250..0.125")
            self.assertEqual(lines[1], f"{a}: latest checkpoint, log_std per dimension [-0.500, 0.250, 1.500]")
            self.assertEqual(lines[2], f"{b}: 2 rounds, log_std_mean -1.000..0.500")
            self.assertEqual(lines[3], "all 2 runs: 5 rounds, log_std_mean -1.000..0.500")
            self.assertEqual(lines[4], "all latest checkpoints: 3 dimensions, log_std -0.500..1.500")
            self.assertEqual(len(lines), 5)

    def test_missing_metrics_is_a_clear_error(self):
        with tempfile.TemporaryDirectory() as root:
            out = run(root)
            self.assertNotEqual(out.returncode, 0)
            self.assertIn("no metrics.jsonl; pass a `bsp pretrain` run directory", out.stderr)


if __name__ == "__main__":
    unittest.main()
