#!/usr/bin/env bash
# A single-node Slurm for tests and trials, run as root from Debian's packages
# (slurmctld slurmd munge slurm-client; `cargo xtask setup` installs them):
#   scripts/slurm-up.sh DIR [PORT]   starts munged, slurmctld and slurmd with state, spool,
#                                    logs and pid files under DIR; prints the SLURM_CONF to use
#   scripts/slurm-down.sh DIR        stops them by pid
# Nothing outside DIR is touched; PORT (default 16817) and PORT+1 are slurmctld's and
# slurmd's.
set -euo pipefail
dir=$(realpath -m "${1:?usage: slurm-up.sh DIR [PORT]}")
port=${2:-16817}
for tool in munged slurmctld slurmd sinfo; do
    command -v "$tool" >/dev/null || { echo "slurm-up: $tool is not installed (cargo xtask setup)" >&2; exit 2; }
done
mkdir -p "$dir/state" "$dir/spool"
if [ ! -f "$dir/munge.key" ]; then
    dd if=/dev/urandom of="$dir/munge.key" bs=1024 count=1 status=none
    chmod 400 "$dir/munge.key"
fi
cat > "$dir/slurm.conf" <<CONF
ClusterName=cobimo
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
SlurmctldPort=$port
SlurmdPort=$((port + 1))
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
NodeName=localhost CPUs=$(nproc) State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$dir/slurm.conf"
munged --key-file="$dir/munge.key" --socket="$dir/munge.socket" --pid-file="$dir/munged.pid" \
    --log-file="$dir/munged.log" --seed-file="$dir/munge.seed" --force
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF" -N localhost
for _ in $(seq 60); do
    if sinfo -h -o '%t' 2>/dev/null | grep -q idle; then
        echo "SLURM_CONF=$SLURM_CONF"
        exit 0
    fi
    sleep 0.5
done
echo "slurm-up: the node did not come up; see $dir/slurmctld.log and $dir/slurmd.log" >&2
exit 1
