#!/usr/bin/env bash
# The README's second command: the whole test suite. Sets up what it needs by itself: the pinned MuJoCo library and
# model files, the Python dm_control reference venv, and the reference traces the parity tests replay; the same for
# MuJoCo Playground (its package on CPU JAX, and the reference data crates/env/tests/playground.rs compares with).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/setup.py --venv --playground-venv
.cache/venv/bin/python scripts/reference/dmc_reference.py all --out .cache/reference
.cache/playground-venv/bin/python scripts/reference/playground_reference.py all --out .cache/playground-reference
python3 -m unittest discover -s scripts/tests
cargo fmt --all -- --check
# Debian's chromium: the report's test opens the HTML page in it, headless (crates/results/src/report/tests.rs).
if ! command -v chromium >/dev/null; then
    echo "test.sh: installing Debian's chromium (the report test renders its HTML in a headless browser)"
    sudo=""; [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get update -qq && $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
# The Python package (python/, PyO3 + maturin): Gymnasium's env checker, dm_control parity on the reference traces
# and the vector env, in a venv of its own; then SB3's PPO on it in the SB3 venv (torch: ~5 GB the first time).
[ -x .cache/py-venv/bin/python ] || python3 -m venv .cache/py-venv
.cache/py-venv/bin/pip install --quiet "gymnasium==1.4.0" "numpy==2.4.6"
.cache/py-venv/bin/pip install --quiet ./python
.cache/py-venv/bin/python -m unittest scripts/python/test_bsp_gym.py
bash scripts/sb3/setup_venv.sh
.cache/sb3-venv/bin/pip install --quiet ./python
.cache/sb3-venv/bin/python scripts/python/sb3_smoke.py
# Release profile: the same build as the main job (built once), and full 1000-step episodes run fast.
log=$(mktemp)
cargo test --release --locked --workspace 2>&1 | tee "$log"
# One closing line over all test binaries.
awk '/^test result:/ { p += $4; f += $6 } END { printf "cargo test: %d passed, %d failed\n", p, f }' "$log"
rm -f "$log"
