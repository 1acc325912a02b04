#!/usr/bin/env bash
# Checks that TensorBoard shows bsp's run curves the way a person would look at them: TensorBoard 2.20 (a venv of
# its own under .cache/tb-venv) on LOGDIR, its Scalars page opened in Debian's chromium (headless) and saved as PNG.
#
#   bash scripts/tensorboard_screenshot.sh LOGDIR OUT.png [TAG_REGEX]
#
# docs/img/tensorboard-walker-walk.png came from two finished finetune-walker runs copied into one directory:
#   bash scripts/tensorboard_screenshot.sh /tmp/tblog docs/img/tensorboard-walker-walk.png 'eval|episodic_return'
set -euo pipefail
logdir=${1:?LOGDIR}; out=${2:?OUT.png}; tags=${3:-eval}
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.cache/tb-venv"
if [ ! -x "$venv/bin/tensorboard" ]; then
    python3 -m venv "$venv"
    # 2.20.0: the TensorBoard the event-file writer was checked against (bsp_core::tfevents).
    "$venv/bin/pip" install --quiet tensorboard==2.20.0
fi
command -v chromium >/dev/null || { echo "needs Debian's chromium (apt-get install chromium)" >&2; exit 1; }
port=6123
"$venv/bin/tensorboard" --logdir "$logdir" --port "$port" >/dev/null 2>&1 &
tb=$!
trap 'kill $tb 2>/dev/null || true' EXIT
for _ in $(seq 60); do curl -sf "localhost:$port/data/runs" >/dev/null && break; sleep 1; done
echo "runs TensorBoard lists: $(curl -s "localhost:$port/data/runs")"
filter=$(python3 -c 'import sys, urllib.parse; print(urllib.parse.quote(sys.argv[1], safe=""))' "$tags")
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1400,800 \
    --virtual-time-budget=20000 --screenshot="$out" \
    "http://localhost:$port/?darkMode=false#scalars&tagFilter=$filter&_smoothingWeight=0" 2>/dev/null
echo "screenshot: $out"
