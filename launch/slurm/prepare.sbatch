#!/usr/bin/env bash
# Raw PH2D / EgoDex episodes to training shards on SLURM (python -m data.prepare), one node or many: one srun task
# per node runs torchrun for that node's GPUs; rank 0 ingests, every rank tracks its share of the clips and
# precomputes its share of the shards, and the ranks meet between stages. Arguments go to data.prepare:
#
#   sbatch launch/slurm/prepare.sbatch ph2d --raw /data/PH2D --out /data/ph2d-prepared \
#       --catalogue /data/ph2d-catalogue.yaml --height 480 'camera.intrinsics=[[...],[...],[...]]' \
#       --precompute configs/ph2d.yaml --precompute-set model.pretrained=/models/... --precompute-set ...
#
# A job that is preempted, killed at its time limit or requeued (scontrol requeue JOBID) resumes where it stopped:
# the same arguments skip the finished stages and the tracked clips. Knobs (exported before sbatch):
# PROCS_PER_NODE (default: the node's GPUs), MAIN_PROCESS_PORT; the environment is set in launch/slurm/env.sh.
#SBATCH --job-name=xembody-prepare
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out
set -euo pipefail

export REPO="${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}"
cd "$REPO"
source launch/slurm/env.sh

NUM_MACHINES="$SLURM_JOB_NUM_NODES"
MAIN_PROCESS_IP="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"
MAIN_PROCESS_PORT="${MAIN_PROCESS_PORT:-$((20000 + SLURM_JOB_ID % 20000))}"
PROCS_PER_NODE="${PROCS_PER_NODE:-${SLURM_GPUS_ON_NODE:-8}}"
echo "job $SLURM_JOB_ID attempt ${SLURM_RESTART_COUNT:-0}: $NUM_MACHINES node(s) x $PROCS_PER_NODE processes"

exec srun --nodes="$NUM_MACHINES" --ntasks-per-node=1 --kill-on-bad-exit=1 \
    bash -c 'exec torchrun --nnodes "$0" --node_rank "$SLURM_NODEID" --nproc_per_node "$1" \
                 --master_addr "$2" --master_port "$3" -m data.prepare "${@:4}"' \
    "$NUM_MACHINES" "$PROCS_PER_NODE" "$MAIN_PROCESS_IP" "$MAIN_PROCESS_PORT" "$@"
