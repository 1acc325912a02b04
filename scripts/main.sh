#!/usr/bin/env bash
# The README's first command: set-up (pinned MuJoCo library and dm_control model files), a release build, and the
# main job: the whole pipeline at a small budget (about 10 minutes here after the build). Stage 1 pretrains the DPT
# on walker (10 rounds = 80k reward-free steps); stage 2 fine-tunes it on walker-stand for 50k steps, beside the
# same DPT from a random init; then the report. Runs resume: a second call keeps what is finished.
# Extra arguments go to `bsp experiment finetune-walker`.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/setup.py
cargo build --release --locked --bin bsp
target/release/bsp experiment finetune-walker --tasks walker-stand --seeds 1 --steps 50000 \
    --pretrain-steps 80000 --no-baseline --variants ppo-pretrained,ppo-random --runs runs/main --results runs/main/results "$@"
target/release/bsp report runs/main/results/finetune-walker
