#!/usr/bin/env bash
# The sweep against a real Slurm (issue 20): installs Debian's slurm-wlm (Slurm 22.05 on bookworm; munge with it),
# starts a one-node cluster on this machine (slurmctld + slurmd on loopback, a private config and state directory,
# no cgroups), submits a small `bsp sweep` (an experiment spec with a pretraining dependency) as its two job
# arrays with `bsp sweep SPEC --slurm`, waits for them to leave the queue, aggregates it with
# `bsp sweep SPEC --collect`, and checks that every run finished and was aggregated. Then it stops the daemons. Needs root (apt, munge, the daemons) and about 2 minutes after the build;
# not part of `bash scripts/test.sh` (it starts system daemons).
#
#   bash scripts/slurm/one_node_test.sh          # uses target/release/bsp (built if missing)
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
[ "$(id -u)" = 0 ] || { echo "one_node_test.sh: needs root (apt-get, munged, slurmctld, slurmd)" >&2; exit 1; }
if ! command -v slurmctld >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm >/dev/null
fi
[ -x target/release/bsp ] || cargo build --release --locked --bin bsp
bsp="$root/target/release/bsp"
work=$(mktemp -d /tmp/bsp-slurm.XXXXXX)
mkdir -p "$work/state" "$work/spool"
host=$(hostname -s)
cpus=$(nproc)
cat > "$work/slurm.conf" <<CONF
ClusterName=bsp-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus State=UNKNOWN
PartitionName=test Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$work/slurm.conf"
stop() {
    [ -f "$work/slurmd.pid" ] && kill "$(cat "$work/slurmd.pid")" 2>/dev/null || true
    [ -f "$work/slurmctld.pid" ] && kill "$(cat "$work/slurmctld.pid")" 2>/dev/null || true
}
trap stop EXIT
pgrep -x munged >/dev/null || service munge start >/dev/null
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 30); do sinfo -h -o %T 2>/dev/null | grep -q idle && break; sleep 1; done
sinfo
# The sweep: 2 variants x 2 seeds of walker-stand, 600 steps each; run directories on the "shared" $work/runs.
cat > "$work/sweep.toml" <<'SPEC'
name = "slurm-smoke"
tasks = ["walker-stand"]
seeds = 2
steps = 600
pretrain_steps = 400
eval_at = [600]
[pretrain.curiosity]
algo = "ppo"
variant = "ppo"
set = { "collect.n_envs" = 2, "collect.n_steps" = 200, "ppo.minibatch_size" = 200, "ppo.epochs" = 2, "dpt_train.updates_per_round" = 4, "dpt_train.batch" = 8, "probe.episodes" = 1, "probe.windows" = 16, "probe.coverage_states" = 50 }
[[variants]]
name = "sac-mlp"
command = "train"
algo = "sac"
set = { "sac.batch_size" = 32, "actor.mlp.hidden" = [32, 32], "critic.hidden" = [32, 32], "eval.episodes" = 1, "eval.every" = 300, "sac.threads" = 1 }
[[variants]]
name = "sac-pretrained"
command = "finetune"
algo = "sac"
pretrain = "curiosity"
init = "{pretrain}"
set = { "sac.batch_size" = 32, "sac.learning_starts" = 100, "actor.history" = 4, "eval.episodes" = 1, "eval.every" = 300, "sac.threads" = 1 }
[report]
plot_title = "slurm smoke"
intro = "The one-node Slurm test's sweep."
plan = "2 seeds"
[slurm]
time = "00:20:00"
cpus_per_task = 1
SPEC
"$bsp" sweep "$work/sweep.toml" --runs "$work/runs" --slurm
for _ in $(seq 900); do
    [ -z "$(squeue -h -n bsp-slurm-smoke 2>/dev/null)" ] && break
    sleep 1
done
squeue
"$bsp" sweep "$work/sweep.toml" --runs "$work/runs" --collect --results "$work/results"
readme="$work/results/slurm-smoke/README.md"
grep -q "^Complete" "$readme" || { echo "FAIL: not every run finished"; cat "$readme"; tail -20 "$work"/runs/slurm-smoke/slurm-*.log; exit 1; }
n=$(python3 -c "import json,sys; e=json.load(open(sys.argv[1]))['entries']; print(len({(x['variant']) for x in e}), min(x['seeds'] for x in e))" "$work/results/slurm-smoke/summary.json")
[ "$n" = "2 2" ] || { echo "FAIL: summary.json has (variants, min seeds) = $n, want 2 2"; exit 1; }
ls "$work"/runs/slurm-smoke/slurm-*.log | wc -l | xargs echo "array task logs (2 pretraining + 4 runs):"
echo "PASS: 2 pretraining and 4 run array tasks (the second array held until the first succeeded) ran under Slurm $(slurmctld -V | cut -d' ' -f2) and were aggregated ($work)"
