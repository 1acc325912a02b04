"""Set-up failure modes: a corrupt extracted file is repaired, a run with everything in place does nothing, and an
offline machine gets a message naming what failed and the fix. Standard library only; run with
`python3 -m unittest discover -s scripts/tests`."""
import os
import shutil
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SETUP = ROOT / "scripts" / "setup.py"
REAL_WHEELS = ROOT / ".cache" / "wheels"


def run_setup(cache, **env):
    e = dict(os.environ, BSP_CACHE_DIR=str(cache), **env)
    return subprocess.run([sys.executable, str(SETUP)], capture_output=True, text=True, env=e, timeout=300)


class SetupTest(unittest.TestCase):
    def setUp(self):
        self.tmp = Path(tempfile.mkdtemp(prefix="bsp-setup-test-"))

    def tearDown(self):
        shutil.rmtree(self.tmp, ignore_errors=True)

    def test_offline_without_wheels_names_the_failure_and_the_fix(self):
        offline = {"PIP_INDEX_URL": "http://127.0.0.1:9/simple", "PIP_RETRIES": "0", "PIP_TIMEOUT": "2",
                   "PIP_NO_CACHE_DIR": "1"}
        p = run_setup(self.tmp / "cache", **offline)
        self.assertEqual(p.returncode, 1, p.stdout + p.stderr)
        self.assertIn("could not download mujoco==3.17.0 from PyPI", p.stderr)
        self.assertIn("fix:", p.stderr)

    def test_corrupt_files_are_detected_and_repaired_then_nothing_to_do(self):
        # Works offline from the wheels that scripts/setup.py cached in the repository (scripts/test.sh runs it first).
        self.assertTrue(REAL_WHEELS.is_dir(), "run `python3 scripts/setup.py` first")
        cache = self.tmp / "cache"
        shutil.copytree(REAL_WHEELS, cache / "wheels")
        offline = {"PIP_INDEX_URL": "http://127.0.0.1:9/simple", "PIP_RETRIES": "0"}
        first = run_setup(cache, **offline)
        self.assertEqual(first.returncode, 0, first.stderr)
        self.assertIn("extracted lib/libmujoco.so.3.17.0", first.stdout)
        again = run_setup(cache, **offline)
        self.assertIn("up to date, nothing to do", again.stdout)
        (cache / "mujoco" / "models" / "suite" / "walker.xml").write_text("<mujoco/>")
        repaired = run_setup(cache, **offline)
        self.assertEqual(repaired.returncode, 0, repaired.stderr)
        self.assertIn("extracted models/suite/walker.xml", repaired.stdout)
        # A corrupt wheel is refused (and, being unreadable offline, reported with the fix).
        wheel = cache / "wheels" / "dm_control-1.0.50-py3-none-any.whl"
        wheel.write_bytes(b"not a zip")
        (cache / "mujoco" / "models" / "suite" / "humanoid.xml").unlink()
        broken = run_setup(cache, **offline)
        self.assertEqual(broken.returncode, 1)
        self.assertIn("could not download dm_control==1.0.50", broken.stderr)


if __name__ == "__main__":
    unittest.main()
