#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, everything under one folder:
#   scripts/slurm-node.sh start DIR   # munged, slurmctld and slurmd; prints `export SLURM_CONF=...`
#   scripts/slurm-node.sh stop DIR    # kills the three daemons by their pid files, nothing broader
# The node has this machine's real CPU count and 90% of its memory; its own munge socket and ports
# (from $REVERIE_SLURM_PORT, default 16817), so it never touches a cluster already running here.
# Needs root (slurmd starts jobs as their user) and scripts/setup-slurm.sh's packages.
set -euo pipefail
cmd=${1:?usage: slurm-node.sh start|stop DIR}
dir=${2:?usage: slurm-node.sh start|stop DIR}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)

stop() {
  for d in slurmd slurmctld munged; do
    if [ -f "$dir/$d.pid" ]; then
      pid=$(cat "$dir/$d.pid")
      kill "$pid" 2> /dev/null || true
      for _ in $(seq 50); do kill -0 "$pid" 2> /dev/null || break; sleep 0.1; done
      kill -9 "$pid" 2> /dev/null || true
      rm -f "$dir/$d.pid"
    fi
  done
}

case "$cmd" in
  stop) stop; exit 0 ;;
  start) ;;
  *) echo "slurm-node.sh: unknown command $cmd (start or stop)" >&2; exit 2 ;;
esac

for tool in munged slurmctld slurmd sbatch; do
  command -v "$tool" > /dev/null || { echo "slurm-node.sh: $tool is missing; run scripts/setup-slurm.sh" >&2; exit 1; }
done
[ "$(id -u)" = 0 ] || { echo "slurm-node.sh: slurmd must run as root" >&2; exit 1; }
mkdir -p "$dir/munge" "$dir/state" "$dir/spool"
# munge: a key of our own, a socket of our own; munged refuses a root-owned log unless --force.
key=$dir/munge/munge.key
[ -f "$key" ] || { head -c 1024 /dev/urandom > "$key"; }
chown munge:munge "$dir/munge" "$key" 2> /dev/null || true
chmod 0700 "$dir/munge"
chmod 0400 "$key"
munged --force --key-file="$key" --socket="$dir/munge/munge.socket" --pid-file="$dir/munged.pid" \
  --log-file="$dir/munged.log" --seed-file="$dir/munge/munge.seed"
for _ in $(seq 50); do [ -S "$dir/munge/munge.socket" ] && break; sleep 0.1; done

port=${REVERIE_SLURM_PORT:-16817}
cpus=$(nproc)
mem=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
cat > "$dir/slurm.conf" <<CONF
ClusterName=reverie
SlurmctldHost=localhost
SlurmUser=root
SlurmctldPort=$port
SlurmdPort=$((port + 1))
AuthType=auth/munge
AuthInfo=socket=$dir/munge/munge.socket
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
NodeName=localhost CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=main Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF=$dir/slurm.conf
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
# The node is up when sinfo says idle.
for _ in $(seq 100); do
  if sinfo -h -o %t 2> /dev/null | grep -q idle; then
    echo "export SLURM_CONF=$SLURM_CONF"
    exit 0
  fi
  sleep 0.2
done
echo "slurm-node.sh: the node did not come up within 20 s; see $dir/slurmctld.log and $dir/slurmd.log" >&2
stop
exit 1
