#!/usr/bin/env python3
"""What a SAC run with a body model (`finetune.model`) logged about its model, beside a run without one.

    python3 scripts/body_model_stats.py --baseline BASE_RUN --step 10000 MODEL_RUN ...

Per MODEL_RUN (a `bsp train --algo sac` run directory with `finetune.model`): the median over its logged iterations
of `model_error_ratio` (the model's one-step error on the newest real transitions over copy-last's; its 10th and
90th percentiles too) and of `reward_model_mse`, and its `critic_loss` and `q_mean` at `--step` beside BASE_RUN's.
Where the run's newest step checkpoint is there (`checkpoints/step-*/` with `body_model.safetensors` and
`replay.safetensors`), it also compares the imagined pool with the real replay: the mean absolute one-step change
per observation dimension (imagined over real), the range of the imagined next states, and the mean rewards. Prints
JSON. Used by results/body-reuse's Reading (`results/body-reuse/model_diagnostics.json`).
"""
import argparse
import json
import statistics
import struct
import sys
from pathlib import Path


def metrics(run):
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        sys.exit(f"{path}: no metrics.jsonl; pass a `bsp train --algo sac` run directory")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def deciles(xs):
    """The 10th and 90th percentiles of `xs` (statistics.quantiles' inclusive deciles: inside the logged range);
    None with fewer than two values."""
    if len(xs) < 2:
        return None
    q = statistics.quantiles(xs, n=10, method="inclusive")
    return [q[0], q[-1]]


def at_step(rows, step, run):
    for r in rows:
        if r["step"] == step:
            return r
    sys.exit(f"{run}: no logged iteration at step {step}")


def tensors(path):
    """The f32 tensors of a safetensors file as (shape, flat list)."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        if t["dtype"] != "F32":
            sys.exit(f"{path}: tensor {name} is {t['dtype']}, expected F32")
        a, b = t["data_offsets"]
        raw = data[8 + n + a : 8 + n + b]
        out[name] = (t["shape"], list(struct.unpack(f"<{len(raw) // 4}f", raw)))
    return out


def rows_of(t):
    shape, flat = t
    w = shape[1]
    return [flat[i * w : (i + 1) * w] for i in range(shape[0])]


def mean_abs_change(obs, nxt):
    w = len(obs[0])
    return [sum(abs(b[j] - a[j]) for a, b in zip(obs, nxt)) / len(obs) for j in range(w)]


def pool_stats(run):
    ckpts = sorted((Path(run) / "checkpoints").glob("step-*"))
    ckpts = [c for c in ckpts if (c / "body_model.safetensors").is_file()]
    if not ckpts:
        return None
    c = ckpts[-1]
    m = tensors(c / "body_model.safetensors")
    r = tensors(c / "replay.safetensors")
    po, pn = rows_of(m["pool.obs"]), rows_of(m["pool.next_obs"])
    ro, rn = rows_of(r["obs"]), rows_of(r["next_obs"])
    real, imag = mean_abs_change(ro, rn), mean_abs_change(po, pn)
    ratio = [i / x if x > 0 else None for i, x in zip(imag, real)]
    w = len(pn[0])
    return {
        "checkpoint": c.name,
        "imagined": len(po),
        "real": len(ro),
        "change_ratio_per_dim": [round(x, 3) if x is not None else None for x in ratio],
        "change_ratio_range": [round(min(x for x in ratio if x), 3), round(max(x for x in ratio if x), 3)],
        "imagined_next_min": [round(min(s[j] for s in pn), 2) for j in range(w)],
        "imagined_next_max": [round(max(s[j] for s in pn), 2) for j in range(w)],
        "real_next_min": [round(min(s[j] for s in rn), 2) for j in range(w)],
        "real_next_max": [round(max(s[j] for s in rn), 2) for j in range(w)],
        "reward_mean_imagined": statistics.fmean(m["pool.rewards"][1]),
        "reward_mean_real": statistics.fmean(r["rewards"][1]),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--baseline", required=True)
    ap.add_argument("--step", type=int, default=10000)
    a = ap.parse_args()
    base = at_step(metrics(a.baseline), a.step, a.baseline)
    out = {
        "baseline": {"run": a.baseline, "step": a.step, "critic_loss": base["critic_loss"], "q_mean": base["q_mean"]},
        "runs": [],
    }
    for run in a.runs:
        rows = metrics(run)
        err = [r["model_error_ratio"] for r in rows if r.get("model_error_ratio") is not None]
        if not err:
            sys.exit(f"{run}: no model_error_ratio in metrics.jsonl; is it a run with finetune.model?")
        here = at_step(rows, a.step, run)
        out["runs"].append(
            {
                "run": run,
                "iterations": len(err),
                "model_error_ratio_median": statistics.median(err),
                "model_error_ratio_p10_p90": deciles(err),
                "reward_model_mse_median": statistics.median(r["reward_model_mse"] for r in rows if "reward_model_mse" in r),
                "critic_loss": here["critic_loss"],
                "q_mean": here["q_mean"],
                "pool": pool_stats(run),
            }
        )
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
