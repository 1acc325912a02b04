#!/usr/bin/env python3
"""MuJoCo Playground's own environment as the peer of `bsp bench env --vs-playground` (issue 40 item 3).

Run inside Playground's venv (`python3 scripts/setup.py --playground-venv` makes `.cache/playground-venv`). The env
is Playground's (`registry.load(name, config_overrides={"impl": "jax"})`, MJX's JAX implementation on the CPU) in
its default float32, as training uses it: `wrapper.wrap_for_brax_training` (episodes of 1000 steps, action repeat
1, automatic resets, `jax.vmap` over the batch), its `step` compiled once with `jax.jit`. The actions are the
workload bsp steps: uniform in [-1, 1] from `np.random.RandomState(seed)`, `batch x nu` per step, the same numbers
in the same order as `bsp bench env`'s vector env reads them.

  serve --task T --batch N --steps S --block K --seed SEED
      resets N envs, compiles a `jax.lax.scan` of K batched steps and runs it once (not timed), prints
      `ready <compile seconds>`, then answers each `run K` line with the seconds of the next K batched steps (one
      call of the compiled scan, ended by `block_until_ready`, so the time is the work's, not JAX's asynchronous
      dispatch), until `quit` or end of input.
"""
import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco_playground import registry, wrapper  # noqa: E402
from playground_tasks import TASKS  # noqa: E402



def cmd_serve(task, batch, steps, block, seed):
    env = registry.load(TASKS[task], config_overrides={"impl": "jax"})
    env = wrapper.wrap_for_brax_training(env, episode_length=1000, action_repeat=1)
    nu = env.action_size
    per = steps // batch // block * block
    actions = np.random.RandomState(seed).uniform(-1.0, 1.0, size=per * batch * nu)
    actions = jp.asarray(actions.reshape(per, batch, nu), dtype=jp.float32)

    # One block of `block` batched steps as one compiled scan (as brax's training unrolls), so that the time is
    # MJX's stepping, not Python's dispatch of one call per step.
    def run_block(state, start):
        acts = jax.lax.dynamic_slice_in_dim(actions, start, block, axis=0)
        state, _ = jax.lax.scan(lambda s, a: (env.step(s, a), None), state, acts)
        return state

    run_block = jax.jit(run_block)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    t0 = time.perf_counter()
    state = jax.jit(env.reset)(keys)
    state = run_block(state, 0)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    blocks = per // block
    i = 1
    print(f"ready {compile_s:.3f}", flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if int(cmd[1]) != block:
            sys.exit(f"serve compiled blocks of {block} steps; asked for {cmd[1]}")
        t0 = time.perf_counter()
        state = run_block(state, (i % blocks) * block)
        jax.block_until_ready(state)
        i += 1
        print(f"{time.perf_counter() - t0:.9f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("serve")
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--steps", type=int, required=True, help="env steps of the workload (batch x batched steps)")
    p.add_argument("--block", type=int, required=True, help="batched steps per `run` request")
    p.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.batch < 1 or args.block < 1 or args.steps < args.batch * args.block:
        sys.exit("need --batch >= 1, --block >= 1 and --steps >= batch x block")
    cmd_serve(args.task, args.batch, args.steps, args.block, args.seed)


if __name__ == "__main__":
    main()
