#!/usr/bin/env bash
# The sweep against a real Slurm (issue 20): installs Debian's slurm-wlm (Slurm 22.05 on bookworm; munge with it),
# starts a one-node cluster on this machine (slurmctld + slurmd on loopback, a private config and state directory,
# no cgroups), submits a small `bsp sweep` as a job array with `bsp sweep SPEC --slurm`, waits for the array to
# leave the queue, aggregates it with `bsp sweep SPEC --collect`, and checks that every run finished and was
# aggregated. Then it stops the daemons. Needs root (apt, munge, the daemons) and about 2 minutes after the build;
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
cat > "$work/sweep.toml" <<SPEC
name = "slurm-smoke"
tasks = ["walker-stand"]
seeds = 2
steps = 600
runs = "$work/runs"
[variants.sac-mlp]
command = "train"
algo = "sac"
sets = ["sac.batch_size=32", "actor.mlp.hidden=[32, 32]", "critic.hidden=[32, 32]", "eval.episodes=1", "eval.every=300", "sac.threads=1"]
[variants.ppo-mlp]
command = "train"
algo = "ppo"
sets = ["ppo.n_envs=2", "ppo.n_steps=100", "ppo.minibatch_size=50", "eval.episodes=1", "eval.every=300", "ppo.threads=1"]
[slurm]
time = "00:20:00"
cpus_per_task = 1
SPEC
"$bsp" sweep "$work/sweep.toml" --slurm
for _ in $(seq 600); do
    [ -z "$(squeue -h -n bsp-slurm-smoke 2>/dev/null)" ] && break
    sleep 1
done
squeue
"$bsp" sweep "$work/sweep.toml" --collect --results "$work/results"
readme="$work/results/slurm-smoke/README.md"
grep -q "^Complete\.$" "$readme" || { echo "FAIL: not every run finished"; cat "$readme"; tail -20 "$work"/runs/slurm-smoke/slurm-*.log; exit 1; }
n=$(python3 -c "import json,sys; e=json.load(open(sys.argv[1]))['entries']; print(len({(x['variant']) for x in e}), min(x['seeds'] for x in e))" "$work/results/slurm-smoke/summary.json")
[ "$n" = "2 2" ] || { echo "FAIL: summary.json has (variants, min seeds) = $n, want 2 2"; exit 1; }
ls "$work"/runs/slurm-smoke/slurm-*.log | wc -l | xargs echo "array task logs:"
echo "PASS: 4 array tasks ran under Slurm $(slurmctld -V | cut -d' ' -f2) and were aggregated ($work)"
