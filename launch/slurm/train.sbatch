#!/usr/bin/env bash
# Training on SLURM, one node or many: one srun task per node runs launch/slurm/node.sh, which runs
# `accelerate launch` for that node's GPUs. Arguments go to train/main.py:
#
#   sbatch launch/slurm/train.sbatch --config configs/ph2d.yaml data.shards=/data/ph2d model.pretrained=/models/...
#   sbatch --nodes=4 launch/slurm/train.sbatch --config configs/ph2d.yaml ...
#
# Preemption: SLURM sends SIGUSR1 to this script 120 s before the time limit (or `scancel --signal=USR1
# --batch JOBID`); it is passed on to the training processes, which checkpoint at the next step boundary and
# exit 0 with <run>/preempted.json written; the script then requeues the job (scontrol requeue), and the
# requeued job resumes from that checkpoint (train.resume=auto) in the same run directory and wandb run.
# A failed rank (killed, stopped, stuck, a checkpoint it could not write: exit status 1 with <run>/failed.json, see
# core/watchdog.py) ends the whole job; the script then requeues it too, up to MAX_REQUEUES times (default 3,
# counted by SLURM_RESTART_COUNT), and it resumes from the newest complete checkpoint. Bad input (exit status 2: a
# config, the data, a loss that stays non-finite) is not requeued: it would fail again.
# Submit from the repository root (or set REPO); the log goes to <job name>-<job id>.out there, appended across
# requeues. Knobs (exported before sbatch): RUN_DIR (default runs/<job name>-<job id>), PROCS_PER_NODE
# (default: the node's GPUs), ACCELERATE_CONFIG (default launch/accelerate/fsdp.yaml), MAIN_PROCESS_PORT, MAX_REQUEUES;
# the environment of the training processes is set in launch/slurm/env.sh.
#SBATCH --job-name=xembody
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=24:00:00
#SBATCH --signal=B:USR1@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out
set -euo pipefail

export REPO="${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}"
cd "$REPO"
source launch/slurm/env.sh

export NUM_MACHINES="$SLURM_JOB_NUM_NODES"
export MAIN_PROCESS_IP="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"
export MAIN_PROCESS_PORT="${MAIN_PROCESS_PORT:-$((20000 + SLURM_JOB_ID % 20000))}"  # one per job
export PROCS_PER_NODE="${PROCS_PER_NODE:-${SLURM_GPUS_ON_NODE:-8}}"
export ACCELERATE_CONFIG="${ACCELERATE_CONFIG:-launch/accelerate/fsdp.yaml}"
RUN_DIR="${RUN_DIR:-runs/$SLURM_JOB_NAME-$SLURM_JOB_ID}"
attempt="${SLURM_RESTART_COUNT:-0}"
MAX_REQUEUES="${MAX_REQUEUES:-3}"
rm -f "$RUN_DIR/failed.json"  # what this attempt's failure, if any, writes

# The submit script and how it was called, beside the resolved config the trainer writes (config.yaml).
mkdir -p "$RUN_DIR/slurm"
cp "$0" "$RUN_DIR/slurm/train.sbatch"
{
    echo "job $SLURM_JOB_ID attempt $attempt on $SLURM_JOB_NODELIST at $(date -Is)"
    printf 'args:'; printf ' %q' "$@"; echo
    echo "NUM_MACHINES=$NUM_MACHINES PROCS_PER_NODE=$PROCS_PER_NODE ACCELERATE_CONFIG=$ACCELERATE_CONFIG"
    echo "MAIN_PROCESS_IP=$MAIN_PROCESS_IP MAIN_PROCESS_PORT=$MAIN_PROCESS_PORT"
} >> "$RUN_DIR/slurm/submissions.log"
echo "job $SLURM_JOB_ID attempt $attempt: run directory $RUN_DIR"

# One task per node; SLURM_NODEID is that node's machine rank.
srun --nodes="$NUM_MACHINES" --ntasks-per-node=1 --kill-on-bad-exit=1 \
    bash -c 'MACHINE_RANK=$SLURM_NODEID exec launch/slurm/node.sh "$@"' node \
    "$@" "train.output_dir=$RUN_DIR" train.resume=auto &
step=$!

preempt() {
    echo "job $SLURM_JOB_ID: SIGUSR1, passing it on to the training processes"
    kill -USR1 "$step" 2>/dev/null || true  # srun passes it on to the tasks on every node
}
trap preempt USR1

rc=0
while true; do
    wait "$step" && rc=0 || rc=$?
    kill -0 "$step" 2>/dev/null || break  # a trapped signal interrupts wait: wait again
done

if [ "$rc" = 0 ] && [ -f "$RUN_DIR/preempted.json" ]; then
    echo "job $SLURM_JOB_ID: checkpoint written ($(cat "$RUN_DIR/preempted.json")); requeueing"
    scontrol requeue "$SLURM_JOB_ID"
    exit 0
fi
if [ "$rc" != 0 ] && [ -f "$RUN_DIR/failed.json" ] && grep -q '"status": 1' "$RUN_DIR/failed.json"; then
    if [ "$attempt" -lt "$MAX_REQUEUES" ]; then
        echo "job $SLURM_JOB_ID: a rank failed ($(cat "$RUN_DIR/failed.json")); requeueing (attempt $((attempt + 1)) of at most $MAX_REQUEUES requeues)"
        scontrol requeue "$SLURM_JOB_ID"
        exit 0
    fi
    echo "job $SLURM_JOB_ID: a rank failed again and the job was requeued $attempt times (MAX_REQUEUES=$MAX_REQUEUES): not requeued"
fi
echo "job $SLURM_JOB_ID: training finished with exit status $rc"
exit "$rc"
