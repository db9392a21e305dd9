# Environment of every training process, in one place; sourced by train.sbatch and node.sh.
# Every value can be overridden by exporting it before `sbatch` (sbatch passes the environment on).

# The package: a checkout with its .venv (make install), or an image/env where it is installed.
REPO="${REPO:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)}"
if [ -x "$REPO/.venv/bin/accelerate" ]; then
    export PATH="$REPO/.venv/bin:$PATH"
fi
export PYTHONUNBUFFERED=1

# Threads: the data workers decode video on the CPU; leave the rest of the node's cores to them.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}"
export MKL_NUM_THREADS="${MKL_NUM_THREADS:-$OMP_NUM_THREADS}"
export TOKENIZERS_PARALLELISM=false

# NCCL: report failures instead of hanging, and keep its own log quiet.
export TORCH_NCCL_ASYNC_ERROR_HANDLING="${TORCH_NCCL_ASYNC_ERROR_HANDLING:-1}"
export NCCL_DEBUG="${NCCL_DEBUG:-WARN}"
# Set NCCL_SOCKET_IFNAME / NCCL_IB_HCA / GLOO_SOCKET_IFNAME for your fabric if the defaults pick a wrong interface.

# Caches on a shared or node-local disk, not in $HOME (often small and slow on clusters).
CACHE="${XEMBODY_CACHE:-${SLURM_TMPDIR:-/tmp}/xembody-cache-$(id -un)}"
export HF_HOME="${HF_HOME:-$CACHE/hf}"
export HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"  # weights come from local paths (model.pretrained); no downloads
export TORCHINDUCTOR_CACHE_DIR="${TORCHINDUCTOR_CACHE_DIR:-$CACHE/inductor}"
export TRITON_CACHE_DIR="${TRITON_CACHE_DIR:-$CACHE/triton}"
# wandb: the API key comes from the environment only (WANDB_API_KEY); never put it in a config.
export WANDB_DIR="${WANDB_DIR:-}"
[ -n "$WANDB_DIR" ] || unset WANDB_DIR
