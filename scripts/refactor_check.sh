#!/usr/bin/env bash
# The refactor check: a short version of every training command, run by the binary of a git revision and by the
# binary of the working tree, with their outputs diffed. A refactor passes when every file is byte-identical
# (metrics lines compared without their wall-clock fields; safetensors headers compared as maps, since burn writes
# their metadata in a per-process hash order (bsp sorts the header since 2026-12-19; an older base binary does not),
# and their tensor bytes exactly).
#
#   bash scripts/refactor_check.sh [REV]       # REV defaults to HEAD
#
# Environment: BSP_BASE_BIN=PATH uses an already built binary of REV instead of building it; KEEP=1 keeps the
# output directories (printed at the end); NEW_PRETRAIN_ARGS, NEW_DPT_TRAIN_ARGS and NEW_DPT_ACTOR_ARGS are extra
# arguments (split on spaces) for the working tree's `bsp pretrain`, `bsp dpt train`, and its DPT-actor `bsp train`
# and `bsp finetune` only, for a change of default the check should see through (e.g.
# NEW_PRETRAIN_ARGS='--set dpt_train.engine="burn"' NEW_DPT_TRAIN_ARGS='--engine burn'
# NEW_DPT_ACTOR_ARGS='--set actor.engine="burn"' when the DPT's default engine changed). Needs the set-up of `scripts/setup.py` (the first README command).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
rev=${1:-HEAD}
work=$(mktemp -d "${TMPDIR:-/tmp}/bsp-refactor-check.XXXXXX")
cleanup() {
    if [ -d "$work/base-src" ]; then git -C "$root" worktree remove --force "$work/base-src" || true; fi
    if [ "${KEEP:-0}" = 1 ]; then echo "outputs kept in $work"; else rm -rf "$work"; fi
}
trap cleanup EXIT
python3 scripts/setup.py >/dev/null

# --- the two binaries (one target directory, so dependencies are built once)
cargo build --release --locked --bin bsp
cp target/release/bsp "$work/bsp-new"
if [ -n "${BSP_BASE_BIN:-}" ]; then
    cp "$BSP_BASE_BIN" "$work/bsp-base"
else
    git worktree add --detach "$work/base-src" "$rev" >/dev/null
    mkdir -p "$work/base-src/.cache"
    ln -s "$root/.cache/mujoco" "$work/base-src/.cache/mujoco"
    # The same target directory: the dependencies are built once (the workspace crates of the two trees have
    # different paths, so their artifacts live side by side); only target/release/bsp is overwritten.
    (cd "$work/base-src" && CARGO_TARGET_DIR="$root/target" cargo build --release --locked --bin bsp)
    cp "$root/target/release/bsp" "$work/bsp-base"
    # Put the working tree's binary back in target/release/.
    touch crates/cli/src/main.rs
    cargo build --release --locked --bin bsp
fi

# --- every command, short, into $work/<side>/; the report on a copy of every committed results directory (the
# experiments themselves take hours: their aggregation and report are what this checks)
run_all() {
    local bin=$1 out=$2 side=$3
    mkdir -p "$out"
    local new_pre=() new_dpt=() new_actor=()
    if [ "$side" = new ]; then
        read -r -a new_pre <<<"${NEW_PRETRAIN_ARGS:-}"
        read -r -a new_dpt <<<"${NEW_DPT_TRAIN_ARGS:-}"
        read -r -a new_actor <<<"${NEW_DPT_ACTOR_ARGS:-}"
    fi
    local train=(--set total_steps=1024 --set ppo.n_envs=2 --set ppo.n_steps=128 --set ppo.minibatch_size=64
        --set ppo.epochs=2 --set eval.episodes=1 --set eval.every=512)
    "$bin" train --task walker-stand --out "$out/train-host" "${train[@]}" --log >/dev/null
    "$bin" train --task walker-walk --out "$out/train-tensor" "${train[@]}" --set 'ppo.engine="tensor"' \
        --set ppo.smooth_coef=0.1 --log >/dev/null
    # The fine-tuning preset as each side's revision has it (a binary refuses keys added after it).
    if [ "$side" = base ]; then
        git show "$rev:configs/finetune/walker-stand.toml" >"$out-ft.toml"
    else
        cp configs/finetune/walker-stand.toml "$out-ft.toml"
    fi
    "$bin" train --task walker-stand --config "$out-ft.toml" --out "$out/train-dpt" \
        --set total_steps=256 --set ppo.n_envs=2 --set ppo.n_steps=64 --set ppo.minibatch_size=64 \
        --set ppo.epochs=1 --set eval.episodes=1 --set eval.every=0 --set actor.history=4 "${new_actor[@]}" --log >/dev/null
    local pre=(--set rounds=2 --set collect.n_envs=2 --set collect.n_steps=100 --set ppo.minibatch_size=100
        --set ppo.epochs=2 --set dpt_train.updates_per_round=2 --set dpt_train.batch=8 --set probe.episodes=1
        --set probe.windows=16 --set probe.coverage_states=50 --set ddpg.updates_per_round=5
        --set ddpg.batch_size=32 "${new_pre[@]}")
    local algo
    for algo in ppo ddpg random; do
        "$bin" pretrain --body walker --algo "$algo" --out "$out/pretrain-$algo" "${pre[@]}" --log >/dev/null
    done
    local fine=(--set total_steps=256 --set ppo.n_envs=2 --set ppo.n_steps=64 --set ppo.minibatch_size=64
        --set ppo.epochs=1 --set eval.episodes=1 --set eval.every=128 --set actor.history=4 "${new_actor[@]}")
    "$bin" finetune --task walker-stand --init "$out/pretrain-ppo" --out "$out/finetune-pretrained" "${fine[@]}" \
        --set finetune.backbone_lr=1e-4 --log >/dev/null
    "$bin" finetune --task walker-walk --init random --out "$out/finetune-random" "${fine[@]}" \
        --set finetune.freeze_backbone_updates=1 --log >/dev/null
    # SAC (MLP actor with SimBa's residual critic; the frozen DPT actor from the PPO pretraining run) and TD-MPC2
    # (planning and the policy prior), where the revision has them.
    if git -C "$root" cat-file -e "$rev:configs/sac/walker-stand.toml" 2>/dev/null; then
        local sac=(--set total_steps=400 --set sac.learning_starts=100 --set sac.batch_size=32 --set eval.episodes=1
            --set eval.every=200 --set 'actor.mlp.hidden=[32, 32]' --set 'critic.hidden=[32, 32]')
        "$bin" train --algo sac --task walker-stand --out "$out/train-sac" "${sac[@]}" --set sac.critic_blocks=1 \
            --log >/dev/null
        "$bin" finetune --algo sac --task walker-stand --init "$out/pretrain-ppo" --out "$out/finetune-sac" \
            "${sac[@]}" --set actor.history=4 --log >/dev/null
        # Stage 2's reuse (issue 39: stage 1's data relabelled, the body model imagining, the DPT's features in
        # the critics) and DDPG, where the revision has them.
        if git -C "$root" grep -q replay_init "$rev" -- crates/agents/src; then
            "$bin" train --algo sac --task walker-run --out "$out/train-sac-reuse" "${sac[@]}" --set sac.obs_norm=true \
                --set "finetune.replay_init=\"$out/pretrain-ppo\"" --set "finetune.model=\"$out/pretrain-ppo\"" \
                --set finetune.model_lr=3e-4 --log >/dev/null
            "$bin" finetune --algo sac --task walker-walk --init "$out/pretrain-ppo" --out "$out/finetune-sac-critic" \
                "${sac[@]}" --set actor.history=4 --set sac.critic_features=true \
                --set 'sac.features=["state", "query"]' --log >/dev/null
        fi
        if git -C "$root" cat-file -e "$rev:configs/ddpg/walker-stand.toml" 2>/dev/null; then
            "$bin" train --algo ddpg --task walker-stand --out "$out/train-ddpg" "${sac[@]}" --log >/dev/null
        fi
    fi
    if git -C "$root" cat-file -e "$rev:configs/tdmpc2/walker-stand.toml" 2>/dev/null; then
        local td=(--set total_steps=800 --set tdmpc2.seed_steps=200 --set tdmpc2.enc_dim=32 --set tdmpc2.mlp_dim=32
            --set tdmpc2.latent_dim=16 --set tdmpc2.num_q=3 --set tdmpc2.batch_size=16 --set tdmpc2.num_samples=32
            --set tdmpc2.num_elites=8 --set tdmpc2.num_pi_trajs=4 --set tdmpc2.iterations=2 --set tdmpc2.log_every=100
            --set eval.episodes=1 --set eval.every=400)
        "$bin" train --algo tdmpc2 --task walker-stand --out "$out/train-tdmpc2" "${td[@]}" --log >/dev/null
        "$bin" train --algo tdmpc2 --task walker-walk --out "$out/train-tdmpc2-prior" "${td[@]}" \
            --set tdmpc2.plan=false --log >/dev/null
    fi
    "$bin" env record --task walker --steps 1500 --out "$out/record" --seed 3 >/dev/null
    local res name
    for res in results/*/; do
        # Experiment results only (results/memory is a benchmark's figures, without a summary.json).
        [ -f "$res/summary.json" ] || continue
        cp -r "$res" "$out/report-$(basename "$res")"
    done
    for res in results/*/; do
        [ -f "$res/summary.json" ] || continue
        # A committed report that joined other experiments (`bsp report DIR --with OTHER`) names them on its
        # "Joined from other experiments:" line: regenerated the same way.
        local with=()
        if [ -f "$res/report.md" ]; then
            for name in $(sed -n 's/^Joined from other experiments: //p' "$res/report.md" |
                grep -o '`[A-Za-z0-9_-]*` (' | tr -d '`( '); do
                with+=(--with "$out/report-$name")
            done
        fi
        "$bin" report "$out/report-$(basename "$res")" "${with[@]}" >/dev/null
    done
    # The returns of `bsp rollout`, without its speed column.
    "$bin" rollout --task walker-stand,humanoid-run --seed 3 | awk '{print $1, $2, $3}' >"$out/rollout.txt"
    "$bin" dpt train --data "$out/record" --out "$out/dpt-train" --steps 6 --batch 8 --eval-every 3 \
        "${new_dpt[@]}" >/dev/null
}
echo "refactor check: running the commands with $rev's binary"
run_all "$work/bsp-base" "$work/base" base
echo "refactor check: running the commands with the working tree's binary"
run_all "$work/bsp-new" "$work/new" new

# --- the declared change: issue 41's item 5 wrote PPO's loss once (crates/agents/src/loss.rs), so the tensor engine
# (`ppo.engine = "tensor"`: stage 1's PPO explorer, the DPT actor's PPO runs) moved in the last bits, and with it
# every run that reads a PPO pretraining run. Against a revision before it, those outputs are listed as declared
# moves; everything else must stay byte-identical.
declared=""
if ! git -C "$root" grep -q "fn tensor_step" "$rev" -- crates/agents/src/loss.rs 2>/dev/null; then
    declared="train-tensor train-dpt pretrain-ppo finetune-pretrained finetune-random finetune-sac train-sac-reuse
        finetune-sac-critic"
fi

# --- the diff: every file, metrics without wall-clock fields; paths that name the side are made the same
python3 - "$work/base" "$work/new" "$declared" <<'PY'
import json, pathlib, sys
base, new = (pathlib.Path(p) for p in sys.argv[1:3])
declared = set(sys.argv[3].split())
CLOCK = {"sps", "collect_seconds", "update_seconds", "plan_seconds", "seconds"}
def content(p, side):
    data = p.read_bytes()
    if p.suffix == ".safetensors":
        # burn writes the header's metadata map in a per-process hash order: compare the header as a map and the
        # tensor bytes exactly.
        n = int.from_bytes(data[:8], "little")
        header = json.loads(data[8:8 + n])
        return json.dumps(header, sort_keys=True).encode() + data[8 + n:]
    data = data.replace(str(side).encode(), b"<RUN>")
    if p.name == "checksums.json":
        # A checkpoint's manifest: the CRC-32 of a burn safetensors file follows its header's hash order (above),
        # so those are compared by size only; every other file's CRC-32 exactly.
        m = json.loads(data)
        for f in m["files"]:
            if f["path"].endswith(".safetensors"):
                f.pop("crc32")
        return json.dumps(m, sort_keys=True).encode()
    if p.name == "metrics.jsonl":
        lines = [json.loads(l) for l in data.decode().splitlines() if l.strip()]
        def strip(v):
            if isinstance(v, dict):
                return {k: strip(x) for k, x in v.items() if k not in CLOCK}
            return v
        return json.dumps([strip(l) for l in lines], sort_keys=True).encode()
    return data
files = sorted({p.relative_to(base) for p in base.rglob("*") if p.is_file()}
               | {p.relative_to(new) for p in new.rglob("*") if p.is_file()})
# TensorBoard's event files are written from metrics.jsonl and eval.csv (compared above and below), clock fields
# included, so they differ from run to run wherever the metrics' wall-clock fields do.
files = sorted(f for f in files if not (f.parts[-2:-1] == ("tb",) and f.name.startswith("events.out.tfevents")))
bad = []
moved = {}
manifests = 0
for rel in files:
    a, b = base / rel, new / rel
    if rel.parts[0] in declared:
        if not (a.exists() and b.exists() and content(a, base) == content(b, new)):
            moved[rel.parts[0]] = moved.get(rel.parts[0], 0) + 1
    elif rel.name == "checksums.json" and b.exists() and not a.exists():
        # Issue 41 item 7: a revision before it writes no checkpoint manifests; new files, declared.
        manifests += 1
    elif not a.exists() or not b.exists():
        bad.append(f"{rel}: only in {'new' if b.exists() else 'base'}")
    elif content(a, base) != content(b, new):
        bad.append(f"{rel}: differs")
# The working tree's report leaves every committed results file as it is.
root = pathlib.Path.cwd() / "results"
for res in sorted(p for p in root.iterdir() if p.is_dir() and (p / "summary.json").exists()):
    for f in sorted(p for p in res.rglob("*") if p.is_file()):
        regenerated = new / f"report-{res.name}" / f.relative_to(res)
        if regenerated.read_bytes() != f.read_bytes():
            bad.append(f"results/{res.name}/{f.relative_to(res)}: changed by bsp report")
print(f"refactor check: {len(files)} files compared, {len(bad)} differ")
if moved:
    print(f"  (declared: issue 41's item 5 moves {sum(moved.values())} files, PPO's tensor engine and what reads a "
          "PPO pretraining run: " + ", ".join(f"{d}/ {n}" for d, n in sorted(moved.items())) + ")")
if manifests:
    print(f"  (declared: {manifests} checkpoint checksums.json files only in the working tree, issue 41's manifests)")
for line in bad:
    print("  " + line)
sys.exit(1 if bad else 0)
PY
