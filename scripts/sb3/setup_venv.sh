#!/usr/bin/env bash
# Creates .cache/sb3-venv: the peer implementation that `bsp bench ppo --vs-sb3` and `bsp bench dpt --vs-torch` compare
# against. Not part of the test command: the PyPI torch wheel pulls its CUDA wheels (~5 GB), so this is installed once
# and reused. Idempotent: a second run finds the stamp and does nothing.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
VENV="${BSP_SB3_VENV:-$ROOT/.cache/sb3-venv}"
# Pins: torch 2.15.0 is the PyTorch the speed notes were measured against; stable-baselines3 2.9.2 is the PPO the spec
# adapted; dm_control/mujoco are the same pins as the Rust port so both sides step identical physics; shimmy exposes
# dm_control as gymnasium envs; gymnasium's MuJoCo module imports `packaging` without depending on it.
PINS=(torch==2.15.0 stable-baselines3==2.9.2 "shimmy[dm-control]==2.1.0" dm_control==1.0.50 mujoco==3.17.0 packaging)
STAMP="$VENV/.bsp-pins"
if [[ -f "$STAMP" && "$(cat "$STAMP")" == "${PINS[*]}" ]]; then
  echo "sb3 venv: $VENV up to date, nothing to do"; exit 0
fi
echo "sb3 venv: creating $VENV with ${PINS[*]} (several GB, a few minutes)"
python3 -m venv "$VENV"
"$VENV/bin/pip" install --quiet --upgrade pip
"$VENV/bin/pip" install --quiet "${PINS[@]}" || {
  echo "sb3 venv: pip install failed; PyPI must be reachable (pins: ${PINS[*]})" >&2; exit 1; }
echo "${PINS[*]}" > "$STAMP"
echo "sb3 venv: ready ($VENV)"
