#!/usr/bin/env bash
# Issue 17's choice of the one PPO configuration for finetune-walker's PPO arms (ppo-pretrained, ppo-random,
# ppo-mlp), made on walker-walk (not the headline task) before any of the experiment's runs: the fine-tuning preset's
# PPO (A: 8 envs x 256 steps x 4 epochs) against the MLP preset's (B: 16 envs x 10 epochs, configs/ppo/), each with
# the MLP actor and the random-init DPT actor, 2 seeds x 100k steps. The results stay under runs/sweep17/ (not
# committed); docs/finetuning.md has the numbers. About 40 minutes of this machine with 2 jobs.
set -euo pipefail
cd "$(dirname "$0")/../.."
B=${BSP:-target/release/bsp}
$B experiment finetune-walker --tasks walker-walk --variants ppo-mlp,ppo-random --seeds 2 --jobs 2 \
  --runs runs/sweep17/A --results runs/sweep17/A/results
$B experiment finetune-walker --tasks walker-walk --variants ppo-mlp,ppo-random --seeds 2 --jobs 2 \
  --set ppo.n_envs=16 --set ppo.epochs=10 \
  --runs runs/sweep17/B --results runs/sweep17/B/results
