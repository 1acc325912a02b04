#!/usr/bin/env bash
# Issue 15: each walker pretraining run's DPT (results/pretrain-explorers' runs) evaluated by `bsp dpt eval` on the
# final buffer of every explorer's run of the next seed (seed S's model on seed (S+1) mod 3's data: data it never
# saw), 1 step and 10 steps open loop in units of copy-last. Prints one line per model variant x data variant with
# the three seeds' ratios and their mean, and writes them to results/pretrain-explorers/crosseval.md (kept there by
# the experiment's later collects); the JSON reports go to runs/crosseval/.
set -euo pipefail
cd "$(dirname "$0")/.."
R=${RUNS:-runs/experiments/pretrain-explorers}
OUT=runs/crosseval
mkdir -p "$OUT"
VARIANTS="ppo random-gaussian random-uniform"
for m in $VARIANTS; do
    for d in $VARIANTS; do
        for s in 0 1 2; do
            t=$(( (s + 1) % 3 ))
            target/release/bsp dpt eval --model "$R/walker-$m-seed$s" \
                --data "$R/walker-$d-seed$t/checkpoints/round-00020/buffer" --threads 1 --json \
                > "$OUT/$m-on-$d-seed$s.json"
        done
    done
done
python3 - "$OUT" $VARIANTS <<'PY' | tee results/pretrain-explorers/crosseval.md
import json, sys
out, variants = sys.argv[1], sys.argv[2:]
print("# Cross-evaluation of the walker pretraining runs' DPTs (`bash scripts/pretrain_crosseval.sh`)\n")
print("Seed S's final DPT of each explorer on the final buffer of every explorer's run of seed (S+1) mod 3 "
      "(`bsp dpt eval`, data it never saw): 1-step error / copy-last; 10 steps open loop / copy-last at 10.\n")
print("model \\ data | " + " | ".join(variants) + "   (1-step / copy-last; 10-step / copy-last: seeds 0,1,2, mean)")
for m in variants:
    cells = []
    for d in variants:
        r = [json.load(open(f"{out}/{m}-on-{d}-seed{s}.json")) for s in range(3)]
        one = [x["ratio"] for x in r]
        k = [x["k_ratio"] for x in r]
        cells.append("%s mean %.3f; %s mean %.3f" % (
            ",".join("%.3f" % v for v in one), sum(one) / 3,
            ",".join("%.3f" % v for v in k), sum(k) / 3))
    print(m + " | " + " | ".join(cells))
PY
