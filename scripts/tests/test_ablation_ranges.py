"""scripts/ablation_ranges.py on a small synthetic results directory: the ranges, the counts below and above BSP's
range, the intervals clear of 0.5 and `--except`. Standard library only; run with
`python3 -m unittest discover -s scripts/tests`."""
import json
import shutil
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import ablation_ranges  # noqa: E402

PRETRAIN = """variant,seed,mlm_loss_heldout,coverage_knn_entropy
bsp,0,0.50,40.0
bsp,1,0.60,41.0
full-obs,0,0.45,30.0
full-obs,1,0.70,39.0
same,0,0.50,40.0
same,1,0.60,41.0
"""

README = """# ablations-walker

## Fine-tuning

### walker-stand

| variant | 30k | 50k | 100k | P(variant > bsp) at 30k / 50k / 100k |
|---|---|---|---|---|
| bsp | 1 | 2 | 3 | - / - / - |
| full-obs | 1 | 2 | 3 | 0.90 [0.60, 1.00] / 0.50 [0.10, 0.90] / 0.10 [0.00, 0.40] |
| same | 1 | 2 | 3 | 0.95 [0.70, 1.00] / 0.50 [0.10, 0.90] / 0.50 [0.10, 0.90] |

## Reading

A table elsewhere | with | bars | 0.99 [0.90, 1.00] |
"""


def summary():
    entries = []
    for variant, returns in (("bsp", [900.0, 950.0]), ("full-obs", [800.0, 990.0]), ("same", [900.0, 950.0])):
        for step in (30000, 50000, 100000):
            entries.append({"task": "walker-stand", "variant": variant, "step": step, "seeds": 2,
                            "iqm": 0.0, "ci95": [0.0, 0.0], "per_seed": [r * step / 100000 for r in returns]})
    return {"experiment": "ablations-walker", "command": "x", "entries": entries}


class AblationRangesTest(unittest.TestCase):
    def setUp(self):
        self.dir = Path(tempfile.mkdtemp(prefix="bsp-ablation-ranges-"))
        (self.dir / "pretrain.csv").write_text(PRETRAIN)
        (self.dir / "summary.json").write_text(json.dumps(summary()))
        (self.dir / "README.md").write_text(README)

    def tearDown(self):
        shutil.rmtree(self.dir, ignore_errors=True)

    def test_ranges_counts_and_clear_intervals(self):
        out = ablation_ranges.report(self.dir)
        self.assertIn("mlm_loss_heldout: bsp 0.5000..0.6000 (2 seeds)", out)
        self.assertIn("full-obs: 0.4500..0.7000 (2 seeds; 1 below, 1 above)", out)
        self.assertIn("full-obs: 30.0000..39.0000 (2 seeds; 2 below, 0 above)", out)
        self.assertIn("walker-stand full-obs: 30k 240.0..297.0 (2); 50k 400.0..495.0 (2); 100k 800.0..990.0 (2)", out)
        self.assertIn("other arms: 4 runs: 800.0 900.0 950.0 990.0", out)
        # Six intervals from the table (the Reading's row is not a table of probabilities); three clear of 0.5.
        self.assertIn("3 of 6 intervals clear of 0.5", out)
        self.assertIn("walker-stand full-obs 100k: 0.10 [0.00, 0.40] clear", out)
        self.assertIn("walker-stand full-obs 50k: 0.50 [0.10, 0.90]\n", out + "\n")

    def test_except_leaves_a_variant_out_of_the_counts(self):
        out = ablation_ranges.report(self.dir, ("same",))
        self.assertIn("2 of 3 intervals clear of 0.5 (same left out)", out)
        self.assertIn("other arms: 2 runs: 800.0 990.0", out)
        self.assertNotIn("walker-stand same 30k", out)

    def test_bad_input_names_the_file(self):
        (self.dir / "pretrain.csv").write_text("variant,seed,mlm_loss_heldout\nbsp,0,oops\n")
        p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ablation_ranges.py"), str(self.dir)],
                           capture_output=True, text=True, timeout=60)
        self.assertEqual(p.returncode, 1)
        self.assertIn("mlm_loss_heldout of bsp seed 0 is 'oops', not a number", p.stderr)


if __name__ == "__main__":
    unittest.main()
