#!/usr/bin/env bash
# The README's first command: set-up (pinned MuJoCo library and dm_control model files), a release build, and the
# main job on its built-in default. Extra arguments go to `bsp rollout`.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/setup.py
cargo build --release --locked --bin bsp
exec target/release/bsp rollout "$@"
