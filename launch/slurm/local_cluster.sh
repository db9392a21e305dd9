#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for the tests and for trying the sbatch script on a workstation.
#
#   sudo bash launch/slurm/local_cluster.sh start   # munged, slurmctld, slurmd; waits until the node is idle
#   sudo bash launch/slurm/local_cluster.sh stop
#
# Needs root and Debian's slurm-wlm + munge (`apt-get install slurm-wlm munge`). The configuration is the
# smallest that runs jobs here: one node named after this host with all its CPUs, no GPUs, no cgroups
# (proctrack/linuxproc, task/none), state under $SLURM_LOCAL_STATE (default /var/lib/slurm-local).
set -euo pipefail
STATE="${SLURM_LOCAL_STATE:-/var/lib/slurm-local}"
CONF=/etc/slurm/slurm.conf

start() {
    command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        || { echo "local_cluster.sh: slurmctld, slurmd or munged not installed (apt-get install slurm-wlm munge)" >&2; exit 3; }
    [ "$(id -u)" = 0 ] || { echo "local_cluster.sh: must run as root" >&2; exit 3; }
    if scontrol ping 2>/dev/null | grep -q UP && sinfo -h -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
        return 0  # already running
    fi
    local host cpus
    host="$(hostname -s)"
    cpus="$(nproc --all)"
    mkdir -p "$STATE"/{ctld,d} /etc/slurm /run/munge /var/log/munge /var/lib/munge
    if [ ! -s /etc/munge/munge.key ]; then
        mkdir -p /etc/munge
        dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
    fi
    chown -R munge:munge /etc/munge /run/munge /var/log/munge /var/lib/munge
    chmod 0700 /etc/munge /var/lib/munge /var/log/munge
    chmod 0400 /etc/munge/munge.key
    chmod 0755 /run/munge
    pgrep -x munged >/dev/null || su -s /bin/sh munge -c "munged --force"
    cat > "$CONF" <<CONF
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/slurmctld.log
SlurmdLogFile=$STATE/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
JobRequeue=1
ReturnToService=2
SchedulerType=sched/backfill
MpiDefault=none
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=10
MinJobAge=300
NodeName=$host CPUs=$cpus State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
    pgrep -x slurmctld >/dev/null || slurmctld
    pgrep -x slurmd >/dev/null || slurmd
    for _ in $(seq 60); do
        if sinfo -h -o %t 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
            return 0
        fi
        sleep 1
    done
    echo "local_cluster.sh: the node did not come up; see $STATE/slurmctld.log and $STATE/slurmd.log" >&2
    sinfo -N -l >&2 || true
    exit 1
}

stop() {
    pkill -x slurmd || true
    pkill -x slurmctld || true
}

case "${1:-start}" in
    start) start ;;
    stop) stop ;;
    *) echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
