#!/usr/bin/env python3
"""Range of a pretraining explorer's mean log-std over its rounds, to see whether a log-std clamp ever bound.

    python3 scripts/log_std_range.py RUN_DIR ...

RUN_DIR: a `bsp pretrain` run directory (its metrics.jsonl, one JSON object per round with `agent.log_std_mean`,
the mean over action dimensions). Prints per run the number of rounds and the minimum and maximum, then the range
over all runs given. The mean alone cannot show that no single dimension reached a bound, so where the run's latest
checkpoint is there (`checkpoints/latest` naming a round directory with `agent.safetensors`) it also prints each
action dimension's log-std parameter `log_std` at that round, and their range over all runs. For the hard clamp
that parameter is the clamped value's argument (the clamp binds where it lies outside the bounds); for the soft clip
it is the argument of the tanh map, not a log-std. Used by results/ablations-walker's Reading for the hard-clip arm
(runs/experiments/pretrain-explorers/walker-ppo-hard-clip-seedS).
"""
import json
import struct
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


def final_log_std(run_dir):
    """Each action dimension's `log_std` parameter in the run's latest checkpoint, or None without a checkpoint."""
    latest = Path(run_dir) / "checkpoints" / "latest"
    if not latest.is_file():
        return None
    path = latest.parent / latest.read_text().strip() / "agent.safetensors"
    try:
        data = path.read_bytes()
        (size,) = struct.unpack("<Q", data[:8])
        header = json.loads(data[8 : 8 + size])
        entry = header["log_std"]
        start, end = entry["data_offsets"]
        if entry["dtype"] != "F32":
            sys.exit(f"{path}: log_std is {entry['dtype']}, expected F32")
        raw = data[8 + size + start : 8 + size + end]
        return list(struct.unpack(f"<{len(raw) // 4}f", raw))
    except (OSError, ValueError, KeyError, struct.error) as err:
        sys.exit(f"{path}: cannot read the log_std tensor ({err}); is this a PPO pretraining checkpoint?")


def main(run_dirs):
    if not run_dirs:
        sys.exit(__doc__.strip().splitlines()[2].strip())
    every = []
    finals = []
    for run_dir in run_dirs:
        values = log_std_means(run_dir)
        every += values
        print(f"{run_dir}: {len(values)} rounds, log_std_mean {min(values):.3f}..{max(values):.3f}")
        final = final_log_std(run_dir)
        if final is not None:
            finals += final
            dims = ", ".join(f"{x:.3f}" for x in final)
            print(f"{run_dir}: latest checkpoint, log_std per dimension [{dims}]")
    print(f"all {len(run_dirs)} runs: {len(every)} rounds, log_std_mean {min(every):.3f}..{max(every):.3f}")
    if finals:
        print(f"all latest checkpoints: {len(finals)} dimensions, log_std {min(finals):.3f}..{max(finals):.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
