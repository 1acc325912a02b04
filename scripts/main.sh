#!/usr/bin/env bash
# The README's first command: set-up (pinned MuJoCo library and dm_control model files), a release build, and the
# main job (issue 39): stage 1 pretrains the DPT on walker at the body preset (20 rounds = 160k reward-free steps,
# PPO curiosity), then stage 2 on walker-run for 50k steps, one seed: SAC whose replay starts with stage 1's
# transitions relabelled by walker-run's reward (`data`, the reuse that measured best in results/body-reuse) beside
# SAC from scratch with the observation normaliser (`sac-mlp-norm`), the two at once; then the report. The
# experiment is the spec configs/main.toml (body-reuse's two arms at the main job's budget). Runs resume: a second
# call keeps what is finished. Extra arguments go to `bsp experiment --spec configs/main.toml`.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/setup.py
cargo build --release --locked --bin bsp
target/release/bsp experiment --spec configs/main.toml --jobs 2 --runs runs/main --results runs/main/results "$@"
target/release/bsp report runs/main/results/body-reuse
