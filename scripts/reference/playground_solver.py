#!/usr/bin/env python3
"""Where MuJoCo C and MJX part on Playground's walker and humanoid, and why: the solver's iteration cap.

Run inside Playground's venv (`.cache/playground-venv/bin/python scripts/reference/playground_solver.py`) after
`playground_reference.py all --out .cache/playground-reference`. From the state and actions of each body's reference
trace it steps MuJoCo C (the `mujoco` bindings, the same libmujoco 3.17.0 bsp links) and MJX-JAX (float64) side by
side, physics step by physics step, and prints for each body the first control step whose qvel differs by more than
1e-6: once with Playground's solver settings (walker `iterations=2 ls_iterations=5`, humanoid 4 / 8) and once with
the solver run to convergence (`iterations=100 ls_iterations=50 tolerance=1e-14`), over the first `--steps` steps
(60 by default). `--body walker` or `--body humanoid` runs one body (the converged humanoid is the slow case: each
of its physics steps runs up to 100 solver iterations).
"""
import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402
from mujoco_playground import registry  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
REF = ROOT / ".cache" / "playground-reference"
CASES = {"walker": ("WalkerRun", "playground-walker-run"), "humanoid": ("HumanoidRun", "playground-humanoid-run")}


def first_parting(name, task, converged, steps):
    env = registry.load(name, config_overrides={"impl": "jax"})
    m = env.mj_model
    if converged:
        m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance = 100, 50, 1e-14
    mx = mjx.put_model(m, impl="jax")
    lines = [json.loads(x) for x in open(REF / f"trace-{task}.jsonl")]
    head = lines[0]
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = head["qpos"], head["qvel"]
    mujoco.mj_forward(m, d)
    dx = mjx.forward(mx, mjx.make_data(m, impl="jax").replace(qpos=jp.array(head["qpos"]),
                                                               qvel=jp.array(head["qvel"])))
    step = jax.jit(mjx.step)
    worst, contact = 0.0, None
    for t in range(steps):
        a = np.array(lines[t + 1]["action"])
        d.ctrl[:] = a
        dx = dx.replace(ctrl=jp.array(a))
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
            dx = step(mx, dx)
        if contact is None and d.ncon > 0:
            contact = t + 1
        diff = float(np.abs(np.asarray(dx.qvel) - d.qvel).max())
        if diff > 1e-6:
            return t + 1, contact, worst
        worst = max(worst, diff)
    return None, contact, worst


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--body", choices=sorted(CASES), action="append")
    args = ap.parse_args()
    if not (REF / "stamp.txt").is_file():
        sys.exit(f"no reference data in {REF}: run playground_reference.py all --out {REF} first")
    for body in args.body or ["walker", "humanoid"]:
        name, task = CASES[body]
        for converged in (False, True):
            first, contact, worst = first_parting(name, task, converged, args.steps)
            settings = "solver to convergence" if converged else "Playground's solver settings"
            parted = f"qvel parts (> 1e-6) at step {first}" if first else f"no parting in {args.steps} steps"
            print(f"{task}, {settings}: {parted}; first contact at step {contact}; "
                  f"largest qvel difference before: {worst:.1e}", flush=True)


if __name__ == "__main__":
    main()
