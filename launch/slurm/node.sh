#!/usr/bin/env bash
# One machine's part of a run: `accelerate launch` of this machine's processes, with SIGUSR1 passed on to them.
# train.sbatch runs it once per node under srun; the two-host test runs it once per network namespace.
#
#   NUM_MACHINES=2 MACHINE_RANK=0 MAIN_PROCESS_IP=10.0.0.1 MAIN_PROCESS_PORT=29500 PROCS_PER_NODE=8 \
#       launch/slurm/node.sh --config configs/ph2d.yaml data.shards=...
#
# ACCELERATE_CONFIG (default launch/accelerate/fsdp.yaml) says how processes are made; the machine count, rank,
# main address and port given here override its values. Arguments go to train/main.py.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$REPO"

: "${NUM_MACHINES:=1}" "${MACHINE_RANK:=0}" "${MAIN_PROCESS_IP:=127.0.0.1}" "${MAIN_PROCESS_PORT:=29500}"
: "${PROCS_PER_NODE:=8}" "${ACCELERATE_CONFIG:=launch/accelerate/fsdp.yaml}"

cmd=(accelerate launch --config_file "$ACCELERATE_CONFIG"
     --num_machines "$NUM_MACHINES" --machine_rank "$MACHINE_RANK"
     --main_process_ip "$MAIN_PROCESS_IP" --main_process_port "$MAIN_PROCESS_PORT"
     --num_processes "$((NUM_MACHINES * PROCS_PER_NODE))"
     train/main.py "$@")
echo "node $(hostname -s) machine $MACHINE_RANK/$NUM_MACHINES: ${cmd[*]}"
# accelerate's launcher (torchrun's agent) would die of SIGUSR1 (the default action) and take the training
# processes down unsaved, and SLURM signals every process of a step. So the launcher starts with SIGUSR1
# ignored; the training processes install their own handler (train/preemption.py), save at the next step
# boundary, write preempted.json and exit 0, and then the launcher exits 0 too. A SIGUSR1 sent to this script
# alone (not the whole step) is passed on to the training processes.
trap '' USR1
"${cmd[@]}" &
launcher=$!
forward() { echo "node $(hostname -s): SIGUSR1 -> training processes"; pkill -USR1 -P "$launcher" || true; }
trap forward USR1

rc=0
while true; do
    wait "$launcher" && rc=0 || rc=$?
    kill -0 "$launcher" 2>/dev/null || break  # a trapped signal interrupts wait: wait again
done
exit "$rc"
