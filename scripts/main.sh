#!/usr/bin/env bash
# The README's first command: set-up (pinned MuJoCo library and dm_control model files), a release build, and the
# main job (issue 39): stage 1 pretrains the DPT on walker at the body preset (20 rounds = 160k reward-free steps,
# PPO curiosity), then stage 2 on walker-run for 50k steps, one seed: SAC whose replay starts with stage 1's
# transitions relabelled by walker-run's reward (`data`, the reuse that measured best in results/body-reuse) beside
# SAC from scratch with the observation normaliser (`sac-mlp-norm`), the two at once; then the report. Runs resume:
# a second call keeps what is finished. Extra arguments go to `bsp experiment body-reuse`.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/setup.py
cargo build --release --locked --bin bsp
target/release/bsp experiment body-reuse --tasks walker-run --variants sac-mlp-norm,data --seeds 1 --steps 50000 \
    --jobs 2 --runs runs/main --results runs/main/results "$@"
target/release/bsp report runs/main/results/body-reuse
