#!/usr/bin/env python3
"""Range of a pretraining explorer's mean log-std over its rounds, to see whether a log-std clamp ever bound.

    python3 scripts/log_std_range.py RUN_DIR ...

RUN_DIR: a `bsp pretrain` run directory (its metrics.jsonl, one JSON object per round with `agent.log_std_mean`,
the mean over action dimensions). Prints per run the number of rounds and the minimum and maximum, then the range
over all runs given. Used by results/ablations-walker's Reading for the hard-clip arm
(runs/experiments/pretrain-explorers/walker-ppo-hard-clip-seedS).
"""
import json
import sys
from pathlib import Path


def log_std_means(run_dir):
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        sys.exit(f"{path}: no metrics.jsonl; pass a `bsp pretrain` run directory")
    values = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values.append(float(json.loads(line)["agent"]["log_std_mean"]))
        except (ValueError, KeyError, TypeError) as err:
            sys.exit(f"{path}:{number}: no agent.log_std_mean ({err}); is this a PPO pretraining run?")
    if not values:
        sys.exit(f"{path}: no rounds yet")
    return values


def main(run_dirs):
    if not run_dirs:
        sys.exit(__doc__.strip().splitlines()[2].strip())
    every = []
    for run_dir in run_dirs:
        values = log_std_means(run_dir)
        every += values
        print(f"{run_dir}: {len(values)} rounds, log_std_mean {min(values):.3f}..{max(values):.3f}")
    print(f"all {len(run_dirs)} runs: {len(every)} rounds, log_std_mean {min(every):.3f}..{max(every):.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
