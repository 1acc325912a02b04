#!/bin/bash
# Reproduction check of committed finetune-walker cells that load a pretraining run: the step-0 evaluation (before any
# update: backbone, head initialisation, normaliser and evaluation episodes only) of each cell re-run with this
# binary from a pretraining run of the same seed and configuration, beside the committed one. A few seconds a cell.
#
#   bash scripts/finetune_step0_check.sh BSP SEED PRETRAIN_RUN_DIR TASK:VARIANT ...
#
# BSP: the bsp binary; PRETRAIN_RUN_DIR: a finished `bsp pretrain` run of seed SEED with results/finetune-walker's
# config-pretrain-walker.toml (dead_end.enabled aside, on walker the ablation's dead-end-off run is the same backbone).
# Runs go to runs/step0-check/; prints one line per cell: committed step-0 mean return, this binary's.
set -euo pipefail
[ $# -ge 4 ] || { sed -n 2,10p "$0"; exit 2; }
B=$1; S=$2; D=$(realpath "$3"); shift 3
R=results/finetune-walker
OUT=runs/step0-check
mkdir -p "$OUT"
for spec in "$@"; do
  t=${spec%%:*}; v=${spec#*:}; a=${v%%-*}
  [ -f "$R/$t-$v-seed$S.csv" ] || { echo "$t $v seed $S: no committed CSV"; continue; }
  cfg="$OUT/s$S-$t-$v.toml"
  # The committed configuration is seed 0's without run paths (before 2026-12-24 with that machine's pretraining
  # paths: they are pointed at D); the pretraining run comes back as --init or, for the random backbone with the
  # pretraining's normaliser, as finetune.normalizer.
  sed -E "s#\"[^\"]*/pretrain-explorers/walker-ppo-seed0\"#\"$D\"#g" "$R/config-$t-$v.toml" > "$cfg"
  norm=(); case $v in *random-pretrained-norm) norm=(--set "finetune.normalizer=\"$D\"");; esac
  steps=300; [ "$a" = ppo ] && steps=256
  init=$D; case $v in *random*) init=random;; esac
  rm -rf "$OUT/s$S-$t-$v"
  "$B" finetune --algo "$a" --task "$t" --init "$init" --config "$cfg" --set seed="$S" --set total_steps=$steps "${norm[@]}" \
    --out "$OUT/s$S-$t-$v" > "$OUT/s$S-$t-$v.log" 2>&1 || { tail -3 "$OUT/s$S-$t-$v.log"; continue; }
  when=$(git log -1 --format=%ad --date=format:%Y-%m-%d -- "$R/$t-$v-seed$S.csv")
  echo "$t $v seed $S (committed $when): committed $(sed -n 2p "$R/$t-$v-seed$S.csv" | cut -d, -f2)," \
    "this binary $(sed -n 2p "$OUT/s$S-$t-$v/eval.csv" | cut -d, -f2 | xargs printf '%.3f')"
done
